//! Answers at the camera's size. The decoders make images, depth and point maps at the model's
//! working size; a caller sent frames of its camera's size and reads the answers against them,
//! pixel for pixel. These functions resample a decoded map to any size.

use image::imageops::FilterType;

use crate::answer::{FrameGeometry, RgbFrame};

/// Bilinear resampling of a row-major `[h, w, channels]` map to `[out_h, out_w, channels]`, pixel
/// centres aligned (PyTorch's `interpolate(mode="bilinear", align_corners=False)` and OpenCV's
/// `resize`), samples beyond the edge clamped to it. Depth, confidences and points are smooth
/// within a surface, so the interpolation adds nothing a decoder at that size would not give
/// between two of its own pixels.
///
/// # Panics
/// If `src` does not hold `h * w * channels` values.
pub fn bilinear(
    src: &[f32],
    (h, w): (usize, usize),
    channels: usize,
    (out_h, out_w): (usize, usize),
) -> Vec<f32> {
    assert_eq!(
        src.len(),
        h * w * channels,
        "bilinear: the map is not {h}x{w}x{channels}"
    );
    if (h, w) == (out_h, out_w) {
        return src.to_vec();
    }
    let rows = taps(h, out_h);
    let cols = taps(w, out_w);
    let mut out = Vec::with_capacity(out_h * out_w * channels);
    for &(y0, y1, fy) in &rows {
        for &(x0, x1, fx) in &cols {
            for c in 0..channels {
                let at = |y: usize, x: usize| src[(y * w + x) * channels + c];
                let top = at(y0, x0) + (at(y0, x1) - at(y0, x0)) * fx;
                let bottom = at(y1, x0) + (at(y1, x1) - at(y1, x0)) * fx;
                out.push(top + (bottom - top) * fy);
            }
        }
    }
    out
}

/// For each output index along an axis of `n_in` samples resampled to `n_out`: the two input
/// indices it lies between and its fraction of the way from the first to the second.
fn taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|i| {
            let x = ((i as f64 + 0.5) * scale - 0.5).clamp(0.0, (n_in - 1) as f64);
            let lo = x.floor() as usize;
            let hi = (lo + 1).min(n_in - 1);
            (lo, hi, (x - lo as f64) as f32)
        })
        .collect()
}

/// An RGB image `[h, w, 3]` resampled to `(out_h, out_w)` with the Lanczos-3 filter, which keeps
/// edges steeper than bilinear or Catmull-Rom does: on validation seeds it scored the best PSNR,
/// SSIM, sharpness and edge F1 of the three (`docs/training.md`, "Predicted frames at the
/// camera's size").
///
/// # Panics
/// If `data` does not hold `h * w * 3` bytes.
pub fn rgb(data: &[u8], (h, w): (usize, usize), (out_h, out_w): (usize, usize)) -> Vec<u8> {
    if (h, w) == (out_h, out_w) {
        return data.to_vec();
    }
    // A view of the caller's bytes: the filter reads them where they are, no copy first.
    let image = image::ImageBuffer::<image::Rgb<u8>, &[u8]>::from_raw(w as u32, h as u32, data)
        .expect("rgb: the image is not h x w x 3");
    image::imageops::resize(&image, out_w as u32, out_h as u32, FilterType::Lanczos3).into_raw()
}

impl RgbFrame {
    /// This frame at `(height, width)` ([`rgb`]).
    pub fn resampled(self, (height, width): (usize, usize)) -> Self {
        if (self.height, self.width) == (height, width) {
            return self;
        }
        Self {
            data: rgb(&self.data, (self.height, self.width), (height, width)),
            height,
            width,
        }
    }
}

impl FrameGeometry {
    /// The depth map at `size` ([`bilinear`]).
    pub fn depth_at(&self, size: (usize, usize)) -> Vec<f32> {
        bilinear(&self.depth, (self.height, self.width), 1, size)
    }

    /// These maps at `(height, width)` ([`bilinear`]).
    pub fn resampled(self, size: (usize, usize)) -> Self {
        let from = (self.height, self.width);
        if from == size {
            return self;
        }
        // An empty map (one its caller replaces next) stays empty.
        let map = |m: &[f32], channels| match m.is_empty() {
            true => Vec::new(),
            false => bilinear(m, from, channels, size),
        };
        Self {
            height: size.0,
            width: size.1,
            depth: map(&self.depth, 1),
            depth_conf: map(&self.depth_conf, 1),
            points: map(&self.points, 3),
            points_conf: map(&self.points_conf, 1),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn doubling_a_ramp_interpolates_between_pixel_centres() {
        // Two pixels, 0 and 1: PyTorch gives [0, 0.25, 0.75, 1] for a 2x upsample.
        let out = bilinear(&[0.0, 1.0], (1, 2), 1, (1, 4));
        assert_eq!(out, vec![0.0, 0.25, 0.75, 1.0]);
        let out = bilinear(&[0.0, 10.0, 20.0, 30.0], (2, 1), 2, (4, 1));
        assert_eq!(out, vec![0.0, 10.0, 5.0, 15.0, 15.0, 25.0, 20.0, 30.0]);
    }

    #[test]
    fn a_constant_map_stays_constant_and_the_same_size_is_a_copy() {
        let src = vec![3.5; 5 * 7 * 3];
        assert!(bilinear(&src, (5, 7), 3, (13, 9)).iter().all(|&v| v == 3.5));
        let ramp: Vec<f32> = (0..12).map(|v| v as f32).collect();
        assert_eq!(bilinear(&ramp, (3, 4), 1, (3, 4)), ramp);
    }

    #[test]
    fn an_rgb_image_takes_the_asked_size() {
        let data: Vec<u8> = (0..4 * 6 * 3).map(|v| (v * 3) as u8).collect();
        assert_eq!(rgb(&data, (4, 6), (8, 12)).len(), 8 * 12 * 3);
        assert_eq!(rgb(&data, (4, 6), (4, 6)), data);
    }
}
