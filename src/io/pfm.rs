//! PFM float images (the PFM functions of the official `utils/io_utils.py`): `PF` (3 channels) or
//! `Pf` (1 channel), the size, a scale whose sign gives the byte order (negative: little-endian),
//! then raw float32 rows stored bottom to top.
//!
//! The header reader accepts what real writers produce: any run of whitespace between the header
//! fields (several spaces, `\r\n`, width and height on separate lines), and exactly one whitespace
//! character (or `\r\n`) between the scale and the data. Comments are not part of the format.
//! NaN and infinite values are data, not errors: [`count_non_finite`] lets callers report them.
use std::io::Write;
use std::path::Path;

use crate::io::{atomic_write, read_bytes, Map};
use crate::{Error, Result};

/// A PFM image: `height * width * channels` floats, row-major, top row first, channels interleaved
/// (`data[(y * width + x) * channels + c]`).
#[derive(Debug, Clone, PartialEq)]
pub struct Pfm {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// 1 (`Pf`) or 3 (`PF`).
    pub channels: usize,
    /// HWC, top row first.
    pub data: Vec<f32>,
}

/// The number of NaN or infinite values in `data`.
pub fn count_non_finite(data: &[f32]) -> usize {
    data.iter().filter(|v| !v.is_finite()).count()
}

/// Reads a PFM file.
pub fn read_pfm(path: &Path) -> Result<Pfm> {
    parse_pfm_bytes(&read_bytes(path)?, path)
}

/// Reads a single-channel PFM file as a [`Map`]; a 3-channel file is an error.
pub fn read_pfm_map(path: &Path) -> Result<Map> {
    parse_pfm_map_bytes(&read_bytes(path)?, path)
}

/// [`read_pfm_map`] on bytes already in memory; `origin` names them in errors.
pub fn parse_pfm_map_bytes(bytes: &[u8], origin: &Path) -> Result<Map> {
    let pfm = parse_pfm_bytes(bytes, origin)?;
    if pfm.channels != 1 {
        return Err(Error::invalid(
            origin,
            format!(
                "expected a 1-channel PFM (Pf), found {} channels (PF)",
                pfm.channels
            ),
        ));
    }
    Ok(Map::from_vec(pfm.width, pfm.height, pfm.data))
}

/// Writes `pfm` little-endian (scale -1), rows bottom to top.
pub fn write_pfm(path: &Path, pfm: &Pfm) -> Result<()> {
    write_pfm_data(path, pfm.width, pfm.height, pfm.channels, &pfm.data)
}

/// Writes a [`Map`] as a 1-channel PFM.
pub fn write_pfm_map(path: &Path, map: &Map) -> Result<()> {
    write_pfm_data(path, map.width(), map.height(), 1, map.as_slice())
}

/// Writes `height * width * channels` HWC values, top row first, as a PFM.
fn write_pfm_data(
    path: &Path,
    width: usize,
    height: usize,
    channels: usize,
    data: &[f32],
) -> Result<()> {
    if channels != 1 && channels != 3 {
        return Err(Error::invalid(
            path,
            format!("a PFM has 1 or 3 channels, not {channels}"),
        ));
    }
    let row = width * channels;
    if data.len() != row * height {
        return Err(Error::invalid(
            path,
            format!(
                "{width}x{height}x{channels} PFM needs {} values, got {}",
                row * height,
                data.len()
            ),
        ));
    }
    let magic = if channels == 3 { "PF" } else { "Pf" };
    atomic_write(path, |w| {
        write!(w, "{magic}\n{width} {height}\n-1\n")?;
        let mut buf = Vec::with_capacity(row * 4);
        for y in (0..height).rev() {
            buf.clear();
            for v in &data[y * row..(y + 1) * row] {
                buf.extend_from_slice(&v.to_le_bytes());
            }
            w.write_all(&buf)?;
        }
        Ok(())
    })
}

/// Skips whitespace from `pos`, then returns the next whitespace-free token and its offset.
fn next_token(bytes: &[u8], mut pos: usize) -> Option<(usize, &[u8])> {
    while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
        pos += 1;
    }
    let start = pos;
    while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
        pos += 1;
    }
    (pos > start).then(|| (start, &bytes[start..pos]))
}

/// [`read_pfm`] on bytes already in memory; `origin` names them in errors.
pub fn parse_pfm_bytes(bytes: &[u8], origin: &Path) -> Result<Pfm> {
    let channels = match bytes.get(..2) {
        Some(b"PF") => 3,
        Some(b"Pf") => 1,
        _ => {
            let shown = String::from_utf8_lossy(&bytes[..bytes.len().min(2)]).into_owned();
            return Err(Error::format(
                origin,
                0,
                format!("not a PFM file: magic is {shown:?}, expected \"PF\" or \"Pf\""),
            ));
        }
    };
    if !bytes.get(2).is_some_and(u8::is_ascii_whitespace) {
        return Err(Error::format(
            origin,
            2,
            "not a PFM file: the magic \"PF\"/\"Pf\" must be followed by a line break",
        ));
    }
    let header_field = |pos: usize, what: &str| -> Result<(usize, String)> {
        match next_token(bytes, pos) {
            Some((at, tok)) => Ok((at, String::from_utf8_lossy(tok).into_owned())),
            None => Err(Error::format(
                origin,
                bytes.len() as u64,
                format!("truncated header: missing the {what}"),
            )),
        }
    };
    let size = |pos: usize, what: &str| -> Result<(usize, usize)> {
        let (at, tok) = header_field(pos, what)?;
        let n: usize = tok.parse().map_err(|_| {
            Error::format(
                origin,
                at as u64,
                format!("the {what} {tok:?} is not a non-negative integer"),
            )
        })?;
        if n == 0 {
            return Err(Error::format(origin, at as u64, format!("the {what} is 0")));
        }
        Ok((at + tok.len(), n))
    };
    let (pos, width) = size(2, "width")?;
    let (pos, height) = size(pos, "height")?;
    let (scale_at, tok) = header_field(pos, "scale")?;
    let scale: f64 = tok.parse().map_err(|_| {
        Error::format(
            origin,
            scale_at as u64,
            format!("the scale {tok:?} is not a number"),
        )
    })?;
    if scale == 0.0 || !scale.is_finite() {
        return Err(Error::format(
            origin,
            scale_at as u64,
            format!("the scale {tok:?} must be a non-zero number (its sign gives the byte order)"),
        ));
    }
    let little_endian = scale < 0.0;
    let mut data_at = scale_at + tok.len();
    // Exactly one separator after the scale: the data may itself start with whitespace bytes.
    match bytes.get(data_at..data_at + 2) {
        Some(b"\r\n") => data_at += 2,
        _ if data_at < bytes.len() => data_at += 1,
        _ => {}
    }
    let count = crate::io::f32_grid_len(width, height, channels, origin, 2)?;
    let available = bytes.len().saturating_sub(data_at);
    if available < count * 4 {
        return Err(Error::format(
            origin,
            bytes.len() as u64,
            format!(
                "truncated: {width}x{height}x{channels} floats need {} bytes of data from byte {data_at}, the file has {available}",
                count * 4
            ),
        ));
    }
    let raw = &bytes[data_at..data_at + count * 4];
    let row = width * channels;
    let mut data = vec![0f32; count];
    // Stored bottom row first: file row r is image row height-1-r.
    for (r, chunk) in raw.chunks_exact(row * 4).enumerate() {
        let y = height - 1 - r;
        for (dst, b) in data[y * row..(y + 1) * row]
            .iter_mut()
            .zip(chunk.chunks_exact(4))
        {
            let b = [b[0], b[1], b[2], b[3]];
            *dst = if little_endian {
                f32::from_le_bytes(b)
            } else {
                f32::from_be_bytes(b)
            };
        }
    }
    Ok(Pfm {
        width,
        height,
        channels,
        data,
    })
}
