//! `unidwm eval --pictures DIR`: one PNG per sequence with its frames side by side at the
//! camera's resolution (the size the frames were sent at, as the prediction is answered), each pixel enlarged to a `SCALE` x `SCALE` block (nearest
//! neighbour, so nothing is smoothed or invented): the last history frame, the true next frame,
//! the predicted next frame and the static autoencoder's reconstruction of the true next frame
//! (made at the model's working size and resampled to the camera's, as a prediction is; black
//! for a static encoder without a decoder).

use std::path::Path;

use image::{Rgb, RgbImage};

use unidwm_core::error::{Error, Result};
use unidwm_runtime::export::png_bytes;
use unidwm_runtime::pipeline::RgbFrame;

/// How many pixels of the picture show one pixel of a frame.
pub const SCALE: u32 = 2;
/// White columns between the panels, in picture pixels.
pub const GAP: u32 = 4;

/// The panels (all of one size) side by side, enlarged by [`SCALE`], as one image.
pub fn side_by_side(panels: &[RgbFrame]) -> Result<RgbImage> {
    let first = panels
        .first()
        .ok_or_else(|| Error::internal("a picture needs at least one panel"))?;
    let (h, w) = (first.height as u32, first.width as u32);
    let count = panels.len() as u32;
    let mut out = RgbImage::from_pixel(
        count * w * SCALE + (count - 1) * GAP,
        h * SCALE,
        Rgb([255; 3]),
    );
    for (i, panel) in panels.iter().enumerate() {
        let img = panel
            .to_image()
            .filter(|img| img.dimensions() == (w, h))
            .ok_or_else(|| {
                Error::internal(format!(
                    "picture panel {i} is {}x{}, not {h}x{w}",
                    panel.height, panel.width
                ))
            })?;
        let left = i as u32 * (w * SCALE + GAP);
        for (x, y, px) in img.enumerate_pixels() {
            for (dx, dy) in (0..SCALE).flat_map(|dx| (0..SCALE).map(move |dy| (dx, dy))) {
                out.put_pixel(left + x * SCALE + dx, y * SCALE + dy, *px);
            }
        }
    }
    Ok(out)
}

/// Writes [`side_by_side`] of the panels to `path` as a PNG.
pub fn write(path: &Path, panels: &[RgbFrame]) -> Result<()> {
    let png = png_bytes(&side_by_side(panels)?)?;
    std::fs::write(path, png).map_err(|e| Error::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(h: usize, w: usize, v: u8) -> RgbFrame {
        RgbFrame {
            height: h,
            width: w,
            data: vec![v; h * w * 3],
        }
    }

    #[test]
    fn panels_sit_side_by_side_enlarged_with_white_gaps() {
        let (h, w) = (2, 3);
        let out = side_by_side(&[flat(h, w, 10), flat(h, w, 20)]).unwrap();
        let (pw, ph) = (w as u32 * SCALE, h as u32 * SCALE);
        assert_eq!(out.dimensions(), (2 * pw + GAP, ph));
        assert_eq!(out.get_pixel(0, 0), &Rgb([10; 3]));
        assert_eq!(out.get_pixel(pw - 1, ph - 1), &Rgb([10; 3]));
        assert_eq!(out.get_pixel(pw, 0), &Rgb([255; 3]));
        assert_eq!(out.get_pixel(pw + GAP, ph - 1), &Rgb([20; 3]));
        let e = side_by_side(&[flat(h, w, 0), flat(h + 1, w, 0)]).unwrap_err();
        assert!(e.to_string().contains("panel 1"), "{e}");
    }
}
