//! The onboard camera: intrinsics (a wide FPV lens by default), its mounting on the gondola, and
//! the pose it is carried at.

use geometry::{Vector3, body_to_ned};
use serde::{Deserialize, Serialize};

use crate::BlimpState;

/// The blimp's pose as the camera needs it (a subset of [`BlimpState`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Position of the body origin, local NED, m (height is `-z`).
    pub position_ned_m: [f64; 3],
    /// Heading, rad, 0 along +x (north), positive clockwise seen from above.
    pub yaw_rad: f64,
    /// Roll, rad, positive right side down.
    pub roll_rad: f64,
    /// Pitch, rad, positive nose up.
    pub pitch_rad: f64,
}

impl Pose {
    /// Level pose at `(x, y)`, `height_m` above the floor, facing `yaw_rad`.
    pub fn level(x_m: f64, y_m: f64, height_m: f64, yaw_rad: f64) -> Self {
        Self {
            position_ned_m: [x_m, y_m, -height_m],
            yaw_rad,
            roll_rad: 0.0,
            pitch_rad: 0.0,
        }
    }
}

impl From<&BlimpState> for Pose {
    fn from(s: &BlimpState) -> Self {
        Self {
            position_ned_m: s.position_ned_m,
            yaw_rad: s.yaw_rad,
            roll_rad: s.roll_rad,
            pitch_rad: s.pitch_rad,
        }
    }
}

/// The camera model: a pinhole with optional radial distortion, square pixels and the principal
/// point at the image centre, mounted on the gondola looking forward.
///
/// Ray model: pixel `(u, v)` (continuous, pixel `i` covers `[i, i+1)`) has distorted normalised
/// coordinates `d = ((u - w/2) / f, (v - h/2) / f)` with `f = (w/2) / tan(hfov/2)`; its ray in the
/// camera frame (x right, y down, z forward) is `(d (1 + k1 |d|^2), 1)`. `k1 = 0` is a pinhole
/// whose horizontal field of view is exactly `hfov_deg`; `k1 > 0` widens the edges (barrel
/// distortion, as FPV lenses have).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraModel {
    /// Image width, px (default 224).
    pub width_px: u32,
    /// Image height, px (default 224).
    pub height_px: u32,
    /// Horizontal field of view before distortion, degrees (default 100, a wide FPV lens).
    pub hfov_deg: f64,
    /// Radial distortion coefficient (default 0; see the type's docs).
    pub k1: f64,
    /// Camera position in the body frame (forward, right, down), m (default 0).
    pub offset_body_m: [f64; 3],
    /// Tilt of the optical axis above the body's forward axis, degrees, positive up (default 0).
    pub tilt_deg: f64,
}

impl Default for CameraModel {
    fn default() -> Self {
        Self {
            width_px: 224,
            height_px: 224,
            hfov_deg: 100.0,
            k1: 0.0,
            offset_body_m: [0.0; 3],
            tilt_deg: 0.0,
        }
    }
}

/// The camera's axes and origin in the room frame for one pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraFrame {
    /// Optical centre, NED, m.
    pub origin: [f64; 3],
    /// Image x axis (right), unit vector in NED.
    pub right: [f64; 3],
    /// Image y axis (down), unit vector in NED.
    pub down: [f64; 3],
    /// Optical axis (forward), unit vector in NED.
    pub forward: [f64; 3],
}

/// A camera model that cannot be used.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("camera: {field} = {value} is invalid, expected {expected}")]
pub struct CameraError {
    /// The field.
    pub field: &'static str,
    /// The value found.
    pub value: f64,
    /// What it must be.
    pub expected: &'static str,
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

impl CameraModel {
    /// A model of the given size with the other defaults.
    pub fn with_size(width_px: u32, height_px: u32) -> Self {
        Self {
            width_px,
            height_px,
            ..Self::default()
        }
    }

    /// Checks the values.
    pub fn validate(&self) -> Result<(), CameraError> {
        let err = |field, value: f64, expected| {
            Err(CameraError {
                field,
                value,
                expected,
            })
        };
        if self.width_px == 0 || self.width_px > 8192 {
            return err("width_px", f64::from(self.width_px), "1 to 8192");
        }
        if self.height_px == 0 || self.height_px > 8192 {
            return err("height_px", f64::from(self.height_px), "1 to 8192");
        }
        if !(self.hfov_deg > 1.0 && self.hfov_deg < 170.0) {
            return err("hfov_deg", self.hfov_deg, "in (1, 170)");
        }
        if !(self.k1.is_finite() && self.k1 > -0.3 && self.k1 < 2.0) {
            return err("k1", self.k1, "in (-0.3, 2)");
        }
        if !self.tilt_deg.is_finite() || self.tilt_deg.abs() >= 80.0 {
            return err("tilt_deg", self.tilt_deg, "in (-80, 80)");
        }
        if !self
            .offset_body_m
            .iter()
            .all(|v| v.is_finite() && v.abs() < 2.0)
        {
            return err("offset_body_m", self.offset_body_m[0], "finite, |v| < 2 m");
        }
        Ok(())
    }

    /// Focal length, px.
    pub fn focal_px(&self) -> f64 {
        f64::from(self.width_px) / 2.0 / (self.hfov_deg.to_radians() / 2.0).tan()
    }

    /// The camera's origin and axes in the room frame at `pose`.
    pub fn frame(&self, pose: &Pose) -> CameraFrame {
        let r = body_to_ned(pose.yaw_rad, pose.pitch_rad, pose.roll_rad);
        // The camera's axes in the body frame: forward and down tilted up by `tilt_deg` about
        // the body's right axis.
        let (st, ct) = self.tilt_deg.to_radians().sin_cos();
        let forward = r * Vector3::new(ct, 0.0, -st);
        let down = r * Vector3::new(st, 0.0, ct);
        let right = r * Vector3::y();
        let origin = Vector3::from(pose.position_ned_m) + r * Vector3::from(self.offset_body_m);
        CameraFrame {
            origin: origin.into(),
            right: right.into(),
            down: down.into(),
            forward: forward.into(),
        }
    }

    /// The ray of continuous pixel `(u, v)` in the camera frame (x right, y down, z = 1).
    pub fn ray_camera(&self, u: f64, v: f64) -> [f64; 3] {
        let f = self.focal_px();
        let dx = (u - f64::from(self.width_px) / 2.0) / f;
        let dy = (v - f64::from(self.height_px) / 2.0) / f;
        let s = 1.0 + self.k1 * (dx * dx + dy * dy);
        [dx * s, dy * s, 1.0]
    }

    /// Where the room point `point_ned_m` appears in the image at `pose`: continuous pixel
    /// coordinates `(u, v)` (pixel `i` covers `[i, i+1)`), or `None` behind the camera. The result
    /// may lie outside the image.
    pub fn project(&self, pose: &Pose, point_ned_m: [f64; 3]) -> Option<[f64; 2]> {
        let fr = self.frame(pose);
        let v = [
            point_ned_m[0] - fr.origin[0],
            point_ned_m[1] - fr.origin[1],
            point_ned_m[2] - fr.origin[2],
        ];
        let z = dot(v, fr.forward);
        if z <= 1e-9 {
            return None;
        }
        let (xu, yu) = (dot(v, fr.right) / z, dot(v, fr.down) / z);
        // Invert d (1 + k1 |d|^2) = undistorted by fixed-point iteration (k1 is small).
        let (mut xd, mut yd) = (xu, yu);
        if self.k1 != 0.0 {
            for _ in 0..50 {
                let s = 1.0 + self.k1 * (xd * xd + yd * yd);
                (xd, yd) = (xu / s, yu / s);
            }
        }
        let f = self.focal_px();
        Some([
            f64::from(self.width_px) / 2.0 + xd * f,
            f64::from(self.height_px) / 2.0 + yd * f,
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn level_camera_axes_follow_heading() {
        let cam = CameraModel::default();
        let fr = cam.frame(&Pose::level(0.0, 0.0, 1.5, 0.0));
        assert_eq!(fr.forward, [1.0, 0.0, 0.0]);
        assert_eq!(fr.origin, [0.0, 0.0, -1.5]);
        let east = cam.frame(&Pose::level(0.0, 0.0, 1.5, std::f64::consts::FRAC_PI_2));
        assert!((east.forward[1] - 1.0).abs() < 1e-12 && (east.right[0] + 1.0).abs() < 1e-12);
    }

    #[test]
    fn project_inverts_the_ray_model() {
        let cam = CameraModel {
            k1: 0.2,
            tilt_deg: 10.0,
            offset_body_m: [0.1, 0.0, 0.05],
            ..CameraModel::default()
        };
        let pose = Pose {
            position_ned_m: [0.3, -0.2, -1.4],
            yaw_rad: 0.7,
            roll_rad: 0.05,
            pitch_rad: -0.04,
        };
        let fr = cam.frame(&pose);
        for (u, v) in [(10.5, 20.5), (112.0, 112.0), (200.0, 5.0)] {
            let r = cam.ray_camera(u, v);
            let p: Vec<f64> = (0..3)
                .map(|i| {
                    fr.origin[i]
                        + 2.0 * (r[0] * fr.right[i] + r[1] * fr.down[i] + r[2] * fr.forward[i])
                })
                .collect();
            let px = cam.project(&pose, [p[0], p[1], p[2]]).expect("in front");
            assert!(
                (px[0] - u).abs() < 1e-6 && (px[1] - v).abs() < 1e-6,
                "{px:?} vs ({u}, {v})"
            );
        }
    }
}
