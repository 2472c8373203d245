//! Evaluation metrics as pure functions: planning (ADE / FDE), depth (AbsRel, delta < 1.25),
//! point maps (Chamfer accuracy / completeness, as DUSt3R and the UniDWM paper's Table 2) and
//! image quality (PSNR, SSIM, sharpness, colourfulness), most with an accumulator over frames
//! (images: [`crate::image_quality`]).

use rayon::prelude::*;
use serde::Serialize;

/// Depth beyond which ground truth is not evaluated (metres), as KITTI / NAVSIM-style depth
/// benchmarks do.
pub const MAX_DEPTH: f32 = 80.0;
/// Predicted depth is clamped to at least this (metres) before the ratios are taken.
pub const MIN_PRED_DEPTH: f32 = 1e-3;
/// PSNR of identical images is infinite; accumulators cap each frame at this (dB).
pub const PSNR_CAP: f32 = 100.0;

/// Mean (ADE) and final (FDE) Euclidean error of the `(x, y)` positions of two trajectories of
/// the same length (the heading is ignored).
///
/// # Panics
/// If the lengths differ or the trajectories are empty.
pub fn ade_fde(pred: &[[f32; 3]], gt: &[[f32; 3]]) -> (f32, f32) {
    assert_eq!(
        pred.len(),
        gt.len(),
        "ade_fde: trajectories of different lengths"
    );
    assert!(!gt.is_empty(), "ade_fde: empty trajectories");
    let errors: Vec<f64> = pred
        .iter()
        .zip(gt)
        .map(|(p, g)| f64::from(p[0] - g[0]).hypot(f64::from(p[1] - g[1])))
        .collect();
    let ade = errors.iter().sum::<f64>() / errors.len() as f64;
    (ade as f32, errors[errors.len() - 1] as f32)
}

/// Mean ADE / FDE over sequences.
#[derive(Debug, Clone, Copy, Default)]
pub struct PlanningAccumulator {
    ade_sum: f64,
    fde_sum: f64,
    count: usize,
}

impl PlanningAccumulator {
    pub fn add(&mut self, pred: &[[f32; 3]], gt: &[[f32; 3]]) {
        let (ade, fde) = ade_fde(pred, gt);
        self.ade_sum += f64::from(ade);
        self.fde_sum += f64::from(fde);
        self.count += 1;
    }

    /// `(ade, fde)`; NaN when nothing was added.
    pub fn mean(&self) -> (f32, f32) {
        let n = self.count as f64;
        ((self.ade_sum / n) as f32, (self.fde_sum / n) as f32)
    }

    pub fn count(&self) -> usize {
        self.count
    }
}

/// Whether a ground-truth depth takes part in the depth and point metrics.
pub fn depth_valid(gt: f32, max_depth: f32) -> bool {
    gt > 0.0 && gt <= max_depth
}

/// Sums of the depth errors over valid pixels; [`DepthAccumulator::add`] adds frames to it, so
/// the means are pixel-weighted over the data set.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct DepthAccumulator {
    abs_rel_sum: f64,
    delta1_count: u64,
    pixels: u64,
}

impl DepthAccumulator {
    /// One frame: `pred` and `gt` per pixel (`gt` of 0 = invalid), pixels with `gt` in
    /// `(0, max_depth]` only; the prediction is clamped to at least [`MIN_PRED_DEPTH`].
    ///
    /// # Panics
    /// If the lengths differ.
    pub fn add(&mut self, pred: &[f32], gt: &[f32], max_depth: f32) {
        assert_eq!(pred.len(), gt.len(), "depth: maps of different sizes");
        for (&d, &g) in pred.iter().zip(gt) {
            if !depth_valid(g, max_depth) {
                continue;
            }
            // NaN predictions count as the worst case (`max` of NaN is the other value).
            let d = if d.is_nan() {
                f32::INFINITY
            } else {
                d.max(MIN_PRED_DEPTH)
            };
            let (d, g) = (f64::from(d), f64::from(g));
            self.abs_rel_sum += (d - g).abs() / g;
            if (d / g).max(g / d) < 1.25 {
                self.delta1_count += 1;
            }
            self.pixels += 1;
        }
    }

    /// Mean |d - d*| / d*; NaN without valid pixels.
    pub fn abs_rel(&self) -> f32 {
        (self.abs_rel_sum / self.pixels as f64) as f32
    }

    /// Fraction of valid pixels with max(d / d*, d* / d) < 1.25; NaN without valid pixels.
    pub fn delta1(&self) -> f32 {
        (self.delta1_count as f64 / self.pixels as f64) as f32
    }

    pub fn pixels(&self) -> u64 {
        self.pixels
    }
}

/// AbsRel and delta1 of one frame (see [`DepthAccumulator`]).
pub fn depth_metrics(pred: &[f32], gt: &[f32], max_depth: f32) -> (f32, f32) {
    let mut acc = DepthAccumulator::default();
    acc.add(pred, gt, max_depth);
    (acc.abs_rel(), acc.delta1())
}

/// The `[x, y, z]` points of a row-major `[H * W * 3]` map at the pixels where `valid` is set.
///
/// # Panics
/// If `points.len() != 3 * valid.len()`.
pub fn points_at(points: &[f32], valid: &[bool]) -> Vec<[f32; 3]> {
    assert_eq!(
        points.len(),
        3 * valid.len(),
        "points: map and mask sizes differ"
    );
    points
        .chunks_exact(3)
        .zip(valid)
        .filter(|(_, &v)| v)
        .map(|(p, _)| [p[0], p[1], p[2]])
        .collect()
}

/// Chamfer distances between two point sets (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Chamfer {
    /// Mean over predicted points of the distance to the nearest ground-truth point.
    pub accuracy: f32,
    /// Mean over ground-truth points of the distance to the nearest predicted point.
    pub completeness: f32,
    /// `(accuracy + completeness) / 2`.
    pub overall: f32,
}

/// Chamfer accuracy / completeness / overall of `pred` against `gt` with exact nearest
/// neighbours (a k-d tree). Non-finite points are dropped from both sets. NaN when either set
/// is empty.
pub fn chamfer(pred: &[[f32; 3]], gt: &[[f32; 3]]) -> Chamfer {
    let finite = |p: &&[f32; 3]| p.iter().all(|v| v.is_finite());
    let pred: Vec<[f32; 3]> = pred.iter().filter(finite).copied().collect();
    let gt: Vec<[f32; 3]> = gt.iter().filter(finite).copied().collect();
    if pred.is_empty() || gt.is_empty() {
        return Chamfer {
            accuracy: f32::NAN,
            completeness: f32::NAN,
            overall: f32::NAN,
        };
    }
    let gt_tree = KdTree::new(gt.clone());
    let pred_tree = KdTree::new(pred.clone());
    let accuracy = gt_tree.mean_nearest_distance(&pred);
    let completeness = pred_tree.mean_nearest_distance(&gt);
    Chamfer {
        accuracy,
        completeness,
        overall: 0.5 * (accuracy + completeness),
    }
}

/// Mean of per-frame Chamfer distances (frames where either point set is empty are skipped).
#[derive(Debug, Clone, Copy, Default)]
pub struct ChamferAccumulator {
    sums: [f64; 3],
    frames: usize,
}

impl ChamferAccumulator {
    pub fn add(&mut self, c: Chamfer) {
        if c.accuracy.is_nan() || c.completeness.is_nan() {
            return;
        }
        self.sums[0] += f64::from(c.accuracy);
        self.sums[1] += f64::from(c.completeness);
        self.sums[2] += f64::from(c.overall);
        self.frames += 1;
    }

    /// The means; NaN when no frame was added.
    pub fn mean(&self) -> Chamfer {
        let n = self.frames as f64;
        Chamfer {
            accuracy: (self.sums[0] / n) as f32,
            completeness: (self.sums[1] / n) as f32,
            overall: (self.sums[2] / n) as f32,
        }
    }

    pub fn frames(&self) -> usize {
        self.frames
    }
}

/// Points per k-d tree leaf, searched by brute force.
const LEAF: usize = 8;

/// A static 3-D k-d tree in one array: each range's median point splits it (on the axis of
/// largest extent) into the ranges before and after it.
struct KdTree {
    points: Vec<[f32; 3]>,
    /// Split axis of the node whose median point has this index.
    axes: Vec<u8>,
}

impl KdTree {
    fn new(mut points: Vec<[f32; 3]>) -> Self {
        let mut axes = vec![0u8; points.len()];
        Self::build(&mut points, &mut axes);
        Self { points, axes }
    }

    fn build(points: &mut [[f32; 3]], axes: &mut [u8]) {
        if points.len() <= LEAF {
            return;
        }
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in points.iter() {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let axis = (0..3)
            .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
            .unwrap_or(0);
        let mid = points.len() / 2;
        points.select_nth_unstable_by(mid, |a, b| a[axis].total_cmp(&b[axis]));
        axes[mid] = axis as u8;
        let (left, rest) = points.split_at_mut(mid);
        let (left_axes, rest_axes) = axes.split_at_mut(mid);
        Self::build(left, left_axes);
        Self::build(&mut rest[1..], &mut rest_axes[1..]);
    }

    /// Squared distance from `q` to its nearest point, searching `lo..hi`, given the best so far.
    fn nearest_sq(&self, q: &[f32; 3], lo: usize, hi: usize, best: &mut f32) {
        let dist_sq = |p: &[f32; 3]| {
            let (a, b, c) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
            a * a + b * b + c * c
        };
        if hi - lo <= LEAF {
            for p in &self.points[lo..hi] {
                *best = best.min(dist_sq(p));
            }
            return;
        }
        let mid = lo + (hi - lo) / 2;
        let p = &self.points[mid];
        *best = best.min(dist_sq(p));
        let axis = usize::from(self.axes[mid]);
        let diff = q[axis] - p[axis];
        let (near, far) = if diff < 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.nearest_sq(q, near.0, near.1, best);
        if diff * diff < *best {
            self.nearest_sq(q, far.0, far.1, best);
        }
    }

    fn nearest_distance(&self, q: &[f32; 3]) -> f32 {
        let mut best = f32::INFINITY;
        self.nearest_sq(q, 0, self.points.len(), &mut best);
        best.sqrt()
    }

    /// Mean over `queries` of the distance to the nearest point of the tree.
    fn mean_nearest_distance(&self, queries: &[[f32; 3]]) -> f32 {
        let sum: f64 = queries
            .par_iter()
            .with_min_len(256)
            .map(|q| f64::from(self.nearest_distance(q)))
            .sum();
        (sum / queries.len() as f64) as f32
    }
}

/// PSNR (dB, peak 255) of two 8-bit images over all channels; infinite for identical images.
///
/// # Panics
/// If the lengths differ or the images are empty.
pub fn psnr(pred: &[u8], gt: &[u8]) -> f32 {
    assert_eq!(pred.len(), gt.len(), "psnr: images of different sizes");
    assert!(!gt.is_empty(), "psnr: empty images");
    let sse: u64 = pred
        .iter()
        .zip(gt)
        .map(|(&a, &b)| {
            let d = i64::from(a) - i64::from(b);
            (d * d) as u64
        })
        .sum();
    let mse = sse as f64 / gt.len() as f64;
    if mse == 0.0 {
        return f32::INFINITY;
    }
    (10.0 * (255.0f64 * 255.0 / mse).log10()) as f32
}

/// Mean of per-frame PSNR, each capped at [`PSNR_CAP`].
#[derive(Debug, Clone, Copy, Default)]
pub struct PsnrAccumulator {
    sum: f64,
    frames: usize,
}

impl PsnrAccumulator {
    pub fn add(&mut self, pred: &[u8], gt: &[u8]) {
        self.sum += f64::from(psnr(pred, gt).min(PSNR_CAP));
        self.frames += 1;
    }

    /// NaN when no frame was added.
    pub fn mean(&self) -> f32 {
        (self.sum / self.frames as f64) as f32
    }

    pub fn frames(&self) -> usize {
        self.frames
    }
}

/// An 8-bit RGB image, row-major and interleaved: `data[(y * width + x) * 3 + channel]`.
#[derive(Debug, Clone, Copy)]
pub struct RgbView<'a> {
    pub data: &'a [u8],
    pub height: usize,
    pub width: usize,
}

impl<'a> RgbView<'a> {
    /// # Panics
    /// If `data` is not `height * width * 3` bytes.
    pub fn new(data: &'a [u8], height: usize, width: usize) -> Self {
        assert_eq!(
            data.len(),
            height * width * 3,
            "an RGB image of the wrong size"
        );
        Self {
            data,
            height,
            width,
        }
    }

    /// Channel `c` in [0, 1], row-major.
    fn plane(&self, c: usize) -> Vec<f64> {
        self.data
            .iter()
            .skip(c)
            .step_by(3)
            .map(|&v| f64::from(v) / 255.0)
            .collect()
    }
}

/// Side of SSIM's Gaussian window (Wang et al. 2004).
pub const SSIM_WINDOW: usize = 11;
/// Standard deviation of SSIM's Gaussian window, in pixels.
pub const SSIM_SIGMA: f64 = 1.5;
/// SSIM's stabilising constants `C1 = (K1 L)^2`, `C2 = (K2 L)^2`, with `L = 1`.
const SSIM_K1: f64 = 0.01;
const SSIM_K2: f64 = 0.03;

/// The normalised 1-D Gaussian of SSIM's separable window.
fn ssim_kernel() -> [f64; SSIM_WINDOW] {
    let mid = (SSIM_WINDOW / 2) as f64;
    let mut k: [f64; SSIM_WINDOW] =
        std::array::from_fn(|i| (-((i as f64 - mid).powi(2)) / (2.0 * SSIM_SIGMA.powi(2))).exp());
    let sum: f64 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= sum);
    k
}

/// The Gaussian-weighted mean of `plane` (`h` x `w`) in every window that fits inside it
/// ("valid" filtering, as Wang et al.'s reference code): `(h - 10) x (w - 10)` values.
fn gaussian_valid(plane: &[f64], h: usize, w: usize, k: &[f64; SSIM_WINDOW]) -> Vec<f64> {
    let (oh, ow) = (h + 1 - SSIM_WINDOW, w + 1 - SSIM_WINDOW);
    let rows: Vec<f64> = (0..h)
        .flat_map(|y| {
            (0..ow).map(move |x| (0..SSIM_WINDOW).map(|i| k[i] * plane[y * w + x + i]).sum())
        })
        .collect();
    (0..oh)
        .flat_map(|y| {
            let rows = &rows;
            (0..ow).map(move |x| {
                (0..SSIM_WINDOW)
                    .map(|i| k[i] * rows[(y + i) * ow + x])
                    .sum()
            })
        })
        .collect()
}

/// SSIM (Wang et al. 2004) of two RGB images: an 11 x 11 Gaussian window (sigma 1.5) over
/// the windows inside the image, `K1 = 0.01`, `K2 = 0.03` on values in [0, 1]; the mean SSIM
/// of each RGB channel, averaged over the channels. 1 for identical images.
///
/// # Panics
/// If the sizes differ or the images are smaller than the window.
pub fn ssim(a: RgbView, b: RgbView) -> f32 {
    assert_eq!(
        (a.height, a.width),
        (b.height, b.width),
        "ssim: images of different sizes"
    );
    let (h, w) = (a.height, a.width);
    assert!(
        h >= SSIM_WINDOW && w >= SSIM_WINDOW,
        "ssim: {h}x{w} is smaller than the window"
    );
    let k = ssim_kernel();
    let (c1, c2) = (SSIM_K1.powi(2), SSIM_K2.powi(2));
    let per_channel = (0..3).map(|c| {
        let (x, y) = (a.plane(c), b.plane(c));
        let product =
            |p: &[f64], q: &[f64]| -> Vec<f64> { p.iter().zip(q).map(|(u, v)| u * v).collect() };
        let filter = |p: &[f64]| gaussian_valid(p, h, w, &k);
        let (mx, my) = (filter(&x), filter(&y));
        let (xx, yy, xy) = (
            filter(&product(&x, &x)),
            filter(&product(&y, &y)),
            filter(&product(&x, &y)),
        );
        let sum: f64 = (0..mx.len())
            .map(|i| {
                let (vx, vy) = (xx[i] - mx[i] * mx[i], yy[i] - my[i] * my[i]);
                let cov = xy[i] - mx[i] * my[i];
                (2.0 * mx[i] * my[i] + c1) * (2.0 * cov + c2)
                    / ((mx[i] * mx[i] + my[i] * my[i] + c1) * (vx + vy + c2))
            })
            .sum();
        sum / mx.len() as f64
    });
    (per_channel.sum::<f64>() / 3.0) as f32
}

/// Mean image-gradient magnitude: `sqrt(dx^2 + dy^2)` of forward differences of each RGB
/// channel in [0, 1], over the pixels that have a right and a lower neighbour, averaged over
/// pixels and channels. 0 for a flat image; `a / 255` for a ramp rising by `a` per pixel.
///
/// # Panics
/// If the image is narrower or lower than 2 pixels.
pub fn sharpness(img: RgbView) -> f32 {
    let (h, w) = (img.height, img.width);
    assert!(
        h >= 2 && w >= 2,
        "sharpness: a {h}x{w} image has no gradients"
    );
    let sum: f64 = (0..3)
        .map(|c| {
            let p = img.plane(c);
            (0..h - 1)
                .flat_map(|y| (0..w - 1).map(move |x| (y, x)))
                .map(|(y, x)| {
                    let here = p[y * w + x];
                    (p[y * w + x + 1] - here).hypot(p[(y + 1) * w + x] - here)
                })
                .sum::<f64>()
        })
        .sum();
    (sum / (3 * (h - 1) * (w - 1)) as f64) as f32
}

/// Colourfulness: the mean over pixels of the (population) standard deviation of a pixel's
/// three channels in [0, 1]. 0 for a grey image; `sqrt(2) / 3` for pure red.
///
/// # Panics
/// If the image is empty.
pub fn colorfulness(img: RgbView) -> f32 {
    assert!(!img.data.is_empty(), "colorfulness: an empty image");
    let sum: f64 = img
        .data
        .chunks_exact(3)
        .map(|px| {
            // In 8-bit levels, so a grey pixel's mean is exact and its deviation 0.
            let v = px.iter().map(|&c| f64::from(c));
            let mean = v.clone().sum::<f64>() / 3.0;
            (v.map(|c| (c - mean).powi(2)).sum::<f64>() / 3.0).sqrt()
        })
        .sum();
    (sum / 255.0 / (img.data.len() / 3) as f64) as f32
}

/// Mean `(x, y)` distance between predicted and true poses, metres (NaN when none was added).
#[derive(Debug, Clone, Copy, Default)]
pub struct PoseErrorAccumulator {
    sum: f64,
    poses: usize,
}

impl PoseErrorAccumulator {
    pub fn add(&mut self, pred: [f32; 3], truth: [f32; 3]) {
        self.sum += f64::from((pred[0] - truth[0]).hypot(pred[1] - truth[1]));
        self.poses += 1;
    }

    pub fn mean(&self) -> f32 {
        (self.sum / self.poses as f64) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use unidwm_core::rng::Rng;

    fn close(a: f32, b: f32, tol: f32) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn ade_of_constant_offset_and_fde_of_ramp() {
        let gt: Vec<[f32; 3]> = (1..=8).map(|k| [k as f32, 0.5 * k as f32, 0.1]).collect();
        // A constant (0.6, 0.8) offset: 1 m at every pose.
        let shifted: Vec<[f32; 3]> = gt.iter().map(|p| [p[0] + 0.6, p[1] - 0.8, 0.0]).collect();
        let (ade, fde) = ade_fde(&shifted, &gt);
        assert!(
            close(ade, 1.0, 1e-6) && close(fde, 1.0, 1e-6),
            "{ade} {fde}"
        );
        // An error growing as 0.5 k along y: ADE = 0.5 * mean(1..8) = 2.25, FDE = 4.
        let ramp: Vec<[f32; 3]> = gt
            .iter()
            .enumerate()
            .map(|(i, p)| [p[0], p[1] + 0.5 * (i + 1) as f32, p[2]])
            .collect();
        let (ade, fde) = ade_fde(&ramp, &gt);
        assert!(
            close(ade, 2.25, 1e-6) && close(fde, 4.0, 1e-6),
            "{ade} {fde}"
        );
        let mut acc = PlanningAccumulator::default();
        acc.add(&shifted, &gt);
        acc.add(&ramp, &gt);
        let (a, f) = acc.mean();
        assert!(close(a, 1.625, 1e-6) && close(f, 2.5, 1e-6));
        assert_eq!(acc.count(), 2);
    }

    #[test]
    fn depth_abs_rel_and_delta1() {
        let gt = [2.0, 10.0, 40.0, 0.0, 90.0, 5.0];
        let pred: Vec<f32> = gt.iter().map(|g| 1.1 * g).collect();
        let (abs_rel, delta1) = depth_metrics(&pred, &gt, MAX_DEPTH);
        // 4 valid pixels (0 and 90 m > 80 m are skipped), all 10 % off, all within 1.25.
        assert!(close(abs_rel, 0.1, 1e-6), "{abs_rel}");
        assert!(close(delta1, 1.0, 0.0));
        // Known ratios: 1.2 (in), 1 / 1.3 (out), 1.3 (out), 0.9 (in); 0 clamps to 1e-3.
        let gt = [10.0, 13.0, 10.0, 10.0, 4.0];
        let pred = [12.0, 10.0, 13.0, 9.0, 0.0];
        let mut acc = DepthAccumulator::default();
        acc.add(&pred, &gt, MAX_DEPTH);
        assert_eq!(acc.pixels(), 5);
        assert!(close(acc.delta1(), 0.4, 1e-6), "{}", acc.delta1());
        let expected = (0.2 + 3.0 / 13.0 + 0.3 + 0.1 + (4.0 - 1e-3) / 4.0) / 5.0;
        assert!(close(acc.abs_rel(), expected, 1e-6), "{}", acc.abs_rel());
        // Pixel-weighted over frames: one more frame of 5 exact pixels halves the AbsRel.
        acc.add(&gt, &gt, MAX_DEPTH);
        assert!(close(acc.abs_rel(), expected / 2.0, 1e-6));
        assert!(close(acc.delta1(), 0.7, 1e-6));
    }

    fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let v = Rng::new(seed).normals(3 * n);
        v.chunks_exact(3)
            .map(|p| [10.0 * p[0], 2.0 * p[1], 20.0 + 8.0 * p[2]])
            .collect()
    }

    #[test]
    fn chamfer_of_self_is_zero_and_of_translated_copy_is_the_shift() {
        let pts = cloud(2000, 1);
        let c = chamfer(&pts, &pts);
        assert_eq!((c.accuracy, c.completeness, c.overall), (0.0, 0.0, 0.0));
        // A grid with 1 m spacing shifted by |t| = 0.1: every nearest neighbour is the point's
        // own copy.
        let grid: Vec<[f32; 3]> = (0..1000)
            .map(|i| [(i % 10) as f32, ((i / 10) % 10) as f32, (i / 100) as f32])
            .collect();
        let t = [0.06f32, -0.08, 0.0];
        let moved: Vec<[f32; 3]> = grid
            .iter()
            .map(|p| [p[0] + t[0], p[1] + t[1], p[2]])
            .collect();
        let c = chamfer(&moved, &grid);
        assert!(close(c.accuracy, 0.1, 1e-5), "{c:?}");
        assert!(close(c.completeness, 0.1, 1e-5), "{c:?}");
        assert!(close(c.overall, 0.1, 1e-5), "{c:?}");
        // Asymmetric sets: one extra far point costs accuracy only.
        let mut extra = grid.clone();
        extra.push([0.0, 0.0, 20.0]);
        let c = chamfer(&extra, &grid);
        assert!(close(c.accuracy, 11.0 / 1001.0, 1e-6), "{c:?}");
        assert_eq!(c.completeness, 0.0);
        let mut acc = ChamferAccumulator::default();
        acc.add(c);
        acc.add(chamfer(&[], &grid));
        assert_eq!(acc.frames(), 1);
        assert!(chamfer(&[[f32::NAN; 3]], &grid).accuracy.is_nan());
    }

    #[test]
    fn kd_tree_matches_brute_force() {
        let a = cloud(3000, 2);
        let mut b = cloud(2500, 3);
        b.extend(std::iter::repeat_n([1.0, 1.0, 1.0], 40)); // duplicates
        let brute = |qs: &[[f32; 3]], ps: &[[f32; 3]]| {
            qs.iter()
                .map(|q| {
                    ps.iter()
                        .map(|p| {
                            let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                            f64::from((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt())
                        })
                        .fold(f64::INFINITY, f64::min)
                })
                .sum::<f64>()
                / qs.len() as f64
        };
        let c = chamfer(&a, &b);
        assert!(close(c.accuracy, brute(&a, &b) as f32, 1e-4), "{c:?}");
        assert!(close(c.completeness, brute(&b, &a) as f32, 1e-4), "{c:?}");
    }

    #[test]
    fn chamfer_of_7168_points_is_fast() {
        let a = cloud(7168, 4);
        let b = cloud(7168, 5);
        let start = std::time::Instant::now();
        let c = chamfer(&a, &b);
        let elapsed = start.elapsed().as_secs_f64();
        assert!(c.overall.is_finite());
        // The bound is for unoptimised test builds; release is much faster.
        assert!(elapsed < 2.0, "{elapsed} s");
    }

    #[test]
    fn psnr_of_constant_difference() {
        let gt: Vec<u8> = (0..300).map(|i| (i % 200) as u8 + 20).collect();
        let pred: Vec<u8> = gt.iter().map(|v| v + 5).collect();
        let expected = 20.0 * (255.0f32 / 5.0).log10();
        assert!(
            close(psnr(&pred, &gt), expected, 1e-4),
            "{}",
            psnr(&pred, &gt)
        );
        assert_eq!(psnr(&gt, &gt), f32::INFINITY);
        let mut acc = PsnrAccumulator::default();
        acc.add(&pred, &gt);
        acc.add(&gt, &gt);
        assert!(close(acc.mean(), 0.5 * (expected + PSNR_CAP), 1e-4));
        assert_eq!(acc.frames(), 2);
    }
    /// A `h` x `w` image whose pixel `(y, x)` is `f(y, x)`.
    fn image(h: usize, w: usize, f: impl Fn(usize, usize) -> [u8; 3]) -> Vec<u8> {
        (0..h)
            .flat_map(|y| (0..w).map(move |x| (y, x)))
            .flat_map(|(y, x)| f(y, x))
            .collect()
    }

    fn noise_image(h: usize, w: usize, seed: u64) -> Vec<u8> {
        Rng::new(seed)
            .normals(h * w * 3)
            .into_iter()
            .map(|v| (128.0 + 40.0 * v).clamp(0.0, 255.0) as u8)
            .collect()
    }

    #[test]
    fn ssim_of_an_image_with_itself_is_one_and_of_flat_images_is_the_luminance_term() {
        let (h, w) = (20, 30);
        let a = noise_image(h, w, 7);
        let s = ssim(RgbView::new(&a, h, w), RgbView::new(&a, h, w));
        assert!(close(s, 1.0, 1e-6), "{s}");
        // Flat images: no variance, so SSIM is (2 mu_x mu_y + C1) / (mu_x^2 + mu_y^2 + C1).
        let (x, y) = (image(h, w, |_, _| [102; 3]), image(h, w, |_, _| [51; 3]));
        let (mx, my) = (0.4f64, 0.2f64);
        let expected = (2.0 * mx * my + 1e-4) / (mx * mx + my * my + 1e-4);
        let s = ssim(RgbView::new(&x, h, w), RgbView::new(&y, h, w));
        assert!(close(s, expected as f32, 1e-5), "{s} vs {expected}");
        // Noise is not structure: an independent noise image scores near 0, the negative of
        // an image near -1, and SSIM is symmetric.
        let b = noise_image(h, w, 8);
        let s = ssim(RgbView::new(&a, h, w), RgbView::new(&b, h, w));
        assert!(s.abs() < 0.1, "{s}");
        assert!(close(
            s,
            ssim(RgbView::new(&b, h, w), RgbView::new(&a, h, w)),
            1e-6
        ));
        let neg: Vec<u8> = a.iter().map(|v| 255 - v).collect();
        assert!(ssim(RgbView::new(&a, h, w), RgbView::new(&neg, h, w)) < -0.9);
    }

    #[test]
    fn sharpness_of_flat_images_and_ramps() {
        let (h, w) = (8, 12);
        let flat = image(h, w, |_, _| [10, 200, 90]);
        assert_eq!(sharpness(RgbView::new(&flat, h, w)), 0.0);
        // Rising 10 levels per column: every gradient is 10 / 255.
        let ramp = image(h, w, |_, x| [(10 * x) as u8; 3]);
        let s = sharpness(RgbView::new(&ramp, h, w));
        assert!(close(s, 10.0 / 255.0, 1e-6), "{s}");
        // 3 per column and 4 per row in one channel only: |(3, 4)| = 5 there, 0 elsewhere.
        let diagonal = image(h, w, |y, x| [(3 * x + 4 * y) as u8, 0, 0]);
        let s = sharpness(RgbView::new(&diagonal, h, w));
        assert!(close(s, 5.0 / 255.0 / 3.0, 1e-6), "{s}");
    }

    #[test]
    fn colorfulness_of_grey_and_pure_colours() {
        let (h, w) = (3, 4);
        let grey = image(h, w, |y, x| [(20 * (x + y)) as u8; 3]);
        assert_eq!(colorfulness(RgbView::new(&grey, h, w)), 0.0);
        let red = image(h, w, |_, _| [255, 0, 0]);
        let c = colorfulness(RgbView::new(&red, h, w));
        assert!(close(c, 2f32.sqrt() / 3.0, 1e-6), "{c}");
        // Half the pixels red, half grey: half the colourfulness.
        let half = image(h, w, |_, x| if x < 2 { [255, 0, 0] } else { [9; 3] });
        let c = colorfulness(RgbView::new(&half, h, w));
        assert!(close(c, 2f32.sqrt() / 6.0, 1e-6), "{c}");
    }

    #[test]
    fn pose_error_is_the_mean_planar_distance() {
        let mut acc = PoseErrorAccumulator::default();
        assert!(acc.mean().is_nan());
        acc.add([3.0, 4.0, 1.0], [0.0, 0.0, 0.0]);
        acc.add([1.0, 1.0, 0.0], [1.0, 2.0, 2.0]);
        assert!(close(acc.mean(), 3.0, 1e-6));
    }
}
