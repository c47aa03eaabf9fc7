//! Occlusion ablation (the paper's Fig. 5): slide a black square patch over an image and
//! record how much the position and heading errors change, as a heat map over the image.

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};

use crate::data::LabelledImage;
use crate::error::{Result, VisionError};
use geometry::wrap_pi_f32;

use crate::models::{LocNet, Pose2};

/// Settings of [`ablate`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AblationConfig {
    /// Side of the black patch, in model-input pixels (paper: 10).
    pub patch: usize,
    /// Step between patch positions, pixels (default 5: patches overlap by half).
    pub stride: usize,
    /// Occluded images per forward pass.
    pub batch: usize,
}

impl Default for AblationConfig {
    fn default() -> Self {
        Self {
            patch: 10,
            stride: 5,
            batch: 32,
        }
    }
}

/// The result of [`ablate`] on one image. Grid cell `(r, c)` is the patch whose top-left
/// corner is at `(r * stride, c * stride)`; values are row-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AblationMap {
    /// Patch rows.
    pub rows: usize,
    /// Patch columns.
    pub cols: usize,
    /// Settings used.
    pub config: AblationConfig,
    /// The (resized) image the patches were applied to, `[height, width]`.
    pub image_hw: [usize; 2],
    /// 2-D position error without occlusion, metres.
    pub base_pos_err_m: f32,
    /// Heading error without occlusion, degrees.
    pub base_heading_err_deg: f32,
    /// Change of the 2-D position error with the patch in each cell, metres (+ = worse).
    pub pos_delta_m: Vec<f32>,
    /// Change of the heading error with the patch in each cell, degrees (+ = worse).
    pub heading_delta_deg: Vec<f32>,
}

fn errors(pred: Pose2, truth: Pose2) -> (f32, f32) {
    let pos = (pred.x_m - truth.x_m).hypot(pred.y_m - truth.y_m);
    let head = wrap_pi_f32(pred.yaw_rad - truth.yaw_rad).abs().to_degrees();
    (pos, head)
}

/// Runs the occlusion ablation of `net` on one sample.
pub fn ablate(net: &LocNet, sample: &LabelledImage, config: AblationConfig) -> Result<AblationMap> {
    let [h, w] = net.input_hw();
    if config.patch == 0 || config.stride == 0 || config.patch > h.min(w) {
        return Err(VisionError::Config(format!(
            "ablation patch {} / stride {} do not fit a {h}x{w} input",
            config.patch, config.stride
        )));
    }
    let image = fit(&sample.image, h, w);
    let (base_pos, base_head) = errors(net.predict(std::slice::from_ref(&image))?[0], sample.pose);
    let rows = (h - config.patch) / config.stride + 1;
    let cols = (w - config.patch) / config.stride + 1;
    let cells: Vec<(usize, usize)> = (0..rows)
        .flat_map(|r| (0..cols).map(move |c| (r, c)))
        .collect();
    let (mut pos_delta, mut head_delta) = (
        Vec::with_capacity(cells.len()),
        Vec::with_capacity(cells.len()),
    );
    for chunk in cells.chunks(config.batch.max(1)) {
        let occluded: Vec<RgbImage> = chunk
            .iter()
            .map(|&(r, c)| {
                let mut im = image.clone();
                for y in r * config.stride..r * config.stride + config.patch {
                    for x in c * config.stride..c * config.stride + config.patch {
                        im.put_pixel(x as u32, y as u32, Rgb([0, 0, 0]));
                    }
                }
                im
            })
            .collect();
        for p in net.predict(&occluded)? {
            let (pe, he) = errors(p, sample.pose);
            pos_delta.push(pe - base_pos);
            head_delta.push(he - base_head);
        }
    }
    Ok(AblationMap {
        rows,
        cols,
        config,
        image_hw: [h, w],
        base_pos_err_m: base_pos,
        base_heading_err_deg: base_head,
        pos_delta_m: pos_delta,
        heading_delta_deg: head_delta,
    })
}

fn fit(img: &RgbImage, h: usize, w: usize) -> RgbImage {
    if img.width() as usize == w && img.height() as usize == h {
        img.clone()
    } else {
        image::imageops::resize(
            img,
            w as u32,
            h as u32,
            image::imageops::FilterType::Triangle,
        )
    }
}

impl AblationMap {
    /// Per-pixel heat (mean of the deltas of all patches covering the pixel), row-major
    /// `[height, width]`.
    pub fn pixel_heat(&self, deltas: &[f32]) -> Vec<f32> {
        let [h, w] = self.image_hw;
        let (mut sum, mut cnt) = (vec![0f32; h * w], vec![0u32; h * w]);
        for r in 0..self.rows {
            for c in 0..self.cols {
                let d = deltas[r * self.cols + c];
                for y in r * self.config.stride..(r * self.config.stride + self.config.patch).min(h)
                {
                    for x in
                        c * self.config.stride..(c * self.config.stride + self.config.patch).min(w)
                    {
                        sum[y * w + x] += d;
                        cnt[y * w + x] += 1;
                    }
                }
            }
        }
        sum.iter()
            .zip(&cnt)
            .map(|(s, &n)| if n > 0 { s / n as f32 } else { 0.0 })
            .collect()
    }
}

/// Diverging colour map: blue (error decreased) - white - red (error increased).
fn diverging(t: f32) -> [f32; 3] {
    let t = t.clamp(-1.0, 1.0);
    if t >= 0.0 {
        [1.0, 1.0 - t, 1.0 - t]
    } else {
        [1.0 + t, 1.0 + t, 1.0]
    }
}

/// Writes the two overlays of `map` on `image` (the sample's image): `<stem>_position.png` and
/// `<stem>_heading.png` in `dir`, each the image side by side with the heat map blended over
/// it (red = the patch made the error worse, blue = better; scaled to the largest |change|),
/// enlarged (nearest neighbour) to at least 448 pixels wide per panel, plus `<stem>.json` with
/// the raw grid. Returns the paths.
pub fn write_ablation(
    image: &RgbImage,
    map: &AblationMap,
    dir: &Path,
    stem: &str,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| VisionError::io(dir, e))?;
    let [h, w] = map.image_hw;
    let img = fit(image, h, w);
    let mut paths = Vec::new();
    for (name, deltas) in [
        ("position", &map.pos_delta_m),
        ("heading", &map.heading_delta_deg),
    ] {
        let heat = map.pixel_heat(deltas);
        let scale = heat.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-9);
        let mut out = RgbImage::new(2 * w as u32, h as u32);
        for y in 0..h {
            for x in 0..w {
                let px = img.get_pixel(x as u32, y as u32).0;
                out.put_pixel(x as u32, y as u32, Rgb(px));
                let c = diverging(heat[y * w + x] / scale);
                let grey = 0.299 * px[0] as f32 + 0.587 * px[1] as f32 + 0.114 * px[2] as f32;
                let blend: [u8; 3] = std::array::from_fn(|i| {
                    (0.35 * grey + 0.65 * 255.0 * c[i])
                        .round()
                        .clamp(0.0, 255.0) as u8
                });
                out.put_pixel((w + x) as u32, y as u32, Rgb(blend));
            }
        }
        let zoom = (448 / w.max(1)).max(1) as u32;
        let out = image::imageops::resize(
            &out,
            out.width() * zoom,
            out.height() * zoom,
            image::imageops::FilterType::Nearest,
        );
        let p = dir.join(format!("{stem}_{name}.png"));
        out.save(&p)
            .map_err(|e| VisionError::io(&p, std::io::Error::other(e)))?;
        paths.push(p);
    }
    let p = dir.join(format!("{stem}.json"));
    std::fs::write(&p, serde_json::to_string_pretty(map)?).map_err(|e| VisionError::io(&p, e))?;
    paths.push(p);
    Ok(paths)
}
