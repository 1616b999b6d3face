//! COLMAP dense depth and normal maps (`*.geometric.bin`, `*.photometric.bin`): a text header
//! `W&H&C&`, then `W * H * C` float32 little-endian values, planar (channel-major), rows top first.
use std::io::Write;
use std::path::Path;

use ndarray::ArrayView3;

use crate::io::{atomic_write, read_bytes};
use crate::{Error, Result};

/// A COLMAP array: `data[c * height * width + y * width + x]`.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapArray {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// 1 for depth maps, 3 for normal maps.
    pub channels: usize,
    /// Planar (CHW) values.
    pub data: Vec<f32>,
}

impl ColmapArray {
    /// The values as `[C, H, W]`; panics when `data` does not hold `channels * height * width`.
    pub fn view(&self) -> ArrayView3<'_, f32> {
        ArrayView3::from_shape((self.channels, self.height, self.width), &self.data)
            .expect("a COLMAP array of C * H * W values")
    }

    /// A single-channel array holding `map` (a depth map as COLMAP's dense workspace stores it).
    pub fn from_map(map: &crate::io::Map) -> Self {
        ColmapArray {
            width: map.width(),
            height: map.height(),
            channels: 1,
            data: map.as_slice().to_vec(),
        }
    }
}

/// Reads a COLMAP `.bin` array.
pub fn read_colmap_array(path: &Path) -> Result<ColmapArray> {
    parse_colmap_array_bytes(&read_bytes(path)?, path)
}

/// [`read_colmap_array`] on bytes already in memory; `origin` names them in errors.
pub fn parse_colmap_array_bytes(bytes: &[u8], origin: &Path) -> Result<ColmapArray> {
    let mut pos = 0;
    let mut dims = [0usize; 3];
    for (k, what) in ["width", "height", "channels"].iter().enumerate() {
        let Some(len) = bytes[pos..].iter().take(21).position(|&b| b == b'&') else {
            return Err(Error::format(
                origin,
                pos as u64,
                format!(
                    "not a COLMAP array: the {what} is not followed by '&' (header \"W&H&C&\")"
                ),
            ));
        };
        let tok = String::from_utf8_lossy(&bytes[pos..pos + len]);
        dims[k] = tok.trim().parse().map_err(|_| {
            Error::format(
                origin,
                pos as u64,
                format!("the {what} {tok:?} is not a non-negative integer"),
            )
        })?;
        pos += len + 1;
    }
    let [width, height, channels] = dims;
    if width == 0 || height == 0 || channels == 0 {
        return Err(Error::format(
            origin,
            0,
            format!("empty COLMAP array {width}x{height}x{channels}"),
        ));
    }
    let count = crate::io::f32_grid_len(width, height, channels, origin, 0)?;
    let available = bytes.len() - pos;
    if available < count * 4 {
        return Err(Error::format(
            origin,
            bytes.len() as u64,
            format!(
                "truncated: {width}x{height}x{channels} floats need {} bytes from byte {pos}, the file has {available}",
                count * 4
            ),
        ));
    }
    if available > count * 4 {
        return Err(Error::format(
            origin,
            (pos + count * 4) as u64,
            format!(
                "{} bytes after the {width}x{height}x{channels} floats",
                available - count * 4
            ),
        ));
    }
    let data = bytes[pos..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(ColmapArray {
        width,
        height,
        channels,
        data,
    })
}

/// Writes a COLMAP `.bin` array.
pub fn write_colmap_array(path: &Path, a: &ColmapArray) -> Result<()> {
    if a.data.len() != a.width * a.height * a.channels {
        return Err(Error::invalid(
            path,
            format!(
                "{}x{}x{} array needs {} values, got {}",
                a.width,
                a.height,
                a.channels,
                a.width * a.height * a.channels,
                a.data.len()
            ),
        ));
    }
    atomic_write(path, |w| {
        write!(w, "{}&{}&{}&", a.width, a.height, a.channels)?;
        let bytes: Vec<u8> = a.data.iter().flat_map(|v| v.to_le_bytes()).collect();
        w.write_all(&bytes)
    })
}
