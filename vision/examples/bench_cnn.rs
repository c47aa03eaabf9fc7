//! Times the networks on random inputs (what `blimp bench cnn` reports).
//!
//! ```text
//! RAYON_NUM_THREADS=2 cargo run --release -p vision --example bench_cnn -- [compact|shipped|vgg16|all] [--no-candle] [--only infer1|infer16|train]...
//! ```
//! Prints one JSON line per measurement.

use candle_core::Device;
use vision::{
    Architecture, CompactConfig, ConvBackend, LocNet, ModelSpec, Vgg16Config, bench_inference,
    bench_train_step,
};

/// Which measurements to run: `--only infer1|infer16|train` (repeatable); all by default.
fn wanted(what: &str) -> bool {
    let args: Vec<String> = std::env::args().collect();
    let only: Vec<&str> = args
        .windows(2)
        .filter(|w| w[0] == "--only")
        .map(|w| w[1].as_str())
        .collect();
    only.is_empty() || only.contains(&what)
}

fn bench_compact(
    name: &str,
    config: CompactConfig,
    backends: &[ConvBackend],
    threads: usize,
) -> vision::Result<()> {
    for &backend in backends {
        let mut net = LocNet::new(
            ModelSpec {
                architecture: Architecture::Compact(config.clone()),
                ..Default::default()
            },
            &Device::Cpu,
            0,
        )?;
        net.set_backend(backend);
        let backend = format!("{backend:?}");
        if wanted("infer1") {
            let inf = bench_inference(&net, 1, 10, 100)?;
            println!(
                "{}",
                serde_json::json!({"net": name, "backend": backend, "threads": threads, "what": "inference batch 1", "timing": inf})
            );
        }
        if wanted("infer16") {
            let inf16 = bench_inference(&net, 16, 2, 10)?;
            println!(
                "{}",
                serde_json::json!({"net": name, "backend": backend, "threads": threads, "what": "inference batch 16", "timing": inf16})
            );
        }
        if wanted("train") {
            let tr = bench_train_step(&net, 16, 2, 10)?;
            println!(
                "{}",
                serde_json::json!({"net": name, "backend": backend, "threads": threads, "what": "train step batch 16", "timing": tr})
            );
        }
    }
    Ok(())
}

fn main() -> vision::Result<()> {
    vision::kernels::tune_process_at_startup(); // as `blimp` does
    let args: Vec<String> = std::env::args().skip(1).collect();
    let which = args
        .iter()
        .enumerate()
        .find(|(i, a)| !a.starts_with("--") && (*i == 0 || args[i - 1] != "--only"))
        .map(|(_, a)| a)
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
        bench_compact("compact", CompactConfig::default(), backends, threads)?;
    }
    if which == "shipped" || which == "all" {
        // The architecture of models/compact.safetensors (see BENCHMARKS.md).
        let shipped = CompactConfig {
            widths: vec![16, 32, 64, 64, 64, 128, 128, 128],
            strides: Some(vec![2, 2, 2, 1, 2, 1, 2, 1]),
            hidden: 256,
            input_hw: [128, 128],
            ..CompactConfig::default()
        };
        bench_compact("shipped", shipped, backends, threads)?;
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
            if wanted("infer1") {
                let inf = bench_inference(&net, 1, 1, 5)?;
                println!(
                    "{}",
                    serde_json::json!({"net": "vgg16", "backend": format!("{backend:?}"), "threads": threads, "what": "inference batch 1", "timing": inf})
                );
            }
            if backend == ConvBackend::Fast && wanted("train") {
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
