//! The wireless camera's glitches in one frame (the paper's Fig. 4): finding them from row
//! statistics, and undoing the ones that can be undone before the network sees the frame.
//!
//! An analogue video link loses its line or frame sync now and then: the picture tears (the rows
//! below some row are shifted sideways, a seam of noise between), rolls (the frame is shown
//! rolled down, a dark sync bar at the seam) or carries saturated colour bands. All three leave
//! a row that differs from the row above far more than rows of a picture do, and the
//! repair works from that. A tear is shifted back by the shift that best continues the rows
//! above the seam (their colours and their horizontal gradients, which a wall corner or a poster
//! edge carries across); a roll, recognised by its bottom row continuing its top row, is rolled
//! back and its sync bar brightened again; a band (a short run of rows whose neighbours above
//! and below continue each other) and a tear's seam are filled in from the rows around them.
//!
//! Heuristics: tuned on the simulator's glitches (`sim::render::apply_glitch`), measured on
//! rendered frames (`runtime::camera`'s tests; BENCHMARKS.md, "Session 21: glitched frames
//! repaired before the network sees them").
//! A frozen frame (the previous one repeated) is not in one frame and cannot be undone.

use image::RgbImage;

/// What [`find`] saw in a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameGlitch {
    /// A row where the picture jumps (tear, roll).
    Torn,
    /// Rows of saturated colour.
    Banded,
}

/// What [`repair`] did to a frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Repair {
    /// Rows the frame was rolled back up by (a rolled frame), if it was.
    pub unrolled_rows: Option<u32>,
    /// First row and shift, px, of a tear shifted back, if one was.
    pub untorn: Option<(u32, u32)>,
    /// Rows filled in from the rows around them (colour bands, a tear's seam).
    pub filled_rows: u32,
}

/// Frames smaller than this (width, height), px, are left alone.
const MIN_SIZE: (usize, usize) = (4, 8);

/// Row statistics of a frame.
struct Rows {
    /// Mean absolute difference (per byte) between row `y + 1` and row `y`.
    jumps: Vec<f64>,
    /// Median of `jumps`.
    median_jump: f64,
    /// Mean saturation (max channel minus min channel) of each row.
    saturation: Vec<f64>,
    /// Median of `saturation`.
    median_saturation: f64,
}

impl Rows {
    fn of(img: &RgbImage) -> Option<Self> {
        let (w, h) = (img.width() as usize, img.height() as usize);
        if w < MIN_SIZE.0 || h < MIN_SIZE.1 {
            return None;
        }
        let px: &[u8] = img;
        let stride = w * 3;
        let jumps: Vec<f64> = (1..h)
            .map(|y| mean_abs_difference(row(px, stride, y - 1), row(px, stride, y)))
            .collect();
        let saturation: Vec<f64> = (0..h)
            .map(|y| {
                row(px, stride, y)
                    .chunks_exact(3)
                    .map(|p| {
                        let (hi, lo) = (p.iter().max(), p.iter().min());
                        f64::from(hi.copied().unwrap_or(0) - lo.copied().unwrap_or(0))
                    })
                    .sum::<f64>()
                    / w as f64
            })
            .collect();
        Some(Self {
            median_jump: median(&jumps),
            median_saturation: median(&saturation),
            jumps,
            saturation,
        })
    }

    /// The jump a glitch's row stands out by.
    fn spike_threshold(&self) -> f64 {
        6.0 * self.median_jump.max(1.0) + 25.0
    }

    /// Rows `y` that differ from row `y - 1` by more than [`Rows::spike_threshold`], ascending.
    fn spikes(&self) -> Vec<usize> {
        let t = self.spike_threshold();
        (0..self.jumps.len())
            .filter(|&i| self.jumps[i] > t)
            .map(|i| i + 1)
            .collect()
    }

    /// Rows far more saturated than the frame's median row.
    fn saturated(&self) -> Vec<usize> {
        (0..self.saturation.len())
            .filter(|&y| self.saturation[y] > self.median_saturation + 90.0)
            .collect()
    }
}

/// The element at half the length of `v` sorted (the upper median).
fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s.get(s.len() / 2).copied().unwrap_or(0.0)
}

fn row(px: &[u8], stride: usize, y: usize) -> &[u8] {
    &px[y * stride..(y + 1) * stride]
}

/// Mean absolute difference per byte of two byte runs (rows, frames) of one length, over
/// `a`'s length (0 for an empty `a`).
pub fn mean_abs_difference(a: &[u8], b: &[u8]) -> f64 {
    let sum: u64 = a
        .iter()
        .zip(b)
        .map(|(p, q)| u64::from(p.abs_diff(*q)))
        .sum();
    sum as f64 / a.len().max(1) as f64
}

/// Finds a tear, roll or colour band in one frame: a run of rows much more saturated than the
/// rest (at most a third of them), else a row that differs from the row above far more than
/// rows usually do. `None` for a clean frame, and for frames under 4 x 8 px.
pub fn find(img: &RgbImage) -> Option<FrameGlitch> {
    let rows = Rows::of(img)?;
    let banded = rows.saturated().len();
    if banded >= 1 && banded <= img.height() as usize / 3 {
        return Some(FrameGlitch::Banded);
    }
    let max = rows.jumps.iter().copied().fold(f64::MIN, f64::max);
    (max > rows.spike_threshold()).then_some(FrameGlitch::Torn)
}

/// Undoes a roll, a tear or colour bands in `img`, in place; says what it did, or `None` (the
/// frame unchanged) when it found nothing it could undo. Frames under 4 x 8 px are left alone.
pub fn repair(img: &mut RgbImage) -> Option<Repair> {
    let rows = Rows::of(img)?;
    let spikes = rows.spikes();
    let saturated = rows.saturated();
    if spikes.is_empty() && saturated.is_empty() {
        return None;
    }
    let (w, h) = (img.width() as usize, img.height() as usize);
    let stride = w * 3;
    // Two rows "continue each other" when they differ by no more than this.
    let close = (3.0 * rows.median_jump).max(8.0);
    // The simulator's sync bar (and the longest seam a tear leaves), rows.
    let bar = (h / 24).max(1);
    let px: &mut [u8] = img;

    // A roll: the picture's bottom row continues its top row, the seam at the first jump.
    if let Some(&k) = spikes.first()
        && mean_abs_difference(row(px, stride, h - 1), row(px, stride, 0)) < close
    {
        px.rotate_left(k * stride);
        for b in &mut px[..bar * stride] {
            *b = (u16::from(*b) * 6).min(255) as u8;
        }
        return Some(Repair {
            unrolled_rows: Some(k as u32),
            ..Repair::default()
        });
    }

    let mut bad = vec![false; h];
    let mut used = vec![false; h];
    // Colour bands: a jump into a short run of rows and one out of it, the rows on either side
    // continuing each other.
    let longest_band = (h / 16).max(3) + 1;
    for (i, &a) in spikes.iter().enumerate() {
        if used[a] {
            continue;
        }
        let end = spikes[i + 1..]
            .iter()
            .take_while(|&&b| b - a <= longest_band)
            .find(|&&b| {
                !used[b] && mean_abs_difference(row(px, stride, a - 1), row(px, stride, b)) < close
            });
        if let Some(&b) = end {
            bad[a..b].iter_mut().for_each(|r| *r = true);
            used[a] = true;
            used[b] = true;
        }
    }
    for &y in &saturated {
        bad[y] = true;
    }

    // A tear at the first jump left that comes from a picture row (not out of a band): its
    // seam is the run of jumps that follows.
    let mut untorn = None;
    if let Some(&r) = spikes.iter().find(|&&y| !used[y] && !bad[y - 1]) {
        let mut seam = 0;
        while seam < bar + 2 && spikes.binary_search(&(r + seam + 1)).is_ok() {
            seam += 1;
        }
        let below = r + seam;
        if below < h
            && let Some(shift) = tear_shift(px, w, r, below)
        {
            for y in r..h {
                px[y * stride..(y + 1) * stride].rotate_left(shift * 3);
            }
            bad[r..below].iter_mut().for_each(|b| *b = true);
            untorn = Some((r as u32, shift as u32));
        }
    }

    let filled_rows = fill_rows(px, stride, &bad);
    (untorn.is_some() || filled_rows > 0).then_some(Repair {
        unrolled_rows: None,
        untorn,
        filled_rows,
    })
}

/// Rows averaged on either side of a tear to estimate its shift.
const TEAR_ROWS: usize = 3;

/// The sideways shift, px, that best continues the rows above `seam_top` with those from
/// `below` down (`None`: no shift does better than none). The rows are compared by their
/// colours and, with twice the weight, by their horizontal gradients; gradients across the
/// image's left and right edges are not compared, so the wrap a shift leaves does not count.
fn tear_shift(px: &[u8], w: usize, seam_top: usize, below: usize) -> Option<usize> {
    let stride = w * 3;
    let h = px.len() / stride;
    let mean_rows = |from: usize, to: usize| -> Vec<f64> {
        let mut m = vec![0.0; stride];
        for y in from..to {
            for (a, &b) in m.iter_mut().zip(row(px, stride, y)) {
                *a += f64::from(b);
            }
        }
        let n = (to - from).max(1) as f64;
        m.iter_mut().for_each(|a| *a /= n);
        m
    };
    let up = mean_rows(seam_top.saturating_sub(TEAR_ROWS), seam_top);
    let down = mean_rows(below, (below + TEAR_ROWS).min(h));
    let cost = |shift: usize| -> f64 {
        // `down` shifted back: its pixel x is down's pixel (x + shift) mod w.
        let at = |x: usize, c: usize| down[((x + shift) % w) * 3 + c];
        let (mut grad, mut level) = (0.0, 0.0);
        for x in 0..w {
            for c in 0..3 {
                level += (up[x * 3 + c] - at(x, c)).abs();
                if x + 1 < w {
                    let gu = up[(x + 1) * 3 + c] - up[x * 3 + c];
                    let gd = at(x + 1, c) - at(x, c);
                    grad += (gu - gd).abs();
                }
            }
        }
        grad / ((w - 1) * 3) as f64 + 0.5 * level / (w * 3) as f64
    };
    let (best, _) = (0..w)
        .map(|s| (s, cost(s)))
        .fold((0, f64::INFINITY), |b, c| if c.1 < b.1 { c } else { b });
    (best != 0).then_some(best)
}

/// Fills the rows marked `bad` by linear interpolation between the nearest good rows above and
/// below (copying the nearest one at the frame's edges); returns how many it filled.
fn fill_rows(px: &mut [u8], stride: usize, bad: &[bool]) -> u32 {
    let good: Vec<usize> = (0..bad.len()).filter(|&y| !bad[y]).collect();
    if good.is_empty() {
        return 0;
    }
    let mut filled = 0;
    for y in (0..bad.len()).filter(|&y| bad[y]) {
        let above = good.partition_point(|&g| g < y);
        let (lo, hi) = (
            above.checked_sub(1).map(|i| good[i]),
            good.get(above).copied(),
        );
        let (a, b, t) = match (lo, hi) {
            (Some(l), Some(u)) => (l, u, (y - l) as f64 / (u - l) as f64),
            (Some(l), None) => (l, l, 0.0),
            (None, Some(u)) => (u, u, 0.0),
            (None, None) => continue,
        };
        for i in 0..stride {
            let v = (1.0 - t) * f64::from(px[a * stride + i]) + t * f64::from(px[b * stride + i]);
            px[y * stride + i] = v.round_ties_even().clamp(0.0, 255.0) as u8;
        }
        filled += 1;
    }
    filled
}

#[cfg(test)]
mod tests {
    use super::{FrameGlitch, find, repair};
    use image::{Rgb, RgbImage};

    /// A room-like picture: a ceiling, a wall with a vertical corner and a poster, a floor
    /// with a checker, smooth shading; each row the mean of five (a camera's slight blur).
    fn picture(w: u32, h: u32) -> RgbImage {
        let base = |x: u32, y: i64| -> [i32; 3] {
            let y = y.clamp(0, i64::from(h) - 1) as u32;
            let (xf, yf) = (x as f64 / w as f64, y as f64 / h as f64);
            let shade = (20.0 * (xf - 0.5)) as i32;
            let c: [i32; 3] = if yf < 0.25 {
                [220, 215, 210]
            } else if yf < 0.7 {
                if xf < 0.35 {
                    [120, 150, 200]
                } else if (0.55..0.7).contains(&xf) && (0.35..0.55).contains(&yf) {
                    [240, 240, 235]
                } else {
                    [200, 170, 170]
                }
            } else if ((x / 12) + (y / 6)).is_multiple_of(2) {
                [160, 160, 160]
            } else {
                [135, 135, 135]
            };
            c.map(|v| v + shade)
        };
        RgbImage::from_fn(w, h, |x, y| {
            let mut sum = [0i32; 3];
            for dy in -2..=2 {
                let c = base(x, i64::from(y) + dy);
                for (s, v) in sum.iter_mut().zip(c) {
                    *s += v;
                }
            }
            Rgb(sum.map(|s| (s / 5).clamp(0, 255) as u8))
        })
    }

    fn mean_diff(a: &RgbImage, b: &RgbImage) -> f64 {
        super::mean_abs_difference(a, b)
    }

    #[test]
    fn a_clean_picture_is_left_alone() {
        let clean = picture(64, 64);
        let mut img = clean.clone();
        assert_eq!(find(&img), None);
        assert_eq!(repair(&mut img), None);
        assert_eq!(img, clean);
    }

    #[test]
    fn a_rolled_picture_is_rolled_back() {
        let clean = picture(64, 64);
        let mut img = clean.clone();
        let (stride, rows) = (64 * 3, 20usize);
        let buf: &mut [u8] = &mut img;
        buf.rotate_right(rows * stride);
        for b in &mut buf[rows * stride..(rows + 2) * stride] {
            *b /= 6;
        }
        assert_eq!(find(&img), Some(FrameGlitch::Torn));
        let r = repair(&mut img).expect("repaired");
        assert_eq!(r.unrolled_rows, Some(rows as u32));
        assert!(mean_diff(&img, &clean) < 1.0, "{}", mean_diff(&img, &clean));
    }

    #[test]
    fn a_torn_picture_is_shifted_back_and_its_seam_filled() {
        let clean = picture(64, 64);
        let mut img = clean.clone();
        let (stride, row, shift) = (64 * 3, 30usize, 17usize);
        let buf: &mut [u8] = &mut img;
        for y in row..64 {
            buf[y * stride..(y + 1) * stride].rotate_right(shift * 3);
        }
        for (i, b) in buf[row * stride..(row + 2) * stride].iter_mut().enumerate() {
            *b = (i * 97 % 256) as u8;
        }
        let before = mean_diff(&img, &clean);
        let r = repair(&mut img).expect("repaired");
        assert_eq!(r.untorn, Some((row as u32, shift as u32)));
        assert_eq!(r.filled_rows, 2);
        let after = mean_diff(&img, &clean);
        assert!(after < before / 10.0, "{before} -> {after}");
    }

    #[test]
    fn colour_bands_are_filled_from_the_rows_around_them() {
        let clean = picture(64, 64);
        let mut img = clean.clone();
        for top in [10u32, 26, 42] {
            for y in top..top + 2 {
                for x in 0..64 {
                    let p = img.get_pixel_mut(x, y);
                    for (v, t) in p.0.iter_mut().zip([255u16, 0, 255]) {
                        *v = ((u16::from(*v) + 3 * t) / 4) as u8;
                    }
                }
            }
        }
        assert_eq!(find(&img), Some(FrameGlitch::Banded));
        let before = mean_diff(&img, &clean);
        let r = repair(&mut img).expect("repaired");
        assert_eq!((r.unrolled_rows, r.untorn, r.filled_rows), (None, None, 6));
        let after = mean_diff(&img, &clean);
        assert!(after < before / 10.0, "{before} -> {after}");
    }

    #[test]
    fn tiny_frames_are_left_alone() {
        let mut img = RgbImage::from_fn(3, 16, |x, y| Rgb([(x * 80) as u8, (y * 15) as u8, 0]));
        let clean = img.clone();
        assert_eq!(find(&img), None);
        assert_eq!(repair(&mut img), None);
        assert_eq!(img, clean);
    }
}
