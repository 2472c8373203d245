//! Camera-frame input: decoding, resizing and normalisation, matching the reference
//! preprocessing (the transformers DINOv3 image processor: rescale to [0, 1], antialiased
//! bilinear resize in f32, ImageNet normalisation).

use candle_core::{Device, Tensor};
use image::{ImageFormat, RgbImage};

use crate::error::{panic_message, Error, Result};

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
        .map_err(|e| image_error(e.to_string()))?;
    Ok(decoded.to_rgb8())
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
        if level < 0 && code == mozjpeg_sys::JWRN_JPEG_EOF as c_int {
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

/// Resamples one axis of a planar f32 image: `lines` independent lines of `len_in` samples at
/// element stride `step`, lines `line_stride` apart, into `len_out` samples.
fn resample_axis(
    src: &[f32],
    taps: &ResampleTaps,
    lines: usize,
    index_in: impl Fn(usize, usize) -> usize,
    index_out: impl Fn(usize, usize) -> usize,
    out_len: usize,
) -> Vec<f32> {
    let mut dst = vec![0f32; out_len];
    for line in 0..lines {
        for (o, (start, weights)) in taps.starts.iter().zip(&taps.weights).enumerate() {
            let mut acc = 0f32;
            for (k, w) in weights.iter().enumerate() {
                acc += src[index_in(line, start + k)] * w;
            }
            dst[index_out(line, o)] = acc;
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
    let mut data = src.to_vec();
    if width != w0 {
        let taps = resample_taps(w0, width);
        data = resample_axis(
            &data,
            &taps,
            channels * h0,
            |row, x| row * w0 + x,
            |row, x| row * width + x,
            channels * h0 * width,
        );
    }
    if height != h0 {
        let taps = resample_taps(h0, height);
        // A line is one (channel, column) pair.
        data = resample_axis(
            &data,
            &taps,
            channels * width,
            |line, y| (line / width) * h0 * width + y * width + line % width,
            |line, y| (line / width) * height * width + y * width + line % width,
            channels * height * width,
        );
    }
    data
}

/// Scales uint8 RGB to planar f32 in [0, 1] (`x * (1/255)`, as the reference rescale does).
fn to_planar_unit(image: &RgbImage) -> Vec<f32> {
    let plane = (image.width() * image.height()) as usize;
    let mut out = vec![0f32; 3 * plane];
    let factor = 1.0f32 / 255.0;
    for (i, px) in image.as_raw().chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * plane + i] = f32::from(px[c]) * factor;
        }
    }
    out
}

/// An RGB image resized as [`images_to_tensor`] resizes it, back in interleaved u8.
pub fn resize_rgb(image: &RgbImage, height: usize, width: usize) -> Vec<u8> {
    let size = (image.height() as usize, image.width() as usize);
    let planar = resize_planar(&to_planar_unit(image), 3, size, (height, width));
    let plane = height * width;
    (0..plane)
        .flat_map(|i| (0..3).map(move |c| (i, c)))
        .map(|(i, c)| (planar[c * plane + i] * 255.0).round().clamp(0.0, 255.0) as u8)
        .collect()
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
    let plane = height * width;
    let mut data = Vec::with_capacity(images.len() * 3 * plane);
    for image in images {
        let unit = to_planar_unit(image);
        let size = (image.height() as usize, image.width() as usize);
        let mut resized = resize_planar(&unit, 3, size, (height, width));
        for (c, channel) in resized.chunks_exact_mut(plane).enumerate() {
            match norm {
                PixelNorm::MeanStd { mean, std } => channel
                    .iter_mut()
                    .for_each(|x| *x = (*x - mean[c]) / std[c]),
                PixelNorm::SignedUnit => channel.iter_mut().for_each(|x| *x = *x * 2.0 - 1.0),
            }
        }
        data.extend_from_slice(&resized);
    }
    Ok(Tensor::from_vec(
        data,
        (images.len(), 3, height, width),
        device,
    )?)
}
