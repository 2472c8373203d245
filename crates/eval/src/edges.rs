//! Edge F1: whether a predicted frame draws the edges of the true one where they are. PSNR
//! rewards a smeared frame (a blur is the mean of every frame that could come next); edges are
//! what a blur loses first, so this sees what PSNR does not.
//!
//! An edge pixel is one where the Sobel gradient of the luma (Rec. 601, in [0, 1]) is at least
//! [`EDGE_THRESHOLD`]. A predicted edge pixel is a hit when the true frame has an edge within
//! [`EDGE_TOLERANCE_PX`] pixels (Chebyshev), and a true edge pixel is found when the prediction
//! has one as near: precision and recall, as the BSDS boundary benchmark counts them with a
//! distance tolerance, and their harmonic mean.

use serde::Serialize;

use crate::metrics::RgbView;

/// Sobel gradient magnitude, normalised to luma per pixel (a ramp rising by `a` per pixel gives
/// `a`; a sharp step of height `a` gives `a / 2` on each of its two sides), from which a pixel
/// is an edge: a sharp step of a fifth of the luma range, or a ramp of a tenth per pixel.
pub const EDGE_THRESHOLD: f32 = 0.1;
/// How far (pixels, in x and in y) a matching edge may be.
pub const EDGE_TOLERANCE_PX: usize = 1;

/// Which pixels of `img` are edges, row-major. The border pixels, which lack a full Sobel
/// neighbourhood, are never edges.
pub fn edge_map(img: RgbView) -> Vec<bool> {
    let (h, w) = (img.height, img.width);
    let luma: Vec<f32> = img
        .data
        .chunks_exact(3)
        .map(|p| {
            (0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2])) / 255.0
        })
        .collect();
    let mut edges = vec![false; h * w];
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            let at = |dy: usize, dx: usize| luma[(y + dy - 1) * w + (x + dx - 1)];
            let gx =
                (at(0, 2) + 2.0 * at(1, 2) + at(2, 2)) - (at(0, 0) + 2.0 * at(1, 0) + at(2, 0));
            let gy =
                (at(2, 0) + 2.0 * at(2, 1) + at(2, 2)) - (at(0, 0) + 2.0 * at(0, 1) + at(0, 2));
            // The kernel weighs 1 + 2 + 1 on each side, two pixels apart.
            edges[y * w + x] = gx.hypot(gy) / 8.0 >= EDGE_THRESHOLD;
        }
    }
    edges
}

/// How many pixels of `edges` have an edge of `other` within the tolerance.
fn matched(edges: &[bool], other: &[bool], (h, w): (usize, usize)) -> usize {
    let r = EDGE_TOLERANCE_PX;
    (0..h)
        .flat_map(|y| (0..w).map(move |x| (y, x)))
        .filter(|&(y, x)| edges[y * w + x])
        .filter(|&(y, x)| {
            let rows = y.saturating_sub(r)..=(y + r).min(h - 1);
            rows.into_iter().any(|yy| {
                let cols = x.saturating_sub(r)..=(x + r).min(w - 1);
                cols.into_iter().any(|xx| other[yy * w + xx])
            })
        })
        .count()
}

/// Edge pixels and their matches over frames, predicted and true.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EdgeCounts {
    pub predicted: usize,
    pub predicted_hits: usize,
    pub truth: usize,
    pub truth_found: usize,
}

impl EdgeCounts {
    /// The counts of one predicted frame against the true one.
    ///
    /// # Panics
    /// If the frames differ in size.
    pub fn of(pred: RgbView, truth: RgbView) -> Self {
        let size = (truth.height, truth.width);
        assert_eq!(
            (pred.height, pred.width),
            size,
            "edge counts of frames of different sizes"
        );
        let (p, t) = (edge_map(pred), edge_map(truth));
        Self {
            predicted: p.iter().filter(|&&e| e).count(),
            predicted_hits: matched(&p, &t, size),
            truth: t.iter().filter(|&&e| e).count(),
            truth_found: matched(&t, &p, size),
        }
    }

    pub fn add(&mut self, other: Self) {
        self.predicted += other.predicted;
        self.predicted_hits += other.predicted_hits;
        self.truth += other.truth;
        self.truth_found += other.truth_found;
    }

    /// Precision, recall and F1 over every frame added (pixel-weighted, so a frame with few
    /// edges weighs little); 0 where there is nothing to match, NaN where no frame has an edge.
    pub fn scores(&self) -> EdgeScores {
        let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f32 / b as f32 };
        let (precision, recall) = (
            ratio(self.predicted_hits, self.predicted),
            ratio(self.truth_found, self.truth),
        );
        let f1 = if self.predicted + self.truth == 0 {
            f32::NAN
        } else if precision + recall == 0.0 {
            0.0
        } else {
            2.0 * precision * recall / (precision + recall)
        };
        EdgeScores {
            precision,
            recall,
            f1,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EdgeScores {
    pub precision: f32,
    pub recall: f32,
    pub f1: f32,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `h x w` grey image, white from column `step` on.
    fn step_image(h: usize, w: usize, step: usize) -> Vec<u8> {
        (0..h * w)
            .flat_map(|i| [if i % w >= step { 255 } else { 0 }; 3])
            .collect()
    }

    /// The step of [`step_image`] smeared into a ramp 12 pixels wide (1/12 per pixel).
    fn ramp_image(h: usize, w: usize, step: usize) -> Vec<u8> {
        (0..h * w)
            .flat_map(|i| {
                let x = (i % w) as f32 - (step as f32 - 6.0);
                [(x / 12.0).clamp(0.0, 1.0).mul_add(255.0, 0.0).round() as u8; 3]
            })
            .collect()
    }

    #[test]
    fn a_step_is_an_edge_and_a_flat_image_has_none() {
        let img = step_image(5, 8, 4);
        let edges = edge_map(RgbView::new(&img, 5, 8));
        let row: Vec<bool> = edges[8..16].to_vec();
        assert_eq!(row, [false, false, false, true, true, false, false, false]);
        assert!(edge_map(RgbView::new(&[90; 5 * 8 * 3], 5, 8))
            .iter()
            .all(|e| !e));
    }

    #[test]
    fn the_same_frame_scores_one_a_shifted_edge_within_the_tolerance_too() {
        let (h, w) = (6, 12);
        let truth = step_image(h, w, 6);
        let same = EdgeCounts::of(RgbView::new(&truth, h, w), RgbView::new(&truth, h, w));
        assert_eq!(same.scores().f1, 1.0);
        let shifted = step_image(h, w, 7);
        let near = EdgeCounts::of(RgbView::new(&shifted, h, w), RgbView::new(&truth, h, w));
        assert_eq!(near.scores().f1, 1.0);
        let far = step_image(h, w, 10);
        let off = EdgeCounts::of(RgbView::new(&far, h, w), RgbView::new(&truth, h, w));
        assert_eq!(off.scores().f1, 0.0);
    }

    #[test]
    fn a_blurred_frame_loses_its_edges() {
        let (h, w) = (6, 24);
        let truth = step_image(h, w, 12);
        let blurred = ramp_image(h, w, 12);
        let counts = EdgeCounts::of(RgbView::new(&blurred, h, w), RgbView::new(&truth, h, w));
        assert_eq!(counts.predicted, 0);
        let scores = counts.scores();
        assert_eq!((scores.recall, scores.f1), (0.0, 0.0));
        let none = EdgeCounts::default().scores();
        assert!(none.f1.is_nan());
    }
}
