//! Times the networks on random inputs (what `blimp bench cnn` reports).
//!
//! ```text
//! RAYON_NUM_THREADS=2 cargo run --release -p vision --example bench_cnn -- [compact|vgg16|all] [--no-candle]
//! ```
//! Prints one JSON line per measurement.

use candle_core::Device;
use vision::{
    Architecture, CompactConfig, ConvBackend, LocNet, ModelSpec, Vgg16Config, bench_inference,
    bench_train_step,
};

fn main() -> vision::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let which = args
        .iter()
        .find(|a| !a.starts_with("--"))
        .map_or("compact", String::as_str)
        .to_string();
    let with_candle = !args.iter().any(|a| a == "--no-candle");
    let threads = rayon::current_num_threads();
    let backends: &[ConvBackend] = if with_candle {
        &[ConvBackend::Fast, ConvBackend::Candle]
    } else {
        &[ConvBackend::Fast]
    };
    if which == "compact" || which == "all" {
        for &backend in backends {
            let arch = Architecture::Compact(CompactConfig::default());
            let mut net = LocNet::new(
                ModelSpec {
                    architecture: arch,
                    ..Default::default()
                },
                &Device::Cpu,
                0,
            )?;
            net.set_backend(backend);
            let inf = bench_inference(&net, 1, 10, 100)?;
            println!(
                "{}",
                serde_json::json!({"net": "compact", "backend": format!("{backend:?}"), "threads": threads, "what": "inference batch 1", "timing": inf})
            );
            let inf16 = bench_inference(&net, 16, 2, 10)?;
            println!(
                "{}",
                serde_json::json!({"net": "compact", "backend": format!("{backend:?}"), "threads": threads, "what": "inference batch 16", "timing": inf16})
            );
            let tr = bench_train_step(&net, 16, 2, 10)?;
            println!(
                "{}",
                serde_json::json!({"net": "compact", "backend": format!("{backend:?}"), "threads": threads, "what": "train step batch 16", "timing": tr})
            );
        }
    }
    if which == "vgg16" || which == "all" {
        for &backend in backends {
            let arch = Architecture::Vgg16(Vgg16Config::default());
            let mut net = LocNet::new(
                ModelSpec {
                    architecture: arch,
                    ..Default::default()
                },
                &Device::Cpu,
                0,
            )?;
            net.set_backend(backend);
            let inf = bench_inference(&net, 1, 1, 5)?;
            println!(
                "{}",
                serde_json::json!({"net": "vgg16", "backend": format!("{backend:?}"), "threads": threads, "what": "inference batch 1", "timing": inf})
            );
            if backend == ConvBackend::Fast {
                let tr = bench_train_step(&net, 2, 1, 2)?;
                println!(
                    "{}",
                    serde_json::json!({"net": "vgg16", "backend": format!("{backend:?}"), "threads": threads, "what": "train step batch 2", "timing": tr})
                );
            }
        }
    }
    Ok(())
}
