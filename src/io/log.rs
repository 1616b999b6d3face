//! Camera trajectories in the Tanks and Temples `.log` format (`read_trajectory` and
//! `write_trajectory` in the toolbox's `python_toolbox/evaluation/trajectory_io.py`). Per camera,
//! five lines:
//!
//! ```text
//! k k 0                 (metadata: three integers; "k -1 0" marks an image without a pose)
//! r11 r12 r13 cx        (4 rows: the camera-to-world pose)
//! r21 r22 r23 cy
//! r31 r32 r33 cz
//! 0 0 0 1
//! ```
//!
//! The `k`-th entry is the camera of the `k`-th image (the images sorted by name), so the
//! evaluation pairs the cameras of two logs by their position in the file. Blank lines between
//! entries are skipped.
use std::io::Write;
use std::path::Path;

use crate::camera::Camera;
use crate::io::{atomic_write, read_text};
use crate::linalg::Mat4;
use crate::{Error, Result};

/// One camera of a trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogEntry {
    /// The metadata line: `[k, k, 0]` for image `k`, `[k, -1, 0]` for an image without a pose
    /// (the toolbox's `convert_to_logfile.py`).
    pub metadata: [i64; 3],
    /// Camera to world, row-major.
    pub pose: Mat4,
}

impl LogEntry {
    /// The entry of image `k` seen by `camera` (world-to-camera extrinsic): its pose is the
    /// inverse of the extrinsic, `[Rᵀ | c; 0 0 0 1]` with the centre `c = -Rᵀ t`.
    pub fn from_camera(k: usize, camera: &Camera) -> Self {
        let r = camera.rotation();
        let c = camera.center();
        let mut pose = [[0.0; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                pose[i][j] = r[j][i];
            }
            pose[i][3] = c[i];
        }
        pose[3][3] = 1.0;
        LogEntry {
            metadata: [k as i64, k as i64, 0],
            pose,
        }
    }

    /// The placeholder of image `k` when it has no camera: metadata `k -1 0` and the identity
    /// pose, as the toolbox's `convert_to_logfile.py` writes it.
    pub fn missing(k: usize) -> Self {
        let mut pose = [[0.0; 4]; 4];
        for (i, row) in pose.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        LogEntry {
            metadata: [k as i64, -1, 0],
            pose,
        }
    }

    /// The camera centre: the translation column of the pose.
    pub fn center(&self) -> [f64; 3] {
        [self.pose[0][3], self.pose[1][3], self.pose[2][3]]
    }
}

/// Reads a `.log` trajectory.
pub fn read_log(path: &Path) -> Result<Vec<LogEntry>> {
    parse_log(&read_text(path)?, path)
}

/// [`read_log`] on text in memory; `origin` names it in errors.
pub fn parse_log(text: &str, origin: &Path) -> Result<Vec<LogEntry>> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    let mut entries = Vec::new();
    while let Some((line, meta)) = lines.next() {
        let ints: Vec<&str> = meta.split_whitespace().collect();
        let metadata = match ints.as_slice() {
            [a, b, c] => {
                let int = |t: &str| {
                    t.parse::<i64>().map_err(|_| {
                        Error::parse(
                            origin,
                            line,
                            format!("the metadata {t:?} is not an integer"),
                        )
                    })
                };
                [int(a)?, int(b)?, int(c)?]
            }
            _ => {
                return Err(Error::parse(
                    origin,
                    line,
                    format!("an entry starts with a metadata line of 3 integers, found {meta:?}"),
                ))
            }
        };
        let mut pose = [[0.0; 4]; 4];
        for (r, row) in pose.iter_mut().enumerate() {
            let (line, text) = lines.next().ok_or_else(|| {
                Error::parse(
                    origin,
                    line,
                    format!("the entry {metadata:?} ends after {r} of its 4 matrix rows"),
                )
            })?;
            let values: Vec<&str> = text.split_whitespace().collect();
            if values.len() != 4 {
                return Err(Error::parse(
                    origin,
                    line,
                    format!("a matrix row has 4 numbers, found {}", values.len()),
                ));
            }
            for (v, t) in row.iter_mut().zip(values) {
                *v = match t.parse::<f64>() {
                    Ok(x) if x.is_finite() => x,
                    _ => {
                        return Err(Error::parse(
                            origin,
                            line,
                            format!("{t:?} is not a finite number"),
                        ))
                    }
                };
            }
        }
        entries.push(LogEntry { metadata, pose });
    }
    Ok(entries)
}

/// The text of a `.log` file: the toolbox's layout, numbers in shortest round-trip form (the
/// toolbox writes 12 decimals; any reader of numbers reads both).
pub fn log_to_string(entries: &[LogEntry]) -> String {
    let mut s = String::new();
    for e in entries {
        let [a, b, c] = e.metadata;
        s += &format!("{a} {b} {c}\n");
        for row in &e.pose {
            let r: Vec<String> = row.iter().map(|v| v.to_string()).collect();
            s += &r.join(" ");
            s.push('\n');
        }
    }
    s
}

/// Writes a `.log` trajectory (atomically).
pub fn write_log(path: &Path, entries: &[LogEntry]) -> Result<()> {
    let text = log_to_string(entries);
    atomic_write(path, |w| w.write_all(text.as_bytes()))
}

/// The trajectory of cameras given by view id: one entry per image `0..count` (`count` at least
/// the largest id + 1), each id's pose, and the placeholder of [`LogEntry::missing`] for ids
/// without a camera.
pub fn trajectory_from_cameras(cameras: &[(usize, Camera)], count: Option<usize>) -> Vec<LogEntry> {
    let n = cameras
        .iter()
        .map(|(id, _)| id + 1)
        .max()
        .unwrap_or(0)
        .max(count.unwrap_or(0));
    let mut entries: Vec<LogEntry> = (0..n).map(LogEntry::missing).collect();
    for (id, cam) in cameras {
        entries[*id] = LogEntry::from_camera(*id, cam);
    }
    entries
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_errors_name_the_line() {
        let p = Path::new("t.log");
        let ok = "0 0 0\n1 0 0 1\n0 1 0 2\n0 0 1 3\n0 0 0 1\n\n";
        let e = parse_log(ok, p).unwrap();
        assert_eq!(e.len(), 1);
        assert_eq!(e[0].center(), [1.0, 2.0, 3.0]);
        let bad = "0 0 0\n1 0 0 1\n0 1 0 2\n0 0 1\n0 0 0 1\n";
        let msg = parse_log(bad, p).unwrap_err().to_string();
        assert!(msg.starts_with("t.log:4:"), "{msg}");
        let short = "0 0 0\n1 0 0 1\n";
        let msg = parse_log(short, p).unwrap_err().to_string();
        assert!(msg.contains("ends after 1 of its 4"), "{msg}");
        let meta = "0 x 0\n";
        assert!(parse_log(meta, p)
            .unwrap_err()
            .to_string()
            .contains("t.log:1:"));
    }
}
