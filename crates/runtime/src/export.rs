//! Output files: `.npz` archives of f32 arrays (uncompressed, as `numpy.savez` writes them),
//! binary PLY point clouds and PNG frames.

use std::io::Write;
use std::path::Path;

use image::RgbImage;

use crate::pipeline::{FrameGeometry, ReconstructResponse};
use crate::resample;
use unidwm_core::error::{Error, Result};
use unidwm_models::image_input::ModelFrame;

pub(crate) fn crc32(data: &[u8]) -> u32 {
    let mut table = [0u32; 256];
    for (i, t) in table.iter_mut().enumerate() {
        let mut c = i as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
        *t = c;
    }
    let mut crc = !0u32;
    for &b in data {
        crc = table[((crc ^ u32::from(b)) & 0xff) as usize] ^ (crc >> 8);
    }
    !crc
}

/// f32 values as little-endian bytes, the layout of `.npy` data, OIP raw tensors and the
/// gRPC / JSON tensor fields.
pub fn f32_le_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// An image as PNG file bytes.
pub fn png_bytes(image: &RgbImage) -> Result<Vec<u8>> {
    let mut out = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| Error::internal(format!("PNG encoding failed: {e}")))?;
    Ok(out.into_inner())
}

/// One `.npy` file (format 1.0) of little-endian f32 values.
pub fn npy_f32(shape: &[usize], values: &[f32]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_str = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_str}, }}");
    // Magic (6) + version (2) + length (2) + header + newline, padded to 64 bytes.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + values.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&f32_le_bytes(values));
    out
}

/// A named f32 array for [`write_npz`].
pub struct NpzArray<'a> {
    pub name: &'a str,
    pub shape: Vec<usize>,
    pub values: &'a [f32],
}

/// Writes the arrays as an uncompressed `.npz` (a zip of `{name}.npy` files).
pub fn write_npz(path: &Path, arrays: &[NpzArray]) -> Result<()> {
    let out = npz_bytes(arrays)?;
    std::fs::write(path, out).map_err(|e| Error::io(path, e))
}

/// The bytes of an uncompressed `.npz` holding the arrays (what [`write_npz`] writes).
pub fn npz_bytes(arrays: &[NpzArray]) -> Result<Vec<u8>> {
    let mut body = Vec::new();
    let mut central = Vec::new();
    for a in arrays {
        let expected: usize = a.shape.iter().product();
        if expected != a.values.len() {
            return Err(Error::internal(format!(
                "npz array `{}`: shape {:?} does not hold {} values",
                a.name,
                a.shape,
                a.values.len()
            )));
        }
        let data = npy_f32(&a.shape, a.values);
        let name = format!("{}.npy", a.name);
        let crc = crc32(&data);
        let size = u32::try_from(data.len())
            .map_err(|_| Error::internal(format!("npz array `{}` is over 4 GiB", a.name)))?;
        let offset = body.len() as u32;
        let local = |buf: &mut Vec<u8>, central_entry: bool| {
            if central_entry {
                buf.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
                buf.extend_from_slice(&20u16.to_le_bytes()); // made by
            } else {
                buf.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
            }
            buf.extend_from_slice(&20u16.to_le_bytes()); // version needed
            buf.extend_from_slice(&0u16.to_le_bytes()); // flags
            buf.extend_from_slice(&0u16.to_le_bytes()); // stored
            buf.extend_from_slice(&0u16.to_le_bytes()); // time
            buf.extend_from_slice(&0x21u16.to_le_bytes()); // date 1980-01-01
            buf.extend_from_slice(&crc.to_le_bytes());
            buf.extend_from_slice(&size.to_le_bytes());
            buf.extend_from_slice(&size.to_le_bytes());
            buf.extend_from_slice(&(name.len() as u16).to_le_bytes());
            buf.extend_from_slice(&0u16.to_le_bytes()); // extra
            if central_entry {
                buf.extend_from_slice(&0u16.to_le_bytes()); // comment
                buf.extend_from_slice(&0u16.to_le_bytes()); // disk
                buf.extend_from_slice(&0u16.to_le_bytes()); // internal attrs
                buf.extend_from_slice(&0u32.to_le_bytes()); // external attrs
                buf.extend_from_slice(&offset.to_le_bytes());
            }
            buf.extend_from_slice(name.as_bytes());
        };
        local(&mut body, false);
        body.extend_from_slice(&data);
        local(&mut central, true);
    }
    let central_offset = body.len() as u32;
    let mut out = body;
    out.extend_from_slice(&central);
    out.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    out.extend_from_slice(&[0u8; 4]); // disk numbers
    out.extend_from_slice(&(arrays.len() as u16).to_le_bytes());
    out.extend_from_slice(&(arrays.len() as u16).to_le_bytes());
    out.extend_from_slice(&(central.len() as u32).to_le_bytes());
    out.extend_from_slice(&central_offset.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    Ok(out)
}

/// Writes a binary little-endian PLY with `x y z` floats and `red green blue` bytes per point.
/// Points with a non-finite coordinate are skipped.
pub fn write_ply(path: &Path, points: &[[f32; 3]], colors: &[[u8; 3]]) -> Result<()> {
    let out = ply_bytes(points, colors)?;
    std::fs::write(path, out).map_err(|e| Error::io(path, e))
}

/// The bytes of the binary PLY that [`write_ply`] writes.
pub fn ply_bytes(points: &[[f32; 3]], colors: &[[u8; 3]]) -> Result<Vec<u8>> {
    if points.len() != colors.len() {
        return Err(Error::internal("ply: points and colors differ in length"));
    }
    let kept: Vec<usize> = (0..points.len())
        .filter(|&i| points[i].iter().all(|v| v.is_finite()))
        .collect();
    let mut out = Vec::with_capacity(kept.len() * 15 + 256);
    write!(
        out,
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\n\
         property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
         property uchar blue\nend_header\n",
        kept.len()
    )
    .expect("writing to a Vec cannot fail");
    for i in kept {
        for v in points[i] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&colors[i]);
    }
    Ok(out)
}

/// A reconstruction as the `.npz` of `unidwm reconstruct`: `depth [n,H,W]`, `depth_conf`,
/// `points [n,H,W,3]`, `points_conf` and `ego_poses [n,3]`.
pub fn reconstruction_npz(rec: &ReconstructResponse) -> Result<Vec<u8>> {
    let (n, h, w) = reconstruction_dims(rec)?;
    let cat = |f: fn(&FrameGeometry) -> &Vec<f32>| -> Vec<f32> {
        rec.frames
            .iter()
            .flat_map(|g| f(g).iter().copied())
            .collect()
    };
    let (depth, depth_conf) = (cat(|g| &g.depth), cat(|g| &g.depth_conf));
    let (points, points_conf) = (cat(|g| &g.points), cat(|g| &g.points_conf));
    let poses: Vec<f32> = rec.ego_poses.iter().flatten().copied().collect();
    let array = |name, shape, values| NpzArray {
        name,
        shape,
        values,
    };
    npz_bytes(&[
        array("depth", vec![n, h, w], &depth),
        array("depth_conf", vec![n, h, w], &depth_conf),
        array("points", vec![n, h, w, 3], &points),
        array("points_conf", vec![n, h, w], &points_conf),
        array("ego_poses", vec![n, 3], &poses),
    ])
}

/// A reconstruction as a binary PLY point cloud coloured from the input frames (resized to the
/// model's input size); points whose confidence is below `min_conf` are left out.
pub fn reconstruction_ply(
    rec: &ReconstructResponse,
    frames: &[ModelFrame],
    min_conf: Option<f32>,
) -> Result<Vec<u8>> {
    let (n, h, w) = reconstruction_dims(rec)?;
    if frames.len() != n {
        return Err(Error::internal(format!(
            "ply: {} frames for a reconstruction of {n}",
            frames.len()
        )));
    }
    // The points are at the answer's size (the camera's); the colours of the model's frames
    // are resampled to it, as the maps were.
    let colors: Vec<u8> = frames
        .iter()
        .flat_map(|f| resample::rgb(&f.to_rgb8(), f.size(), (h, w)))
        .collect();
    let mut points = Vec::with_capacity(n * h * w);
    let mut cols = Vec::with_capacity(n * h * w);
    let pixels = rec.frames.iter().flat_map(|g| {
        g.points
            .chunks_exact(3)
            .zip(g.points_conf.iter())
            .map(|(p, c)| ([p[0], p[1], p[2]], *c))
    });
    for ((p, conf), c) in pixels.zip(colors.chunks_exact(3)) {
        if min_conf.is_some_and(|m| conf < m) {
            continue;
        }
        points.push(p);
        cols.push([c[0], c[1], c[2]]);
    }
    ply_bytes(&points, &cols)
}

fn reconstruction_dims(rec: &ReconstructResponse) -> Result<(usize, usize, usize)> {
    let first = rec
        .frames
        .first()
        .ok_or_else(|| Error::internal("a reconstruction without frames"))?;
    Ok((rec.frames.len(), first.height, first.width))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_matches_the_standard_check_value() {
        assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
    }

    #[test]
    fn npy_header_is_aligned() {
        let data = npy_f32(&[2, 3], &[0.0; 6]);
        assert_eq!(&data[..6], b"\x93NUMPY");
        let header_len = u16::from_le_bytes([data[8], data[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0);
        assert_eq!(data.len(), 10 + header_len + 24);
    }
}
