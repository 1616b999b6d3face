//! COLMAP's binary model (`cameras.bin`, `images.bin`, `points3D.bin`), little-endian, as written
//! by `Reconstruction::WriteBinary` in COLMAP 3.x:
//!
//! * cameras: `u64 n`, then per camera `u32 id, i32 model_id, u64 width, u64 height, f64 params[]`;
//! * images: `u64 n`, then per image `u32 id, f64 qvec[4], f64 tvec[3], u32 camera_id,
//!   name bytes + NUL, u64 m, m x (f64 x, f64 y, u64 point3D_id)` (`u64::MAX` = none);
//! * points3D: `u64 n`, then per point `u64 id, f64 xyz[3], u8 rgb[3], f64 error, u64 t,
//!   t x (u32 image_id, u32 point2D_idx)`.
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use super::model::{CameraModel, ColmapCamera, ColmapImage, Point2D, Point3D, SparseModel};
use crate::io::{atomic_write, read_bytes};
use crate::{Error, Result};

/// Reads the three binary files of `dir`.
pub fn read_binary(dir: &Path) -> Result<SparseModel> {
    Ok(SparseModel {
        cameras: read_cameras_binary(&dir.join("cameras.bin"))?,
        images: read_images_binary(&dir.join("images.bin"))?,
        points: read_points3d_binary(&dir.join("points3D.bin"))?,
    })
}

/// Writes the three binary files into `dir` (atomically, each).
pub fn write_binary(model: &SparseModel, dir: &Path) -> Result<()> {
    atomic_write(&dir.join("cameras.bin"), |w| {
        w.write_all(&(model.cameras.len() as u64).to_le_bytes())?;
        for c in model.cameras.values() {
            w.write_all(&c.id.to_le_bytes())?;
            w.write_all(&c.model.id().to_le_bytes())?;
            w.write_all(&c.width.to_le_bytes())?;
            w.write_all(&c.height.to_le_bytes())?;
            for p in &c.params {
                w.write_all(&p.to_le_bytes())?;
            }
        }
        Ok(())
    })?;
    let images_path = dir.join("images.bin");
    if let Some(i) = model.images.values().find(|i| i.name.contains('\0')) {
        return Err(Error::invalid(
            &images_path,
            format!("image {}: the name contains a NUL byte", i.id),
        ));
    }
    atomic_write(&images_path, |w| {
        w.write_all(&(model.images.len() as u64).to_le_bytes())?;
        for i in model.images.values() {
            w.write_all(&i.id.to_le_bytes())?;
            for v in i.qvec.iter().chain(&i.tvec) {
                w.write_all(&v.to_le_bytes())?;
            }
            w.write_all(&i.camera_id.to_le_bytes())?;
            w.write_all(i.name.as_bytes())?;
            w.write_all(&[0])?;
            w.write_all(&(i.points2d.len() as u64).to_le_bytes())?;
            for p in &i.points2d {
                w.write_all(&p.xy[0].to_le_bytes())?;
                w.write_all(&p.xy[1].to_le_bytes())?;
                w.write_all(&p.point3d_id.unwrap_or(u64::MAX).to_le_bytes())?;
            }
        }
        Ok(())
    })?;
    atomic_write(&dir.join("points3D.bin"), |w| {
        w.write_all(&(model.points.len() as u64).to_le_bytes())?;
        for p in model.points.values() {
            w.write_all(&p.id.to_le_bytes())?;
            for v in &p.xyz {
                w.write_all(&v.to_le_bytes())?;
            }
            w.write_all(&p.rgb)?;
            w.write_all(&p.error.to_le_bytes())?;
            w.write_all(&(p.track.len() as u64).to_le_bytes())?;
            for (image_id, idx) in &p.track {
                w.write_all(&image_id.to_le_bytes())?;
                w.write_all(&idx.to_le_bytes())?;
            }
        }
        Ok(())
    })
}

/// A little-endian reader over a whole file that knows its byte offset, so every error says
/// where the file stopped making sense.
struct Reader<'a> {
    path: &'a Path,
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.data.len() - self.pos < n {
            return Err(Error::format(
                self.path,
                self.pos as u64,
                format!(
                    "truncated: {what} needs {n} bytes, {} left (file of {} bytes)",
                    self.data.len() - self.pos,
                    self.data.len()
                ),
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take(1, what)?[0])
    }
    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(
            self.take(4, what)?.try_into().expect("4 bytes"),
        ))
    }
    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(
            self.take(4, what)?.try_into().expect("4 bytes"),
        ))
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(
            self.take(8, what)?.try_into().expect("8 bytes"),
        ))
    }
    fn f64(&mut self, what: &str) -> Result<f64> {
        Ok(f64::from_le_bytes(
            self.take(8, what)?.try_into().expect("8 bytes"),
        ))
    }
    fn finite(&mut self, what: &str) -> Result<f64> {
        let at = self.pos;
        let v = self.f64(what)?;
        if !v.is_finite() {
            return Err(self.error_at(at, format!("{what} is {v}")));
        }
        Ok(v)
    }
    /// A count of records of at least `min_size` bytes each; a count that cannot fit in the rest
    /// of the file is reported here rather than as a huge allocation.
    fn count(&mut self, what: &str, min_size: usize) -> Result<usize> {
        let at = self.pos;
        let n = self.u64(what)?;
        let left = (self.data.len() - self.pos) as u64;
        if n.saturating_mul(min_size as u64) > left {
            return Err(self.error_at(
                at,
                format!("{what} = {n} needs at least {} bytes, {left} left (truncated or not a COLMAP model)", n.saturating_mul(min_size as u64)),
            ));
        }
        Ok(n as usize)
    }
    fn error_at(&self, offset: usize, msg: impl Into<String>) -> Error {
        Error::format(self.path, offset as u64, msg)
    }
    fn finish(&self) -> Result<()> {
        if self.pos != self.data.len() {
            return Err(self.error_at(
                self.pos,
                format!(
                    "{} trailing bytes after the last record",
                    self.data.len() - self.pos
                ),
            ));
        }
        Ok(())
    }
}

/// Reads `cameras.bin`.
pub fn read_cameras_binary(path: &Path) -> Result<BTreeMap<u32, ColmapCamera>> {
    let data = read_bytes(path)?;
    let mut r = Reader {
        path,
        data: &data,
        pos: 0,
    };
    let n = r.count("the number of cameras", 24)?;
    let mut cameras = BTreeMap::new();
    for k in 0..n {
        let start = r.pos;
        let id = r.u32(&format!("camera {k}: CAMERA_ID"))?;
        let model_at = r.pos;
        let model_id = r.i32(&format!("camera {id}: MODEL_ID"))?;
        let model = CameraModel::from_id(model_id).ok_or_else(|| {
            r.error_at(
                model_at,
                format!("camera {id}: unknown model id {model_id}"),
            )
        })?;
        let width = r.u64(&format!("camera {id}: WIDTH"))?;
        let height = r.u64(&format!("camera {id}: HEIGHT"))?;
        let params = (0..model.num_params())
            .map(|j| r.finite(&format!("camera {id}: parameter {j} of {}", model.name())))
            .collect::<Result<Vec<f64>>>()?;
        let camera = ColmapCamera {
            id,
            model,
            width,
            height,
            params,
        };
        if cameras.insert(id, camera).is_some() {
            return Err(r.error_at(start, format!("camera {id} listed twice")));
        }
    }
    r.finish()?;
    Ok(cameras)
}

/// Reads `images.bin`.
pub fn read_images_binary(path: &Path) -> Result<BTreeMap<u32, ColmapImage>> {
    let data = read_bytes(path)?;
    let mut r = Reader {
        path,
        data: &data,
        pos: 0,
    };
    let n = r.count("the number of images", 4 + 56 + 4 + 1 + 8)?;
    let mut images = BTreeMap::new();
    for k in 0..n {
        let start = r.pos;
        let id = r.u32(&format!("image {k}: IMAGE_ID"))?;
        let mut qvec = [0.0; 4];
        for (j, q) in qvec.iter_mut().enumerate() {
            *q = r.finite(&format!("image {id}: qvec[{j}]"))?;
        }
        if qvec.iter().all(|q| *q == 0.0) {
            return Err(r.error_at(start, format!("image {id}: the quaternion is zero")));
        }
        let mut tvec = [0.0; 3];
        for (j, t) in tvec.iter_mut().enumerate() {
            *t = r.finite(&format!("image {id}: tvec[{j}]"))?;
        }
        let camera_id = r.u32(&format!("image {id}: CAMERA_ID"))?;
        let name_at = r.pos;
        let len = r.data[r.pos..]
            .iter()
            .position(|b| *b == 0)
            .ok_or_else(|| {
                r.error_at(
                    name_at,
                    format!("truncated: image {id}: the name has no terminating NUL"),
                )
            })?;
        let name = std::str::from_utf8(r.take(len, "name")?)
            .map_err(|_| r.error_at(name_at, format!("image {id}: the name is not UTF-8")))?
            .to_string();
        r.take(1, "NUL")?;
        let m = r.count(&format!("image {id}: the number of keypoints"), 24)?;
        let mut points2d = Vec::with_capacity(m);
        for j in 0..m {
            let x = r.f64(&format!("image {id}: keypoint {j} x"))?;
            let y = r.f64(&format!("image {id}: keypoint {j} y"))?;
            let pid = r.u64(&format!("image {id}: keypoint {j} POINT3D_ID"))?;
            points2d.push(Point2D {
                xy: [x, y],
                point3d_id: (pid != u64::MAX).then_some(pid),
            });
        }
        let image = ColmapImage {
            id,
            qvec,
            tvec,
            camera_id,
            name,
            points2d,
        };
        if images.insert(id, image).is_some() {
            return Err(r.error_at(start, format!("image {id} listed twice")));
        }
    }
    r.finish()?;
    Ok(images)
}

/// Reads `points3D.bin`.
pub fn read_points3d_binary(path: &Path) -> Result<BTreeMap<u64, Point3D>> {
    let data = read_bytes(path)?;
    let mut r = Reader {
        path,
        data: &data,
        pos: 0,
    };
    let n = r.count("the number of points", 8 + 24 + 3 + 8 + 8)?;
    let mut points = BTreeMap::new();
    for k in 0..n {
        let start = r.pos;
        let id = r.u64(&format!("point {k}: POINT3D_ID"))?;
        let mut xyz = [0.0; 3];
        for (j, v) in xyz.iter_mut().enumerate() {
            *v = r.finite(&format!("point {id}: xyz[{j}]"))?;
        }
        let rgb = [r.u8("R")?, r.u8("G")?, r.u8("B")?];
        let error = r.f64(&format!("point {id}: ERROR"))?;
        let t = r.count(&format!("point {id}: the track length"), 8)?;
        let track = (0..t)
            .map(|j| {
                Ok((
                    r.u32(&format!("point {id}: track {j} IMAGE_ID"))?,
                    r.u32(&format!("point {id}: track {j} POINT2D_IDX"))?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        if points
            .insert(
                id,
                Point3D {
                    id,
                    xyz,
                    rgb,
                    error,
                    track,
                },
            )
            .is_some()
        {
            return Err(r.error_at(start, format!("point {id} listed twice")));
        }
    }
    r.finish()?;
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::colmap::ModelFormat;

    fn sample() -> SparseModel {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("cameras.txt"),
            crate::colmap::text::tests::CAMERAS,
        )
        .unwrap();
        std::fs::write(
            dir.path().join("images.txt"),
            crate::colmap::text::tests::IMAGES,
        )
        .unwrap();
        std::fs::write(
            dir.path().join("points3D.txt"),
            crate::colmap::text::tests::POINTS,
        )
        .unwrap();
        crate::colmap::text::read_text(dir.path()).unwrap()
    }

    #[test]
    fn binary_writer_and_reader_round_trip() {
        let m = sample();
        let dir = tempfile::tempdir().unwrap();
        m.write(dir.path(), ModelFormat::Binary).unwrap();
        let (back, format) = SparseModel::read(dir.path()).unwrap();
        assert_eq!(format, ModelFormat::Binary);
        assert_eq!(back, m);
        // cameras.bin of the sample: 8 + (4+4+8+8+4*8) + (4+4+8+8+3*8) bytes.
        let len = std::fs::metadata(dir.path().join("cameras.bin"))
            .unwrap()
            .len();
        assert_eq!(len, 8 + 56 + 48);
    }

    #[test]
    fn truncated_files_report_the_byte_offset() {
        let m = sample();
        let dir = tempfile::tempdir().unwrap();
        m.write(dir.path(), ModelFormat::Binary).unwrap();
        let images = dir.path().join("images.bin");
        let bytes = std::fs::read(&images).unwrap();
        // Cut inside the third image's tvec: 8 (count) + the first two records, then 4 + 32 + 8.
        let record =
            |name: &str, keypoints: usize| 4 + 56 + 4 + name.len() + 1 + 8 + 24 * keypoints;
        let cut = 8 + record("a.jpg", 2) + record("b.png", 0) + 4 + 32 + 8;
        assert_eq!(bytes.len(), cut - 44 + record("c.jpg", 1));
        std::fs::write(&images, &bytes[..cut]).unwrap();
        let e = read_images_binary(&images).unwrap_err().to_string();
        assert!(
            e.contains(&format!("at byte {cut}")) && e.contains("image 11: tvec[1]"),
            "{e}"
        );

        // A count that cannot fit in the file is caught before reading (or allocating) records.
        std::fs::write(&images, &bytes[..100]).unwrap();
        let e = read_images_binary(&images).unwrap_err().to_string();
        assert!(
            e.contains("at byte 0") && e.contains("number of images = 3"),
            "{e}"
        );
        let cameras = dir.path().join("cameras.bin");
        std::fs::write(&cameras, u64::MAX.to_le_bytes()).unwrap();
        let e = read_cameras_binary(&cameras).unwrap_err().to_string();
        assert!(
            e.contains("at byte 0") && e.contains("number of cameras"),
            "{e}"
        );

        // Trailing garbage is reported too.
        let points = dir.path().join("points3D.bin");
        let mut bytes = std::fs::read(&points).unwrap();
        let n = bytes.len();
        bytes.extend_from_slice(&[1, 2, 3]);
        std::fs::write(&points, &bytes).unwrap();
        let e = read_points3d_binary(&points).unwrap_err().to_string();
        assert!(
            e.contains(&format!("at byte {n}")) && e.contains("3 trailing bytes"),
            "{e}"
        );
    }
}
