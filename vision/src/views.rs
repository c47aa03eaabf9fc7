//! Synthetic views: a labelled image turned into the image the same camera would have taken
//! after rotating about its own centre, with the label moved to match.
//!
//! A rotation of a camera about its centre changes no parallax, so the new image is an exact
//! warp of the old one (a homography for a pinhole; with radial distortion, the warp through the
//! distortion model) except for a strip at the border that the old image never saw, which is
//! filled with the nearest edge pixel. Turning about the vertical by `d` adds `d` to the
//! heading; rolling about the optical axis or pitching about the camera's x axis leaves the
//! position and the heading as they are (to first order in the body's roll and pitch, which the
//! label does not carry). One recorded frame then teaches every heading within a few degrees
//! of its own, which a dataset of 10,000 frames along a few walks otherwise sees once.
//!
//! The camera model is the renderer's (`sim::render::CameraModel`): pixel `i` covers
//! `[i, i+1)`, normalised coordinates `d = ((u - w/2) / f, (v - h/2) / f)` with
//! `f = (w/2) / tan(hfov/2)`, ray `(d (1 + k1 |d|^2), 1)` in the camera frame (x right, y down,
//! z forward), mounted `tilt_deg` up from the body's forward axis at `offset_body_m`.

use geometry::{Rotation3, Vector2, Vector3, heading_to_ned, wrap_pi};
use image::RgbImage;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::models::Pose2;

/// The camera that took a dataset's frames (the `[camera]` table of its `dataset.toml`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewCamera {
    /// Horizontal field of view before distortion, degrees, in (1, 170).
    pub hfov_deg: f64,
    /// Radial distortion coefficient (0: a pinhole), at least 0.
    pub k1: f64,
    /// Tilt of the optical axis above the body's forward axis, degrees, in (-80, 80).
    pub tilt_deg: f64,
    /// Camera position in the body frame (forward, right, down), m.
    pub offset_body_m: [f64; 3],
}

impl Default for ViewCamera {
    /// The renderer's default camera: 100 deg, no distortion, level, at the body origin.
    fn default() -> Self {
        Self {
            hfov_deg: 100.0,
            k1: 0.0,
            tilt_deg: 0.0,
            offset_body_m: [0.0; 3],
        }
    }
}

/// Random rotations of the camera about its centre, drawn per training sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewAugment {
    /// Share of samples turned (0..=1); the others are left as recorded.
    pub probability: f64,
    /// Largest turn about the vertical, degrees (drawn uniformly in `[-max, max]`); in
    /// [0, 45].
    pub max_yaw_deg: f64,
    /// Largest roll about the optical axis, degrees; in [0, 20].
    pub max_roll_deg: f64,
    /// Largest pitch about the camera's x axis, degrees; in [0, 20].
    pub max_pitch_deg: f64,
    /// The camera the frames were taken with.
    pub camera: ViewCamera,
}

impl Default for ViewAugment {
    /// Three samples in four turned by up to 10 deg, rolled and pitched by up to 3 deg, with the
    /// renderer's default camera.
    fn default() -> Self {
        Self {
            probability: 0.75,
            max_yaw_deg: 10.0,
            max_roll_deg: 3.0,
            max_pitch_deg: 3.0,
            camera: ViewCamera::default(),
        }
    }
}

impl ViewAugment {
    /// Checks the ranges the fields' docs give.
    pub fn validate(&self) -> Result<(), String> {
        let c = &self.camera;
        let checks = [
            (
                "probability",
                self.probability,
                (0.0..=1.0).contains(&self.probability),
            ),
            (
                "max_yaw_deg",
                self.max_yaw_deg,
                (0.0..=45.0).contains(&self.max_yaw_deg),
            ),
            (
                "max_roll_deg",
                self.max_roll_deg,
                (0.0..=20.0).contains(&self.max_roll_deg),
            ),
            (
                "max_pitch_deg",
                self.max_pitch_deg,
                (0.0..=20.0).contains(&self.max_pitch_deg),
            ),
            (
                "camera.hfov_deg",
                c.hfov_deg,
                c.hfov_deg > 1.0 && c.hfov_deg < 170.0,
            ),
            ("camera.k1", c.k1, c.k1.is_finite() && c.k1 >= 0.0),
            ("camera.tilt_deg", c.tilt_deg, c.tilt_deg.abs() < 80.0),
        ];
        for (name, v, ok) in checks {
            if !ok {
                return Err(format!("view augmentation: {name} = {v} is out of range"));
            }
        }
        if c.offset_body_m.iter().any(|v| !v.is_finite()) {
            return Err("view augmentation: camera.offset_body_m must be finite".into());
        }
        Ok(())
    }

    /// Draws a rotation and applies it: `img` becomes the turned camera's image and `pose` its
    /// label. With probability `1 - probability` nothing changes (one draw from `rng` either
    /// way, three more when turned).
    pub fn apply(&self, img: &mut RgbImage, pose: &mut Pose2, rng: &mut ChaCha8Rng) {
        if rng.gen_range(0.0..1.0) >= self.probability {
            return;
        }
        let mut draw = |max_deg: f64| {
            if max_deg > 0.0 {
                rng.gen_range(-max_deg..=max_deg).to_radians()
            } else {
                0.0
            }
        };
        let (yaw, roll, pitch) = (
            draw(self.max_yaw_deg),
            draw(self.max_roll_deg),
            draw(self.max_pitch_deg),
        );
        self.turn(img, pose, yaw, roll, pitch);
    }

    /// The image and label after turning by `yaw_rad` about the vertical (positive clockwise
    /// seen from above, as the heading), then `roll_rad` about the optical axis and
    /// `pitch_rad` about the camera's x axis (right).
    pub fn turn(
        &self,
        img: &mut RgbImage,
        pose: &mut Pose2,
        yaw_rad: f64,
        roll_rad: f64,
        pitch_rad: f64,
    ) {
        warp(&self.camera, img, yaw_rad, roll_rad, pitch_rad);
        // The camera stays where it was; the body origin, `offset` from it, swings round it.
        let psi = f64::from(pose.yaw_rad);
        let (x0, y0) = swing(&self.camera, psi);
        let (x1, y1) = swing(&self.camera, psi + yaw_rad);
        pose.x_m += (x0 - x1) as f32;
        pose.y_m += (y0 - y1) as f32;
        pose.yaw_rad = wrap_pi(psi + yaw_rad) as f32;
    }
}

/// The camera's horizontal offset from the body origin in the room frame at heading `psi`, m.
fn swing(camera: &ViewCamera, psi_rad: f64) -> (f64, f64) {
    let [forward, right, _] = camera.offset_body_m;
    let ne = heading_to_ned(psi_rad) * Vector2::new(forward, right);
    (ne.x, ne.y)
}

/// `img` as `camera` sees it after turning by `yaw_rad` about the body's vertical, then
/// `roll_rad` about the optical axis and `pitch_rad` about the camera's x axis.
fn warp(cam: &ViewCamera, img: &mut RgbImage, yaw_rad: f64, roll_rad: f64, pitch_rad: f64) {
    let (st, ct) = cam.tilt_deg.to_radians().sin_cos();
    // The body's down axis in the camera frame (x right, y down, z forward), the camera
    // tilted up by `tilt` about the body's right axis.
    let down = Vector3::new(0.0, ct, -st);
    // A new-camera ray r seen in the old camera's frame: q r (right-handed rotations).
    let q = Rotation3::from_scaled_axis(down * yaw_rad)
        * Rotation3::from_scaled_axis(Vector3::z() * roll_rad)
        * Rotation3::from_scaled_axis(Vector3::x() * pitch_rad);
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return;
    }
    let f = w as f64 / 2.0 / (cam.hfov_deg.to_radians() / 2.0).tan();
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let src = img.clone();
    let raw = src.as_raw();
    let k1 = cam.k1;
    let (wf, hf) = ((w - 1) as f64, (h - 1) as f64);
    for (v, row) in img.chunks_exact_mut(3 * w).enumerate() {
        let dy = (v as f64 + 0.5 - cy) / f;
        for (u, px) in row.chunks_exact_mut(3).enumerate() {
            let dx = (u as f64 + 0.5 - cx) / f;
            let p = if k1 == 0.0 {
                // `g` below is exactly 1.
                q * Vector3::new(dx, dy, 1.0)
            } else {
                let g = 1.0 + k1 * (dx * dx + dy * dy);
                q * Vector3::new(dx * g, dy * g, 1.0)
            };
            let (mut sx, mut sy) = if p[2] > 1e-6 {
                (p[0] / p[2], p[1] / p[2])
            } else {
                // Behind the old camera: the nearest edge in that direction.
                (p[0] * 1e6, p[1] * 1e6)
            };
            if k1 > 0.0 {
                // Undo the distortion: rho (1 + k1 rho^2) = |s|, by Newton from rho = |s|.
                let m = (sx * sx + sy * sy).sqrt();
                if m > 0.0 {
                    let mut rho = m;
                    for _ in 0..8 {
                        let fv = rho * (1.0 + k1 * rho * rho) - m;
                        if fv == 0.0 {
                            break; // a fixed point: the steps left would not move it
                        }
                        rho -= fv / (1.0 + 3.0 * k1 * rho * rho);
                    }
                    sx *= rho / m;
                    sy *= rho / m;
                }
            }
            // Pixel centres are at i + 0.5; sample bilinearly, clamped to the edge. The
            // coordinates are >= 0 (or NaN, read as 0), so `as usize` is their floor.
            let fu = (sx * f + cx - 0.5).clamp(0.0, wf);
            let fv = (sy * f + cy - 0.5).clamp(0.0, hf);
            let (u0, v0) = (fu as usize, fv as usize);
            let (u1, v1) = ((u0 + 1).min(w - 1), (v0 + 1).min(h - 1));
            let (au, av) = (fu - u0 as f64, fv - v0 as f64);
            let (r0, r1) = (v0 * w, v1 * w);
            let (i00, i10, i01, i11) = ((r0 + u0) * 3, (r0 + u1) * 3, (r1 + u0) * 3, (r1 + u1) * 3);
            let (p00, p10, p01, p11) = (
                &raw[i00..i00 + 3],
                &raw[i10..i10 + 3],
                &raw[i01..i01 + 3],
                &raw[i11..i11 + 3],
            );
            for (c, out) in px.iter_mut().enumerate() {
                let top = f64::from(p00[c]) * (1.0 - au) + f64::from(p10[c]) * au;
                let bottom = f64::from(p01[c]) * (1.0 - au) + f64::from(p11[c]) * au;
                *out = crate::data::round_to_u8_f64(top * (1.0 - av) + bottom * av);
            }
        }
    }
}

/// Test-time turns: the network sees each image turned by every one of `turns_deg` (through
/// the lens, as [`ViewAugment`] turns training images), each prediction is turned back (its
/// heading less the turn, its position corrected for the camera's offset), and the predictions
/// are averaged: the position as a mean, the heading as the mean of its unit vectors. It costs
/// one inference per turn. Stored in the model file (`test_time_turns`), so a model that
/// `blimp adapt` found better with it flies with it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestTimeTurns {
    /// The turns, degrees: 1 to 9 of them, each within 45 deg (0 is the image as it is).
    pub turns_deg: Vec<f64>,
    /// The camera the images come from.
    pub camera: ViewCamera,
}

impl TestTimeTurns {
    /// Checks the ranges the fields' docs give.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=9).contains(&self.turns_deg.len()) {
            return Err(format!(
                "test-time turns: {} turns (1 to 9)",
                self.turns_deg.len()
            ));
        }
        if let Some(t) = self
            .turns_deg
            .iter()
            .find(|t| !(t.is_finite() && t.abs() <= 45.0))
        {
            return Err(format!("test-time turns: a turn of {t} deg (at most 45)"));
        }
        ViewAugment {
            camera: self.camera,
            ..ViewAugment::default()
        }
        .validate()
    }

    /// The views of one image, one per turn.
    pub(crate) fn views(&self, img: &RgbImage) -> Vec<RgbImage> {
        self.turns_deg
            .iter()
            .map(|&t| {
                let mut v = img.clone();
                if t != 0.0 {
                    warp(&self.camera, &mut v, t.to_radians(), 0.0, 0.0);
                }
                v
            })
            .collect()
    }

    /// One image's output `(x, y, cos, sin)` from its views' outputs (in the order of
    /// `turns_deg`).
    pub(crate) fn combine(&self, outputs: &[[f32; 4]]) -> [f32; 4] {
        let k = outputs.len().max(1) as f64;
        // Each view's heading vector turned back by its turn.
        let back: Vec<(f64, f64)> = outputs
            .iter()
            .zip(&self.turns_deg)
            .map(|(o, t)| {
                let (s, c) = t.to_radians().sin_cos();
                let (oc, os) = (f64::from(o[2]), f64::from(o[3]));
                (oc * c + os * s, os * c - oc * s)
            })
            .collect();
        let (mc, ms) = back
            .iter()
            .fold((0.0, 0.0), |(a, b), (c, s)| (a + c / k, b + s / k));
        let psi = ms.atan2(mc);
        // A view turned by t put the body origin where the camera's offset swung it.
        let (x0, y0) = swing(&self.camera, psi);
        let (mut x, mut y) = (0.0, 0.0);
        for (o, t) in outputs.iter().zip(&self.turns_deg) {
            let (x1, y1) = swing(&self.camera, psi + t.to_radians());
            x += (f64::from(o[0]) - (x0 - x1)) / k;
            y += (f64::from(o[1]) - (y0 - y1)) / k;
        }
        [x as f32, y as f32, mc as f32, ms as f32]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn combining_views_turns_each_back_and_undoes_the_offsets_swing() {
        // A camera 0.3 m ahead of and 0.1 m right of the body origin, and a network that is
        // exact: the view turned by t shows the body where `turn` would put its label.
        let camera = ViewCamera {
            offset_body_m: [0.3, 0.1, 0.0],
            ..ViewCamera::default()
        };
        let turns = TestTimeTurns {
            turns_deg: vec![0.0, -8.0, 4.0],
            camera,
        };
        let view = ViewAugment {
            camera,
            ..ViewAugment::default()
        };
        let truth = Pose2 {
            x_m: 0.4,
            y_m: -0.7,
            yaw_rad: 3.0,
        };
        let outputs: Vec<[f32; 4]> = turns
            .turns_deg
            .iter()
            .map(|t| {
                let mut img = RgbImage::new(8, 8);
                let mut p = truth;
                view.turn(&mut img, &mut p, t.to_radians(), 0.0, 0.0);
                p.to_target()
            })
            .collect();
        let [x, y, c, s] = turns.combine(&outputs);
        assert!(
            (x - truth.x_m).abs() < 1e-5 && (y - truth.y_m).abs() < 1e-5,
            "{x} {y}"
        );
        let yaw = s.atan2(c);
        assert!((yaw - truth.yaw_rad).abs() < 1e-5, "{yaw}");
        assert!(
            ((c * c + s * s).sqrt() - 1.0).abs() < 1e-5,
            "views that agree keep unit norm"
        );
        // Views that disagree on the heading shrink its vector (the runtime's "not recognised").
        let mut wild = outputs.clone();
        wild[1][2] = -wild[1][2];
        wild[1][3] = -wild[1][3];
        let [_, _, c, s] = turns.combine(&wild);
        assert!((c * c + s * s).sqrt() < 0.5);
    }

    #[test]
    fn turns_out_of_range_are_refused() {
        let ok = TestTimeTurns {
            turns_deg: vec![0.0, 8.0],
            camera: ViewCamera::default(),
        };
        assert!(ok.validate().is_ok());
        for bad in [vec![], vec![0.0; 10], vec![46.0], vec![f64::NAN]] {
            let t = TestTimeTurns {
                turns_deg: bad.clone(),
                ..ok.clone()
            };
            assert!(t.validate().is_err(), "{bad:?}");
        }
    }

    /// `warp` as first written (libm's `floor` and `round`, eight Newton steps always): the
    /// faster one must give the same bytes.
    fn warp_reference(
        cam: &ViewCamera,
        img: &mut RgbImage,
        yaw_rad: f64,
        roll_rad: f64,
        pitch_rad: f64,
    ) {
        let (st, ct) = cam.tilt_deg.to_radians().sin_cos();
        // The body's down axis in the camera frame (x right, y down, z forward), the camera
        // tilted up by `tilt` about the body's right axis.
        let down = Vector3::new(0.0, ct, -st);
        // A new-camera ray r seen in the old camera's frame: q r (right-handed rotations).
        let q = Rotation3::from_scaled_axis(down * yaw_rad)
            * Rotation3::from_scaled_axis(Vector3::z() * roll_rad)
            * Rotation3::from_scaled_axis(Vector3::x() * pitch_rad);
        let (w, h) = (img.width() as usize, img.height() as usize);
        if w == 0 || h == 0 {
            return;
        }
        let f = w as f64 / 2.0 / (cam.hfov_deg.to_radians() / 2.0).tan();
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let src = img.clone();
        let raw = src.as_raw();
        let k1 = cam.k1;
        for (v, row) in img.chunks_exact_mut(3 * w).enumerate() {
            let dy = (v as f64 + 0.5 - cy) / f;
            for (u, px) in row.chunks_exact_mut(3).enumerate() {
                let dx = (u as f64 + 0.5 - cx) / f;
                let g = 1.0 + k1 * (dx * dx + dy * dy);
                let p = q * Vector3::new(dx * g, dy * g, 1.0);
                let (mut sx, mut sy) = if p[2] > 1e-6 {
                    (p[0] / p[2], p[1] / p[2])
                } else {
                    // Behind the old camera: the nearest edge in that direction.
                    (p[0] * 1e6, p[1] * 1e6)
                };
                if k1 > 0.0 {
                    // Undo the distortion: rho (1 + k1 rho^2) = |s|, by Newton from rho = |s|.
                    let m = (sx * sx + sy * sy).sqrt();
                    if m > 0.0 {
                        let mut rho = m;
                        for _ in 0..8 {
                            let fv = rho * (1.0 + k1 * rho * rho) - m;
                            rho -= fv / (1.0 + 3.0 * k1 * rho * rho);
                        }
                        sx *= rho / m;
                        sy *= rho / m;
                    }
                }
                // Pixel centres are at i + 0.5; sample bilinearly, clamped to the edge.
                let fu = (sx * f + cx - 0.5).clamp(0.0, (w - 1) as f64);
                let fv = (sy * f + cy - 0.5).clamp(0.0, (h - 1) as f64);
                let (u0, v0) = (fu.floor() as usize, fv.floor() as usize);
                let (u1, v1) = ((u0 + 1).min(w - 1), (v0 + 1).min(h - 1));
                let (au, av) = (fu - u0 as f64, fv - v0 as f64);
                for (c, out) in px.iter_mut().enumerate() {
                    let at = |x: usize, y: usize| f64::from(raw[(y * w + x) * 3 + c]);
                    let top = at(u0, v0) * (1.0 - au) + at(u1, v0) * au;
                    let bottom = at(u0, v1) * (1.0 - au) + at(u1, v1) * au;
                    *out = (top * (1.0 - av) + bottom * av).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }

    #[test]
    fn warp_gives_the_bytes_of_the_first_version() {
        use rand::SeedableRng;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let cameras = [
            ViewCamera::default(),
            ViewCamera {
                hfov_deg: 120.0,
                k1: 0.2,
                tilt_deg: 15.0,
                offset_body_m: [0.0; 3],
            },
            ViewCamera {
                hfov_deg: 60.0,
                k1: 0.02,
                tilt_deg: -30.0,
                offset_body_m: [0.0; 3],
            },
        ];
        for (i, cam) in cameras.iter().enumerate() {
            for (w, h) in [(37, 23), (64, 64), (1, 5)] {
                let img = RgbImage::from_fn(w, h, |_, _| {
                    image::Rgb([
                        rng.gen_range(0..=255),
                        rng.gen_range(0..=255),
                        rng.gen_range(0..=255),
                    ])
                });
                for _ in 0..6 {
                    let (yaw, roll, pitch) = (
                        rng.gen_range(-0.8..0.8),
                        rng.gen_range(-0.3..0.3),
                        rng.gen_range(-0.3..0.3),
                    );
                    let (mut a, mut b) = (img.clone(), img.clone());
                    warp(cam, &mut a, yaw, roll, pitch);
                    warp_reference(cam, &mut b, yaw, roll, pitch);
                    assert!(a == b, "camera {i}, {w}x{h}, turns {yaw} {roll} {pitch}");
                }
            }
        }
    }

    #[test]
    fn rounding_to_a_byte_is_round_then_clamp() {
        let mut xs = vec![
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            -0.0,
            0.0,
            1e300,
            -1e300,
        ];
        for i in -2000..=300_000 {
            let x = f64::from(i) / 1000.0;
            xs.extend([
                x,
                x.next_up(),
                x.next_down(),
                x + 0.5,
                (x + 0.5).next_down(),
            ]);
        }
        for x in xs {
            let want = x.round().clamp(0.0, 255.0) as u8;
            assert_eq!(crate::data::round_to_u8_f64(x), want, "{x}");
            let x = x as f32;
            let want = x.round().clamp(0.0, 255.0) as u8;
            assert_eq!(crate::data::round_to_u8_f32(x), want, "{x}");
            for y in [x.next_up(), x.next_down()] {
                assert_eq!(
                    crate::data::round_to_u8_f32(y),
                    y.round().clamp(0.0, 255.0) as u8,
                    "{y}"
                );
            }
        }
    }
}
