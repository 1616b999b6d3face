//! File formats, one per file: each has `read_*` / `write_*` returning [`crate::Result`], and every
//! write is atomic (a temporary file in the same folder, then a rename).
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::{Error, Result};

pub mod cam;
pub mod colmap;
pub mod image;
pub mod map;
pub mod mat;
pub mod outputs;
pub mod pair;
pub mod pfm;
pub mod ply;

pub use cam::{read_cam, write_cam};
pub use colmap::{read_colmap_array, write_colmap_array, ColmapArray};
pub use image::{network_to_rgb, read_rgb, rgb_to_network, write_gray, write_rgb};
pub use map::Map;
pub use outputs::OutputNames;
pub use pair::{read_pair, write_pair, PairEntry, PairList};
pub use pfm::{count_non_finite, read_pfm, read_pfm_map, write_pfm, write_pfm_map, Pfm};
pub use ply::{read_ply, write_ply, PointCloud};

/// Writes a file atomically: `write` fills a temporary file beside `path`, which is then synced
/// and renamed over `path`, so a reader never sees a half-written file.
pub fn atomic_write(
    path: &Path,
    write: impl FnOnce(&mut std::io::BufWriter<WritebackFile>) -> std::io::Result<()>,
) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| Error::invalid(path, "not a file path"))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".tmp{}", std::process::id()));
    let tmp: PathBuf = dir.join(tmp_name);
    let result = (|| {
        let file = WritebackFile::new(std::fs::File::create(&tmp)?);
        let mut w = std::io::BufWriter::new(file);
        write(&mut w)?;
        w.flush()?;
        w.get_ref().file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}

/// The file [`atomic_write`] fills. On Linux it asks the kernel to start writing each further
/// 32 MiB to disk as soon as they are written (`sync_file_range`, which does not wait), so the
/// final sync of a large output (a fused cloud of hundreds of MB) waits for the tail only,
/// instead of for the whole file after the last byte.
pub struct WritebackFile {
    file: std::fs::File,
    written: u64,
    started: u64,
}

impl WritebackFile {
    /// Bytes between two write-back requests.
    const CHUNK: u64 = 32 << 20;

    fn new(file: std::fs::File) -> Self {
        WritebackFile {
            file,
            written: 0,
            started: 0,
        }
    }
}

impl std::io::Write for WritebackFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        self.written += n as u64;
        if self.written - self.started >= Self::CHUNK {
            crate::runtime::start_write_back(&self.file, self.started, self.written - self.started);
            self.started = self.written;
        }
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

/// Encoders that patch a header (PNG, TIFF) seek back; the write-back requests then go on
/// from the new position (the final sync covers everything anyway).
impl std::io::Seek for WritebackFile {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        let at = self.file.seek(pos)?;
        (self.written, self.started) = (at, at);
        Ok(at)
    }
}

/// Reads a whole file, naming it in the error.
pub fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Reads a whole text file, naming it in the error.
pub fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

/// The number of float32 values of a `width x height x channels` grid, or a format error at
/// `offset` of `origin` when that many values (4 bytes each) cannot even be addressed.
pub(crate) fn f32_grid_len(
    width: usize,
    height: usize,
    channels: usize,
    origin: &Path,
    offset: u64,
) -> Result<usize> {
    width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels))
        .filter(|n| n.checked_mul(4).is_some())
        .ok_or_else(|| {
            Error::format(
                origin,
                offset,
                format!("the size {width}x{height}x{channels} is too large"),
            )
        })
}
