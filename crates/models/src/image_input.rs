//! Camera-frame input: decoding, resizing and normalisation, matching the reference
//! preprocessing (the transformers DINOv3 image processor: rescale to [0, 1], antialiased
//! bilinear resize in f32, ImageNet normalisation).

use candle_core::{Device, Tensor};
use image::{ImageFormat, RgbImage};

use unidwm_core::error::{panic_message, Error, Result};

/// ImageNet statistics used by the DINOv3 image processor.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// How a static encoder wants its pixels scaled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PixelNorm {
    /// `(x / 255 - mean) / std` per channel (DINOv3).
    MeanStd { mean: [f32; 3], std: [f32; 3] },
    /// `x / 255 * 2 - 1` (DC-AE).
    SignedUnit,
}

impl PixelNorm {
    pub fn imagenet() -> Self {
        PixelNorm::MeanStd {
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
        }
    }
}

fn image_error(name: &str, message: String) -> Error {
    Error::Image {
        name: name.to_string(),
        message,
    }
}

/// PNG or JPEG, from the file's magic bytes.
fn supported_format(bytes: &[u8], name: &str) -> Result<ImageFormat> {
    let format = image::guess_format(bytes).map_err(|e| image_error(name, e.to_string()))?;
    if !matches!(format, ImageFormat::Png | ImageFormat::Jpeg) {
        return Err(image_error(name, format!("{format:?} is not supported")));
    }
    Ok(format)
}

/// `(width, height)` of a PNG or JPEG from its header alone, without decoding any pixels.
pub fn image_size(bytes: &[u8], name: &str) -> Result<(u32, u32)> {
    match supported_format(bytes, name)? {
        ImageFormat::Jpeg => {
            // libjpeg reports errors by unwinding; catch them here, as when decoding.
            let size = std::panic::catch_unwind(|| -> std::io::Result<(usize, usize)> {
                let header = mozjpeg::Decompress::with_err(strict_jpeg_errors()).from_mem(bytes)?;
                Ok(header.size())
            });
            match size {
                Ok(Ok((w, h))) => Ok((
                    u32::try_from(w).unwrap_or(u32::MAX),
                    u32::try_from(h).unwrap_or(u32::MAX),
                )),
                Ok(Err(e)) => Err(image_error(name, e.to_string())),
                Err(payload) => Err(image_error(
                    name,
                    panic_message(payload.as_ref()).to_string(),
                )),
            }
        }
        format => {
            let mut reader = image::ImageReader::with_format(std::io::Cursor::new(bytes), format);
            // Only the header is read here: the size limit is ours to apply, not the decoder's.
            reader.no_limits();
            reader
                .into_dimensions()
                .map_err(|e| image_error(name, e.to_string()))
        }
    }
}

/// Decodes a PNG or JPEG image. `name` identifies the image in errors (a path or a form field).
pub fn decode_image(bytes: &[u8], name: &str) -> Result<RgbImage> {
    let image_error = |message: String| image_error(name, message);
    let format = supported_format(bytes, name)?;
    if format == ImageFormat::Jpeg {
        return decode_jpeg(bytes).map_err(image_error);
    }
    let decoded = image::load_from_memory_with_format(bytes, format)
        .map_err(|e| image_error(png_error(e)))?;
    Ok(decoded.into_rgb8())
}

/// A PNG decoder's error in words: data that ends early (the png crate's `UnexpectedEof`, which
/// the image crate passes on as an I/O error) is said to be truncated, as for a JPEG.
fn png_error(e: image::ImageError) -> String {
    match e {
        image::ImageError::IoError(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => {
            "truncated PNG data".to_string()
        }
        other => other.to_string(),
    }
}

/// Decodes a JPEG with libjpeg-turbo's decoder (islow IDCT, fancy upsampling: its defaults),
/// the decoder PIL uses, so frames give the reference pipelines' pixels exactly; other
/// decoders differ by a level or two on chroma edges.
fn decode_jpeg(bytes: &[u8]) -> std::result::Result<RgbImage, String> {
    // libjpeg reports errors by unwinding (without running the panic hook); catch them here.
    let decoded = std::panic::catch_unwind(|| -> std::io::Result<(usize, usize, Vec<u8>)> {
        let mut started = mozjpeg::Decompress::with_err(strict_jpeg_errors())
            .from_mem(bytes)?
            .rgb()?;
        let (width, height) = (started.width(), started.height());
        let pixels = started.read_scanlines::<u8>()?;
        started.finish()?;
        Ok((width, height, pixels))
    });
    match decoded {
        Ok(Ok((width, height, pixels))) => RgbImage::from_raw(width as u32, height as u32, pixels)
            .ok_or_else(|| "truncated JPEG data".to_string()),
        Ok(Err(e)) => Err(e.to_string()),
        Err(payload) => Err(match panic_message(payload.as_ref()) {
            "unknown panic" => "corrupt JPEG data".to_string(),
            message => message.to_string(),
        }),
    }
}

/// libjpeg's error manager, set to unwind on fatal errors and on premature end of data: libjpeg
/// only warns and fills the missing rows with grey, where PIL (and we) refuse a truncated frame.
/// Other warnings (such as stray bytes before a marker, common in camera files) are ignored
/// as PIL ignores them.
fn strict_jpeg_errors() -> mozjpeg_sys::jpeg_error_mgr {
    use mozjpeg_sys::{jpeg_common_struct, jpeg_error_mgr, jpeg_std_error};
    use std::os::raw::c_int;

    fn message(cinfo: &mut jpeg_common_struct) -> String {
        // SAFETY: libjpeg passes its live common struct, whose `err` is the manager below.
        let format = unsafe { (*cinfo.err).format_message };
        let mut buffer = [0u8; 80];
        if let Some(format) = format {
            // SAFETY: format_message writes a NUL-terminated string of at most 80 bytes into
            // the buffer (the binding declares it `&[u8; 80]`, but it is an output).
            unsafe {
                let format: unsafe extern "C-unwind" fn(&mut jpeg_common_struct, &mut [u8; 80]) =
                    std::mem::transmute(format);
                format(cinfo, &mut buffer);
            }
        }
        let text = buffer.split(|&b| b == 0).next().unwrap_or_default();
        String::from_utf8_lossy(text).into_owned()
    }

    extern "C-unwind" fn error_exit(cinfo: &mut jpeg_common_struct) {
        std::panic::resume_unwind(Box::new(message(cinfo)));
    }

    extern "C-unwind" fn emit_message(cinfo: &mut jpeg_common_struct, level: c_int) {
        // SAFETY: as in `message`.
        let code = unsafe { (*cinfo.err).msg_code };
        // The data ends (EOF), or a marker (such as the end-of-image a writer appends to a cut
        // file) comes before the scan's data does: libjpeg fills the missing rows either way.
        let cut_short = [mozjpeg_sys::JWRN_JPEG_EOF, mozjpeg_sys::JWRN_HIT_MARKER];
        if level < 0 && cut_short.iter().any(|c| *c as c_int == code) {
            std::panic::resume_unwind(Box::new("truncated JPEG data".to_string()));
        }
    }

    // SAFETY: a zeroed manager is what jpeg_std_error expects to fill in.
    let mut err: jpeg_error_mgr = unsafe { std::mem::zeroed() };
    // SAFETY: `err` is a valid, exclusively borrowed manager.
    unsafe { jpeg_std_error(&mut err) };
    err.error_exit = Some(error_exit);
    err.emit_message = Some(emit_message);
    err
}

/// Reads and decodes an image file.
pub fn read_image(path: &std::path::Path) -> Result<RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_image(&bytes, &path.display().to_string())
}

/// Per output index: the first input index and the filter weights from there.
struct ResampleTaps {
    starts: Vec<usize>,
    weights: Vec<Vec<f32>>,
}

/// Antialiased bilinear (triangle) filter taps for resizing `input` samples to `output`, as
/// PyTorch's `interpolate(mode="bilinear", antialias=True)` computes them: when shrinking, the
/// filter is stretched by the scale factor so every input pixel contributes.
fn resample_taps(input: usize, output: usize) -> ResampleTaps {
    // PyTorch computes these in the input's dtype (f32), with C++'s promotion to f64 wherever
    // an f32 meets a double literal; mirroring that keeps the weights bit-identical.
    let scale = input as f32 / output as f32;
    let (support, inv_scale) = if scale >= 1.0 {
        (scale, 1.0 / scale)
    } else {
        (1.0f32, 1.0f32)
    };
    let max_taps = (support.ceil() as usize) * 2 + 1;
    let mut starts = Vec::with_capacity(output);
    let mut weights = Vec::with_capacity(output);
    for i in 0..output {
        let center = (f64::from(scale) * (i as f64 + 0.5)) as f32;
        // `center ± support` is an f32 operation there; only the `+ 0.5` is in f64.
        let start = ((f64::from(center - support) + 0.5) as i64).max(0) as usize;
        let end = ((f64::from(center + support) + 0.5) as i64).min(input as i64) as usize;
        let count = end.saturating_sub(start).min(max_taps);
        let w: Vec<f32> = (0..count)
            .map(|j| {
                let x =
                    (((j + start) as f64 - f64::from(center) + 0.5) * f64::from(inv_scale)) as f32;
                (1.0 - x.abs()).max(0.0)
            })
            .collect();
        let total: f32 = w.iter().sum();
        let norm = if total != 0.0 { total } else { 1.0 };
        starts.push(start);
        weights.push(w.into_iter().map(|v| v / norm).collect());
    }
    ResampleTaps { starts, weights }
}

/// Resamples one axis of a planar image: `lines` independent lines, `line_in(l)` reading
/// line `l`'s samples by position along the axis; output line `l` starts at `out_start(l)` of
/// `out_len` samples, its samples `out_step` apart.
fn resample_axis<L: Fn(usize) -> f32>(
    line_in: impl Fn(usize) -> L,
    taps: &ResampleTaps,
    lines: usize,
    out_start: impl Fn(usize) -> usize,
    out_step: usize,
    out_len: usize,
) -> Vec<f32> {
    let mut dst = vec![0f32; out_len];
    for line in 0..lines {
        let sample = line_in(line);
        let start_out = out_start(line);
        for (o, (start, weights)) in taps.starts.iter().zip(&taps.weights).enumerate() {
            let mut acc = 0f32;
            for (k, w) in weights.iter().enumerate() {
                acc += sample(start + k) * w;
            }
            dst[start_out + o * out_step] = acc;
        }
    }
    dst
}

/// Resizes one planar `[C, H, W]` f32 image with antialiased bilinear filtering, horizontal pass
/// first, then vertical, as PyTorch's separable CPU kernel does. A no-op at the same size.
pub fn resize_planar(
    src: &[f32],
    channels: usize,
    (h0, w0): (usize, usize),
    (height, width): (usize, usize),
) -> Vec<f32> {
    let row = |r: usize| move |x: usize| src[r * w0 + x];
    resize_planar_rows(row, channels, (h0, w0), (height, width))
}

/// [`resize_planar`] reading row `r` (channel `r / h0`, row `r % h0`) of the source through
/// `row(r)`, so a source of another layout or type is converted as it is read instead of as a
/// full-size f32 copy.
fn resize_planar_rows<R: Fn(usize) -> f32>(
    row: impl Fn(usize) -> R,
    channels: usize,
    (h0, w0): (usize, usize),
    (height, width): (usize, usize),
) -> Vec<f32> {
    let data = if width != w0 {
        let taps = resample_taps(w0, width);
        resample_axis(
            row,
            &taps,
            channels * h0,
            |r| r * width,
            1,
            channels * h0 * width,
        )
    } else {
        (0..channels * h0)
            .flat_map(|r| (0..w0).map(row(r)))
            .collect()
    };
    if height == h0 {
        return data;
    }
    let taps = resample_taps(h0, height);
    // A line is one (channel, column) pair.
    let column = |line: usize| {
        let base = (line / width) * h0 * width + line % width;
        let data = &data;
        move |y: usize| data[base + y * width]
    };
    resample_axis(
        column,
        &taps,
        channels * width,
        |line| (line / width) * height * width + line % width,
        width,
        channels * height * width,
    )
}

/// A camera frame as the static encoder reads it: resized to the model's input size (the
/// reference's rescale to [0, 1] and antialiased bilinear resize), planar RGB, with the size it
/// arrived at. Requests keep frames in this form, so a request holds model-size pixels
/// whatever size its camera sends.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelFrame {
    /// `[3, height, width]`, in [0, 1] up to the resize's overshoot.
    pixels: Vec<f32>,
    height: usize,
    width: usize,
    source_size: (u32, u32),
}

impl ModelFrame {
    /// Rescales and resizes an RGB image to `height` x `width`, reading its u8 samples in place
    /// (`x * (1/255)` as the reference rescale, then the resize): the same values as resizing a
    /// full-size f32 copy, without making one.
    pub fn from_rgb(image: &RgbImage, height: usize, width: usize) -> Self {
        let (w0, h0) = (image.width() as usize, image.height() as usize);
        let raw = image.as_raw();
        let factor = 1.0f32 / 255.0;
        // Planar row `r` is channel `r / h0` of image row `r % h0`, interleaved in `raw`.
        let row = |r: usize| {
            let base = (r % h0) * w0 * 3 + r / h0;
            move |x: usize| f32::from(raw[base + 3 * x]) * factor
        };
        Self {
            pixels: resize_planar_rows(row, 3, (h0, w0), (height, width)),
            height,
            width,
            source_size: image.dimensions(),
        }
    }

    /// `(width, height)` of the frame as it arrived.
    pub fn source_size(&self) -> (u32, u32) {
        self.source_size
    }

    /// `(height, width)` of [`ModelFrame::pixels`].
    pub fn size(&self) -> (usize, usize) {
        (self.height, self.width)
    }

    /// Planar `[3, height, width]` values.
    pub fn pixels(&self) -> &[f32] {
        &self.pixels
    }

    /// Back to interleaved u8 RGB at the model's size.
    pub fn to_rgb8(&self) -> Vec<u8> {
        let plane = self.height * self.width;
        (0..plane)
            .flat_map(|i| (0..3).map(move |c| (i, c)))
            .map(|(i, c)| {
                (self.pixels[c * plane + i] * 255.0)
                    .round()
                    .clamp(0.0, 255.0) as u8
            })
            .collect()
    }
}

/// An RGB image resized as [`images_to_tensor`] resizes it, back in interleaved u8.
pub fn resize_rgb(image: &RgbImage, height: usize, width: usize) -> Vec<u8> {
    ModelFrame::from_rgb(image, height, width).to_rgb8()
}

/// Normalises frames of one size and stacks them as f32 `[N, 3, H, W]`.
pub fn frames_to_tensor(
    frames: &[&ModelFrame],
    norm: PixelNorm,
    device: &Device,
) -> Result<Tensor> {
    let (height, width) = frames.first().map_or((0, 0), |f| f.size());
    if let Some(f) = frames.iter().find(|f| f.size() != (height, width)) {
        return Err(Error::internal(format!(
            "frames of {}x{} and {height}x{width} in one batch",
            f.height, f.width
        )));
    }
    let plane = height * width;
    let mut data = Vec::with_capacity(frames.len() * 3 * plane);
    for frame in frames {
        for (c, channel) in frame.pixels.chunks_exact(plane.max(1)).enumerate() {
            data.extend(channel.iter().map(|&x| match norm {
                PixelNorm::MeanStd { mean, std } => (x - mean[c]) / std[c],
                PixelNorm::SignedUnit => x * 2.0 - 1.0,
            }));
        }
    }
    Ok(Tensor::from_vec(
        data,
        (frames.len(), 3, height, width),
        device,
    )?)
}

/// Rescales each image to [0, 1], resizes it to `height` x `width` (antialiased bilinear,
/// skipped at the same size) and normalises it, as the transformers DINOv3 image processor does
/// in that order; stacks them as f32 `[N, 3, H, W]`.
pub fn images_to_tensor(
    images: &[RgbImage],
    height: usize,
    width: usize,
    norm: PixelNorm,
    device: &Device,
) -> Result<Tensor> {
    let frames: Vec<ModelFrame> = images
        .iter()
        .map(|image| ModelFrame::from_rgb(image, height, width))
        .collect();
    frames_to_tensor(&frames.iter().collect::<Vec<_>>(), norm, device)
}

#[cfg(test)]
mod tests {
    use super::*;

    const JPEG: &[u8] = include_bytes!("../../../tests/fixtures/images/rocket.jpg");
    const PNG: &[u8] = include_bytes!("../../../tests/fixtures/images/coffee.png");

    #[test]
    fn images_cut_short_are_refused_as_truncated() {
        assert!(decode_image(JPEG, "whole.jpg").is_ok());
        assert!(decode_image(PNG, "whole.png").is_ok());
        let half_jpeg = &JPEG[..JPEG.len() / 2];
        // A cut file with the end-of-image marker appended, as some writers leave it.
        let closed_jpeg = [half_jpeg, &[0xff, 0xd9]].concat();
        let half_png = &PNG[..PNG.len() / 2];
        for (bytes, name) in [
            (half_jpeg, "half.jpg"),
            (&closed_jpeg[..], "closed.jpg"),
            (half_png, "half.png"),
        ] {
            let Err(e) = decode_image(bytes, name) else {
                panic!("{name} decoded, its missing rows filled in");
            };
            let e = e.to_string();
            assert!(e.contains(name) && e.contains("truncated"), "{e}");
        }
    }

    /// The reference order of work: the whole image to planar f32 in [0, 1], then the resize.
    fn resized_from_a_full_copy(image: &RgbImage, height: usize, width: usize) -> Vec<f32> {
        let plane = (image.width() * image.height()) as usize;
        let mut unit = vec![0f32; 3 * plane];
        for (i, px) in image.as_raw().chunks_exact(3).enumerate() {
            for c in 0..3 {
                unit[c * plane + i] = f32::from(px[c]) * (1.0 / 255.0);
            }
        }
        let size = (image.height() as usize, image.width() as usize);
        resize_planar(&unit, 3, size, (height, width))
    }

    #[test]
    fn a_model_frame_equals_resizing_a_full_f32_copy_bit_for_bit() {
        let image = RgbImage::from_fn(37, 23, |x, y| {
            image::Rgb([(x * 7 + y) as u8, (y * 11) as u8, (x * y) as u8 ^ 0x5a])
        });
        // Down, up, one axis only, and the same size (no resize at all).
        for (h, w) in [(8, 14), (40, 61), (23, 9), (5, 37), (23, 37), (1, 1)] {
            let frame = ModelFrame::from_rgb(&image, h, w);
            let want = resized_from_a_full_copy(&image, h, w);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(frame.pixels()), bits(&want), "{h}x{w}");
            assert_eq!((frame.size(), frame.source_size()), ((h, w), (37, 23)));
        }
    }

    #[test]
    fn frames_of_different_sizes_are_not_stacked() {
        let image = RgbImage::new(4, 4);
        let (a, b) = (
            ModelFrame::from_rgb(&image, 2, 2),
            ModelFrame::from_rgb(&image, 2, 3),
        );
        assert!(frames_to_tensor(&[&a, &b], PixelNorm::SignedUnit, &Device::Cpu).is_err());
        let t = frames_to_tensor(&[&a, &a], PixelNorm::SignedUnit, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[2, 3, 2, 2]);
        // Black is -1 in DC-AE's scaling.
        assert!(t
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .all(|&x| x == -1.0));
    }
}
