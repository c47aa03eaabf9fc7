//! `vision`: the localization CNNs of the blimp, in Candle.
//!
//! A network regresses the blimp's horizontal pose `(x, y, cos psi, sin psi)` from one camera
//! image (after "A Deep Learning Approach to Localization for Navigation on a Miniature
//! Autonomous Blimp"). Principal types:
//!
//! * [`LocNet`]: a network with its weights, input size and normalisation; [`LocNet::predict`]
//!   turns images into [`Pose2`]s. Architectures: [`Compact`] (default, real-time on two CPU
//!   cores) and [`Vgg16`] (the paper's, torchvision's layout).
//! * Model files: [`save`], [`load`] (safetensors with metadata, checked on load),
//!   [`load_torchvision_vgg16`] for weights exported from torchvision.
//! * Training: [`train`] with [`TrainConfig`] (the paper's recipe as defaults: L1 loss, SGD
//!   momentum 0.9 ([`SgdMomentum`]), batch 16, 25 epochs, [`StepLr`] every epoch).
//! * Evaluation: [`evaluate`] -> [`EvalReport`] (Table I of the paper), [`write_eval_report`].
//! * Ablation (Fig. 5): [`ablate`], [`write_ablation`].
//! * Benchmarks: [`bench_inference`], [`bench_train_step`].
//! * CPU kernels: [`kernels`] (NHWC im2col + gemm convolution as Candle custom ops).
//!
//! Data comes in through the [`Samples`] trait.
//!
//! ```
//! # fn main() -> vision::Result<()> {
//! use vision::{Architecture, CompactConfig, LocNet, ModelSpec};
//! let arch = Architecture::Compact(CompactConfig { input_hw: [64, 64], ..Default::default() });
//! let net = LocNet::new(ModelSpec { architecture: arch, ..Default::default() }, &candle_core::Device::Cpu, 7)?;
//! let poses = net.predict(&[image::RgbImage::new(64, 64)])?;
//! assert!(poses[0].yaw_rad.abs() <= std::f32::consts::PI);
//! # Ok(()) }
//! ```

#![warn(missing_docs)]

mod ablation;
mod bench;
mod data;
mod error;
mod eval;
pub mod glitch;
pub mod kernels;
mod modelfile;
mod models;
mod optim;
mod plot;
mod results;
mod train;
mod views;

pub use ablation::{AblationConfig, AblationMap, ablate, write_ablation};
pub use bench::{InferenceTiming, TrainStepTiming, bench_inference, bench_train_step};
pub use data::{AugmentFn, ColourJitter, InMemorySamples, LabelledImage, Samples};
pub use error::{ModelFileProblem, Result, VisionError};
pub use eval::{
    ErrorStats, EvalReport, Prediction, SessionReport, evaluate, evaluate_with_loss,
    validation_loss, write_eval_report,
};
pub use modelfile::{FORMAT, average, load, load_state_dict, load_torchvision_vgg16, save};
pub use models::{
    Architecture, Compact, CompactConfig, ConvBackend, LocNet, ModelSpec, Normalisation, Pose2,
    Provenance, Vgg16, Vgg16Config, VggHead, adaptive_avg_pool2d, images_to_tensor,
    outputs_to_poses,
};
pub use optim::{Adam, AdamParams, SgdMomentum, SgdParams, StepLr};
pub use train::{
    EpochStats, LrSchedule, TrainConfig, TrainHooks, TrainReport, checkpoint_path, l1_loss, train,
};
pub use views::{TestTimeTurns, ViewAugment, ViewCamera};
