//! What evaluation and training produce, per image ([`Prediction`]) and per epoch
//! ([`EpochStats`]): the records the reports and the plots read. Their own module, so the plots
//! depend on the records and not on the code that makes them.

use serde::{Deserialize, Serialize};

use geometry::wrap_pi_f32;

use crate::models::Pose2;

/// One evaluated sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// Index in the sample source.
    pub index: usize,
    /// Session of the sample.
    pub session: String,
    /// True pose.
    pub truth: Pose2,
    /// Estimated pose.
    pub pred: Pose2,
    /// Raw network output `(x, y, cos, sin)`.
    pub raw: [f32; 4],
}

impl Prediction {
    /// |x error|, metres.
    pub fn x_err_m(&self) -> f32 {
        (self.pred.x_m - self.truth.x_m).abs()
    }
    /// |y error|, metres.
    pub fn y_err_m(&self) -> f32 {
        (self.pred.y_m - self.truth.y_m).abs()
    }
    /// 2-D position error, metres.
    pub fn pos_err_m(&self) -> f32 {
        self.x_err_m().hypot(self.y_err_m())
    }
    /// Absolute heading error, degrees in [0, 180].
    pub fn heading_err_deg(&self) -> f32 {
        wrap_pi_f32(self.pred.yaw_rad - self.truth.yaw_rad)
            .abs()
            .to_degrees()
    }
}

/// Figures of one epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochStats {
    /// Epoch, 0-based.
    pub epoch: usize,
    /// Learning rate used.
    pub lr: f64,
    /// Mean L1 training loss.
    pub train_loss: f32,
    /// Mean L1 validation loss (`None` without a validation set).
    pub val_loss: Option<f32>,
    /// Mean validation 2-D position error, metres.
    pub val_pos_err_m: Option<f32>,
    /// Mean validation heading error, degrees.
    pub val_heading_err_deg: Option<f32>,
    /// Training throughput, images per second (forward + backward + update + loading).
    pub images_per_s: f32,
    /// Wall time of the epoch including validation, seconds.
    pub seconds: f32,
}
