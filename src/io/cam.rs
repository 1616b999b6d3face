//! MVSNet camera text files (`load_cam` in the official `utils/io_utils.py`):
//!
//! ```text
//! extrinsic
//! r11 r12 r13 t1      (4 rows: world to camera)
//! ...
//! intrinsic
//! fx s cx             (3 rows)
//! ...
//! d_min interval [num [max]]
//! ```
//!
//! The file is read as whitespace-separated tokens (so the layout of lines does not matter): the
//! keyword `extrinsic`, 16 numbers, `intrinsic`, 9 numbers, then 2, 3 or 4 depth numbers, i.e. 29,
//! 30 or 31 tokens. Any other count is an error, not the official loader's silent all-zero camera.
use std::io::Write;
use std::path::Path;

use crate::io::{atomic_write, read_bytes};
use crate::{Camera, DepthRange, Error, Result};

/// Whitespace-separated tokens of `text` with their 1-based line numbers.
pub(crate) fn tokens_with_lines(text: &str) -> Vec<(usize, &str)> {
    text.lines()
        .enumerate()
        .flat_map(|(i, l)| l.split_whitespace().map(move |t| (i + 1, t)))
        .collect()
}

/// Reads a camera file.
pub fn read_cam(path: &Path) -> Result<(Camera, DepthRange)> {
    parse_cam_bytes(&read_bytes(path)?, path)
}

/// [`read_cam`] on bytes already in memory; `origin` names them in errors.
pub fn parse_cam_bytes(bytes: &[u8], origin: &Path) -> Result<(Camera, DepthRange)> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        let line = 1 + bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count();
        Error::parse(origin, line, "not UTF-8 text")
    })?;
    let tokens = tokens_with_lines(text);
    let last_line = tokens.last().map_or(1, |t| t.0);
    if !(29..=31).contains(&tokens.len()) {
        return Err(Error::parse(
            origin,
            last_line,
            format!(
                "a camera file has 29, 30 or 31 tokens (\"extrinsic\", 16 numbers, \"intrinsic\", 9 numbers, \
                 then d_min interval [num [max]]), found {}",
                tokens.len()
            ),
        ));
    }
    let keyword = |i: usize, word: &str| -> Result<()> {
        let (line, tok) = tokens[i];
        if tok != word {
            return Err(Error::parse(
                origin,
                line,
                format!("expected the keyword {word:?}, found {tok:?}"),
            ));
        }
        Ok(())
    };
    let number = |i: usize, what: &str| -> Result<f64> {
        let (line, tok) = tokens[i];
        match tok.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(_) => Err(Error::parse(
                origin,
                line,
                format!("{what} is {tok:?}, not a finite number"),
            )),
            Err(_) => Err(Error::parse(
                origin,
                line,
                format!("{what} {tok:?} is not a number"),
            )),
        }
    };
    keyword(0, "extrinsic")?;
    let mut extrinsic = [[0.0; 4]; 4];
    for (i, row) in extrinsic.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = number(1 + i * 4 + j, &format!("extrinsic[{i}][{j}]"))?;
        }
    }
    keyword(17, "intrinsic")?;
    let mut intrinsic = [[0.0; 3]; 3];
    for (i, row) in intrinsic.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = number(18 + i * 3 + j, &format!("intrinsic[{i}][{j}]"))?;
        }
    }
    let cam = Camera {
        extrinsic,
        intrinsic,
    };
    if !cam.intrinsic_is_invertible() {
        return Err(Error::parse(
            origin,
            tokens[17].0,
            format!("the intrinsic matrix {intrinsic:?} is singular"),
        ));
    }
    let start = number(27, "d_min")?;
    let interval = number(28, "the depth interval")?;
    let num = (tokens.len() > 29)
        .then(|| number(29, "the depth count"))
        .transpose()?;
    let max = (tokens.len() > 30)
        .then(|| number(30, "d_max"))
        .transpose()?;
    Ok((
        cam,
        DepthRange {
            start,
            interval,
            num,
            max,
        },
    ))
}

/// The text of a camera file: the official layout (4 extrinsic rows, a blank line, 3 intrinsic
/// rows, a blank line, the depth line), with shortest round-trip float formatting.
pub fn cam_to_string(cam: &Camera, depth: &DepthRange) -> String {
    let mut s = String::from("extrinsic\n");
    let row = |r: &[f64]| r.iter().map(f64::to_string).collect::<Vec<_>>().join(" ");
    for r in &cam.extrinsic {
        s += &row(r);
        s.push('\n');
    }
    s += "\nintrinsic\n";
    for r in &cam.intrinsic {
        s += &row(r);
        s.push('\n');
    }
    s.push('\n');
    let mut d = vec![depth.start, depth.interval];
    if let Some(num) = depth.num {
        d.push(num);
        // A max without num cannot be written: the 4th number is only read as max after num.
        if let Some(max) = depth.max {
            d.push(max);
        }
    }
    s += &row(&d);
    s.push('\n');
    s
}

/// Writes a camera file with as many depth numbers as `depth` has (2, 3 or 4).
/// A `max` without a `num` is an error, since the format cannot express it.
pub fn write_cam(path: &Path, cam: &Camera, depth: &DepthRange) -> Result<()> {
    if depth.num.is_none() && depth.max.is_some() {
        return Err(Error::invalid(
            path,
            "a depth range with d_max but no count cannot be written (the 4th number follows the 3rd)",
        ));
    }
    let text = cam_to_string(cam, depth);
    atomic_write(path, |w| w.write_all(text.as_bytes()))
}
