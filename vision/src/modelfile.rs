//! Model files: safetensors with metadata.
//!
//! Metadata keys (all strings):
//!
//! | key | value |
//! |---|---|
//! | `format` | `blimp-vision-model/1` |
//! | `architecture` | `compact` or `vgg16` |
//! | `config` | the architecture's config as JSON ([`crate::CompactConfig`] / [`crate::Vgg16Config`]) |
//! | `input_size` | `HxW`, e.g. `224x224` (must agree with `config`) |
//! | `normalisation` | JSON `{"mean": [r, g, b], "std": [r, g, b]}` |
//! | `dataset`, `room` | what it was trained on (free text) |
//! | `training` | training settings as JSON |
//!
//! Tensors use the architecture's names (torchvision's for `vgg16`). Training checkpoints are
//! the same format plus `optim.momentum.<name>` tensors and `checkpoint.*` metadata; [`load`]
//! ignores those.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use safetensors::SafeTensors;

use crate::error::{ModelFileProblem as P, Result, VisionError};
use crate::models::{
    Architecture, CompactConfig, LocNet, ModelSpec, Normalisation, Provenance, Vgg16Config, VggHead,
};

/// Value of the `format` key.
pub const FORMAT: &str = "blimp-vision-model/1";

/// Prefix of tensors that belong to a checkpoint, not to the model.
pub(crate) const OPTIM_PREFIX: &str = "optim.";

/// Writes `net` (weights + metadata) to `path`.
pub fn save(net: &LocNet, path: &Path) -> Result<()> {
    save_with(net, path, HashMap::new(), Vec::new())
}

/// Writes `net` plus extra metadata and extra tensors (used by checkpoints).
pub(crate) fn save_with(
    net: &LocNet,
    path: &Path,
    extra_meta: HashMap<String, String>,
    extra_tensors: Vec<(String, Tensor)>,
) -> Result<()> {
    let mut meta = metadata(net.spec())?;
    if let Some(t) = net.turns() {
        meta.insert(TURNS_KEY.into(), serde_json::to_string(t)?);
    }
    if net.repairs_glitches() {
        meta.insert(REPAIR_KEY.into(), "true".into());
    }
    meta.extend(extra_meta);
    let mut tensors: Vec<(String, Tensor)> = net
        .vars_unshared() // read only
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().to_device(&Device::Cpu)))
        .map(|(k, t)| t.map(|t| (k, t)))
        .collect::<candle_core::Result<_>>()?;
    tensors.extend(extra_tensors);
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| VisionError::io(dir, e))?;
    }
    // Write to a temporary file and rename, so an interrupted save never leaves a torn file.
    let tmp = path.with_extension("safetensors.tmp");
    safetensors::serialize_to_file(
        tensors.iter().map(|(k, t)| (k.as_str(), t)),
        Some(meta),
        &tmp,
    )
    .map_err(|e| VisionError::io(&tmp, std::io::Error::other(e)))?;
    std::fs::rename(&tmp, path).map_err(|e| VisionError::io(path, e))?;
    Ok(())
}

fn metadata(spec: &ModelSpec) -> Result<HashMap<String, String>> {
    let mut m = HashMap::new();
    m.insert("format".into(), FORMAT.into());
    m.insert("architecture".into(), spec.architecture.name().into());
    let config = match &spec.architecture {
        Architecture::Compact(c) => serde_json::to_string(c)?,
        Architecture::Vgg16(c) => serde_json::to_string(c)?,
    };
    m.insert("config".into(), config);
    let [h, w] = spec.architecture.input_hw();
    m.insert("input_size".into(), format!("{h}x{w}"));
    m.insert(
        "normalisation".into(),
        serde_json::to_string(&spec.normalisation)?,
    );
    m.insert("dataset".into(), spec.provenance.dataset.clone());
    m.insert("room".into(), spec.provenance.room.clone());
    m.insert("training".into(), spec.provenance.training.clone());
    Ok(m)
}

/// A parsed model file: its spec, metadata and tensors (on the CPU).
pub(crate) struct RawFile {
    pub spec: ModelSpec,
    pub meta: HashMap<String, String>,
    pub tensors: HashMap<String, Tensor>,
}

pub(crate) fn read(path: &Path) -> Result<RawFile> {
    let bytes = std::fs::read(path).map_err(|e| VisionError::io(path, e))?;
    let bad = |p: P| VisionError::model_file(path, p);
    let st = SafeTensors::deserialize(&bytes).map_err(|e| bad(P::NotSafetensors(e.to_string())))?;
    let (_, header) =
        SafeTensors::read_metadata(&bytes).map_err(|e| bad(P::NotSafetensors(e.to_string())))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let spec = parse_spec(&meta).map_err(bad)?;
    let mut tensors = HashMap::new();
    for (name, view) in st.tensors() {
        let t = candle_core::safetensors::Load::load(&view, &Device::Cpu)?;
        tensors.insert(name, t);
    }
    Ok(RawFile {
        spec,
        meta,
        tensors,
    })
}

fn parse_spec(meta: &HashMap<String, String>) -> std::result::Result<ModelSpec, P> {
    let get = |k: &'static str| meta.get(k).ok_or(P::MissingMetadata(k));
    let format = get("format")?;
    if format != FORMAT {
        return Err(P::BadMetadata {
            key: "format",
            value: format.clone(),
            reason: format!("expected `{FORMAT}`"),
        });
    }
    let arch_name = get("architecture")?;
    let config = get("config")?;
    let bad_json = |key: &'static str, value: &String, e: serde_json::Error| P::BadMetadata {
        key,
        value: value.clone(),
        reason: e.to_string(),
    };
    let architecture = match arch_name.as_str() {
        "compact" => Architecture::Compact(
            serde_json::from_str::<CompactConfig>(config)
                .map_err(|e| bad_json("config", config, e))?,
        ),
        "vgg16" => Architecture::Vgg16(
            serde_json::from_str::<Vgg16Config>(config)
                .map_err(|e| bad_json("config", config, e))?,
        ),
        other => return Err(P::UnknownArchitecture(other.to_string())),
    };
    let size = get("input_size")?;
    let hw = parse_hw(size).ok_or_else(|| P::BadMetadata {
        key: "input_size",
        value: size.clone(),
        reason: "expected HxW, e.g. 224x224".into(),
    })?;
    if hw != architecture.input_hw() {
        return Err(P::WrongInputSize {
            h: hw[0],
            w: hw[1],
            reason: format!("the config says {:?}", architecture.input_hw()),
        });
    }
    let norm_s = get("normalisation")?;
    let normalisation: Normalisation =
        serde_json::from_str(norm_s).map_err(|e| bad_json("normalisation", norm_s, e))?;
    if normalisation
        .std
        .iter()
        .any(|s| !(s.is_finite() && *s > 0.0))
    {
        return Err(P::BadMetadata {
            key: "normalisation",
            value: norm_s.clone(),
            reason: "std must be > 0".into(),
        });
    }
    let opt = |k: &str| meta.get(k).cloned().unwrap_or_default();
    Ok(ModelSpec {
        architecture,
        normalisation,
        provenance: Provenance {
            dataset: opt("dataset"),
            room: opt("room"),
            training: opt("training"),
        },
    })
}

fn parse_hw(s: &str) -> Option<[usize; 2]> {
    let (h, w) = s.split_once('x')?;
    Some([h.trim().parse().ok()?, w.trim().parse().ok()?])
}

/// Loads a model file written by [`save`] (or a training checkpoint), checking that the
/// metadata is complete and that every tensor the architecture needs is present with the right
/// shape. The error says exactly what is wrong.
pub fn load(path: &Path, device: &Device) -> Result<LocNet> {
    let raw = read(path)?;
    let mut net = from_tensors(path, raw.spec, &raw.tensors, device, false)?;
    if let Some(t) = raw.meta.get(TURNS_KEY) {
        let turns: crate::views::TestTimeTurns = serde_json::from_str(t).map_err(|e| {
            VisionError::model_file(
                path,
                P::BadMetadata {
                    key: TURNS_KEY,
                    value: t.clone(),
                    reason: e.to_string(),
                },
            )
        })?;
        turns.validate().map_err(|reason| {
            VisionError::model_file(
                path,
                P::BadMetadata {
                    key: TURNS_KEY,
                    value: t.clone(),
                    reason,
                },
            )
        })?;
        net.set_turns(Some(turns))?;
    }
    if let Some(v) = raw.meta.get(REPAIR_KEY) {
        let on = match v.as_str() {
            "true" => true,
            "false" => false,
            _ => {
                return Err(VisionError::model_file(
                    path,
                    P::BadMetadata {
                        key: REPAIR_KEY,
                        value: v.clone(),
                        reason: "expected `true` or `false`".into(),
                    },
                ));
            }
        };
        net.set_repair_glitches(on);
    }
    Ok(net)
}

/// The metadata key of a model's test-time turns (JSON of [`crate::TestTimeTurns`]).
const TURNS_KEY: &str = "test_time_turns";
/// The metadata key saying whether a model repairs glitched frames (`true` or `false`).
const REPAIR_KEY: &str = "repair_glitches";

/// Averages the weights of model files (or training checkpoints) of one architecture: checkpoint
/// averaging, e.g. of a run's last epochs at a small learning rate, which lands nearer the middle
/// of the minimum the run was circling than any one of them (no batch-norm statistics to
/// recompute: neither architecture has batch norm). Every file is checked like [`load`] and must
/// have the first one's architecture, config and normalisation. The result keeps the first file's
/// provenance, its `training` metadata becoming `{"average_of": [file names], "training": ...}`.
pub fn average(paths: &[&Path], device: &Device) -> Result<LocNet> {
    let Some((first, rest)) = paths.split_first() else {
        return Err(VisionError::Config("nothing to average".into()));
    };
    let mut net = load(first, &Device::Cpu)?;
    let mut sums: Vec<(String, Tensor)> = net
        .named_vars()
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().to_dtype(DType::F64)))
        .map(|(n, t)| t.map(|t| (n, t)))
        .collect::<candle_core::Result<_>>()?;
    for path in rest {
        let other = load(path, &Device::Cpu)?;
        if let Some(what) = other.spec().network_difference(net.spec()) {
            let first = first.to_path_buf();
            return Err(VisionError::model_file(
                *path,
                P::NotAveragable { first, what },
            ));
        }
        for ((name, sum), (other_name, var)) in sums.iter_mut().zip(other.named_vars()) {
            debug_assert_eq!(*name, other_name, "same architecture, same sorted names");
            *sum = (&*sum + var.as_tensor().to_dtype(DType::F64)?)?;
        }
    }
    let n = paths.len() as f64;
    for ((_, sum), (_, var)) in sums.iter().zip(net.named_vars()) {
        var.set(&(sum / n)?.to_dtype(DType::F32)?)?;
    }
    let names: Vec<String> = paths
        .iter()
        .map(|p| {
            p.file_name()
                .map_or_else(|| p.display().to_string(), |f| f.to_string_lossy().into())
        })
        .collect();
    let mut provenance = net.spec().provenance.clone();
    let training = serde_json::from_str::<serde_json::Value>(&provenance.training)
        .unwrap_or(serde_json::Value::String(provenance.training.clone()));
    provenance.training =
        serde_json::json!({ "average_of": names, "training": training }).to_string();
    net.set_provenance(provenance);
    if device.is_cpu() {
        Ok(net)
    } else {
        let raw: HashMap<String, Tensor> = net
            .named_vars()
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect();
        from_tensors(first, net.spec().clone(), &raw, device, false)
    }
}

/// Builds a network for `spec` and fills it from `tensors`, checking names and shapes.
/// With `allow_missing_head`, classifier tensors that are absent or of another shape keep their
/// fresh initialisation (to fine-tune from ImageNet weights).
pub(crate) fn from_tensors(
    path: &Path,
    spec: ModelSpec,
    tensors: &HashMap<String, Tensor>,
    device: &Device,
    allow_missing_head: bool,
) -> Result<LocNet> {
    let net = LocNet::new(spec, device, 0)?;
    let vars = net.vars_unshared(); // written before the network is returned
    let is_head =
        |n: &str| n.starts_with("classifier") || n.starts_with("head") || n.starts_with("hidden");
    let bad = |p: P| VisionError::model_file(path, p);
    for (name, var) in &vars {
        let Some(t) = tensors.get(name) else {
            if allow_missing_head && is_head(name) {
                continue;
            }
            return Err(bad(P::MissingTensor(name.clone())));
        };
        if t.dims() != var.dims() {
            if allow_missing_head && is_head(name) {
                continue;
            }
            if let (Architecture::Compact(c), true) = (
                &net.spec().architecture,
                name == "head.weight" || name == "hidden.weight",
            ) {
                let [h, w] = c.input_hw;
                return Err(bad(P::WrongInputSize {
                    h,
                    w,
                    reason: format!(
                        "`{name}` takes {} features, a {h}x{w} input gives {}",
                        t.dims().get(1).copied().unwrap_or(0),
                        var.dims()[1]
                    ),
                }));
            }
            return Err(bad(P::WrongShape {
                name: name.clone(),
                expected: var.dims().to_vec(),
                found: t.dims().to_vec(),
            }));
        }
    }
    let known: std::collections::HashSet<&str> = vars.iter().map(|(n, _)| n.as_str()).collect();
    let mut extra: Vec<&String> = tensors
        .keys()
        .filter(|n| !known.contains(n.as_str()) && !n.starts_with(OPTIM_PREFIX))
        .collect();
    extra.sort();
    if let Some(n) = extra.iter().find(|n| !(allow_missing_head && is_head(n))) {
        return Err(bad(P::UnexpectedTensor((*n).clone())));
    }
    for (name, var) in &vars {
        if let Some(t) = tensors.get(name).filter(|t| t.dims() == var.dims()) {
            var.set(&t.to_dtype(DType::F32)?.to_device(device)?)?;
        }
    }
    Ok(net)
}

/// Loads a VGG-16 state dict exported from torchvision (`safetensors.torch.save_file(
/// model.state_dict(), path)`), with no metadata. The head layout ([`VggHead`]) and the width
/// are detected from the tensor names and shapes. If the file's classifier is not a 4-output
/// one (e.g. ImageNet's 1000 classes) and `new_head` is true, the convolutional features are
/// loaded and a fresh `Linear(25088, 4)` head is initialised; otherwise that is an error.
pub fn load_torchvision_vgg16(
    path: &Path,
    device: &Device,
    input_hw: [usize; 2],
    normalisation: Normalisation,
    new_head: bool,
) -> Result<LocNet> {
    let bytes = std::fs::read(path).map_err(|e| VisionError::io(path, e))?;
    let bad = |p: P| VisionError::model_file(path, p);
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| bad(P::NotSafetensors(e.to_string())))?;
    let f0 = tensors
        .get("features.0.weight")
        .ok_or_else(|| bad(P::MissingTensor("features.0.weight".into())))?;
    let c0 = f0.dims()[0];
    if c0 == 0 || 64 % c0 != 0 {
        return Err(bad(P::WrongShape {
            name: "features.0.weight".into(),
            expected: vec![64, 3, 3, 3],
            found: f0.dims().to_vec(),
        }));
    }
    let four = |n: &str| tensors.get(n).is_some_and(|t| t.dims().first() == Some(&4));
    let head = if four("classifier.weight") {
        VggHead::Linear
    } else if four("classifier.6.weight") {
        VggHead::Classifier
    } else if new_head {
        VggHead::Linear
    } else {
        return Err(bad(P::MissingTensor(
            "classifier.weight or classifier.6.weight with 4 outputs (pass new_head to start a fresh head)".into(),
        )));
    };
    let spec = ModelSpec {
        architecture: Architecture::Vgg16(Vgg16Config {
            width_div: 64 / c0,
            head,
            input_hw,
            ..Default::default()
        }),
        normalisation,
        provenance: Provenance {
            dataset: String::new(),
            room: String::new(),
            training: format!("torchvision weights from {}", path.display()),
        },
    };
    from_tensors(path, spec, &tensors, device, new_head)
}

/// Loads a plain state dict (safetensors without our metadata, e.g. written by PyTorch's
/// `safetensors.torch.save_file(model.state_dict(), path)`) into a network described by
/// `spec`, with the same name and shape checks as [`load`].
pub fn load_state_dict(path: &Path, spec: ModelSpec, device: &Device) -> Result<LocNet> {
    let bytes = std::fs::read(path).map_err(|e| VisionError::io(path, e))?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| VisionError::model_file(path, P::NotSafetensors(e.to_string())))?;
    from_tensors(path, spec, &tensors, device, false)
}

impl LocNet {
    /// [`load`] as a constructor.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        load(path, device)
    }
    /// [`save`] as a method.
    pub fn save(&self, path: &Path) -> Result<()> {
        save(self, path)
    }
}
