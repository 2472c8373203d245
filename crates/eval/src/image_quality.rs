//! One set of figures for a predicted (or decoded) image against the true one, accumulated over
//! frames: PSNR and SSIM, which a blur can still win, beside what a blur loses (sharpness, edge
//! F1) and colourfulness.

use serde::Serialize;

use crate::edges::EdgeCounts;
use crate::metrics::{colorfulness, sharpness, ssim, PsnrAccumulator, RgbView};

/// A predicted image set against the true one, over frames (NaN where no frame was added).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ImageQuality {
    /// Mean of per-frame PSNR (dB), each capped at [`crate::metrics::PSNR_CAP`].
    pub psnr: f32,
    /// Mean of per-frame [`ssim`].
    pub ssim: f32,
    /// Mean [`sharpness`] of the predicted frames over that of the true ones.
    pub sharpness: f32,
    /// Mean [`colorfulness`] of the predicted frames over that of the true ones.
    pub colorfulness: f32,
    /// F1 of the predicted frames' edges against the true ones' ([`crate::edges`]), over
    /// every edge pixel of every frame.
    pub edge_f1: f32,
}

/// Accumulates [`ImageQuality`]. The ratios are of means over all frames, so a nearly flat
/// true frame cannot dominate them.
#[derive(Debug, Clone, Copy, Default)]
pub struct ImageQualityAccumulator {
    psnr: PsnrAccumulator,
    ssim_sum: f64,
    /// Sums of sharpness and colourfulness: `[predicted, true]`.
    sharpness: [f64; 2],
    colorfulness: [f64; 2],
    edges: EdgeCounts,
}

impl ImageQualityAccumulator {
    pub fn add(&mut self, pred: RgbView, truth: RgbView) {
        self.psnr.add(pred.data, truth.data);
        self.ssim_sum += f64::from(ssim(pred, truth));
        for (i, img) in [pred, truth].into_iter().enumerate() {
            self.sharpness[i] += f64::from(sharpness(img));
            self.colorfulness[i] += f64::from(colorfulness(img));
        }
        self.edges.add(EdgeCounts::of(pred, truth));
    }

    pub fn mean(&self) -> ImageQuality {
        ImageQuality {
            psnr: self.psnr.mean(),
            ssim: (self.ssim_sum / self.psnr.frames() as f64) as f32,
            sharpness: (self.sharpness[0] / self.sharpness[1]) as f32,
            colorfulness: (self.colorfulness[0] / self.colorfulness[1]) as f32,
            edge_f1: self.edges.scores().f1,
        }
    }

    pub fn frames(&self) -> usize {
        self.psnr.frames()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::PSNR_CAP;

    fn close(a: f32, b: f32, tol: f32) -> bool {
        (a - b).abs() <= tol
    }

    fn image(h: usize, w: usize, f: impl Fn(usize, usize) -> [u8; 3]) -> Vec<u8> {
        (0..h)
            .flat_map(|y| (0..w).map(move |x| (y, x)))
            .flat_map(|(y, x)| f(y, x))
            .collect()
    }

    #[test]
    fn image_quality_ratios_are_of_means_over_frames() {
        let (h, w) = (12, 12);
        let ramp = |a: usize| image(h, w, move |_, x| [(a * x) as u8, 0, (a * x) as u8]);
        let (r2, r4, r6) = (ramp(2), ramp(4), ramp(6));
        let mut acc = ImageQualityAccumulator::default();
        acc.add(RgbView::new(&r2, h, w), RgbView::new(&r4, h, w));
        acc.add(RgbView::new(&r4, h, w), RgbView::new(&r6, h, w));
        let q = acc.mean();
        assert_eq!(acc.frames(), 2);
        // Gradients 2 + 4 over 4 + 6; the colourfulness of a [v, 0, v] pixel is linear in v.
        assert!(close(q.sharpness, 0.6, 1e-5), "{q:?}");
        assert!(close(q.colorfulness, 0.6, 1e-5), "{q:?}");
        assert!(q.ssim < 1.0 && q.psnr.is_finite(), "{q:?}");
        let mut same = ImageQualityAccumulator::default();
        same.add(RgbView::new(&r6, h, w), RgbView::new(&r6, h, w));
        let q = same.mean();
        assert_eq!((q.psnr, q.sharpness, q.colorfulness), (PSNR_CAP, 1.0, 1.0));
        assert!(close(q.ssim, 1.0, 1e-6));
        assert!(q.edge_f1.is_nan(), "ramps this gentle have no edges: {q:?}");
        let step = image(h, w, |_, x| [if x < 6 { 0 } else { 200 }; 3]);
        let mut sharp = ImageQualityAccumulator::default();
        sharp.add(RgbView::new(&step, h, w), RgbView::new(&step, h, w));
        assert_eq!(
            sharp.mean().edge_f1,
            1.0,
            "the same frame has every edge where it is"
        );
        assert!(ImageQualityAccumulator::default().mean().ssim.is_nan());
    }
}
