//! The COLMAP sparse model in memory: cameras, registered images and 3D points, keyed by COLMAP's ids.
//!
//! Ids are kept as COLMAP writes them; they need not be contiguous (the importer maps them to view
//! indices 0..N and writes the mapping).
use std::collections::BTreeMap;
use std::path::Path;

use crate::camera::Camera;
use crate::linalg::{unit_quaternion_to_rotation, Mat3, Vec3};
use crate::{Error, Result};

/// COLMAP's camera models (`colmap/base/camera_models.h`), with their ids in the binary format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CameraModel {
    /// `f, cx, cy`.
    SimplePinhole,
    /// `fx, fy, cx, cy`.
    Pinhole,
    /// `f, cx, cy, k`.
    SimpleRadial,
    /// `f, cx, cy, k1, k2`.
    Radial,
    /// `fx, fy, cx, cy, k1, k2, p1, p2`.
    Opencv,
    /// `fx, fy, cx, cy, k1, k2, k3, k4`.
    OpencvFisheye,
    /// `fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6`.
    FullOpencv,
    /// `fx, fy, cx, cy, omega`.
    Fov,
    /// `f, cx, cy, k`.
    SimpleRadialFisheye,
    /// `f, cx, cy, k1, k2`.
    RadialFisheye,
    /// `fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1`.
    ThinPrismFisheye,
}

const MODELS: [(CameraModel, i32, &str, usize); 11] = [
    (CameraModel::SimplePinhole, 0, "SIMPLE_PINHOLE", 3),
    (CameraModel::Pinhole, 1, "PINHOLE", 4),
    (CameraModel::SimpleRadial, 2, "SIMPLE_RADIAL", 4),
    (CameraModel::Radial, 3, "RADIAL", 5),
    (CameraModel::Opencv, 4, "OPENCV", 8),
    (CameraModel::OpencvFisheye, 5, "OPENCV_FISHEYE", 8),
    (CameraModel::FullOpencv, 6, "FULL_OPENCV", 12),
    (CameraModel::Fov, 7, "FOV", 5),
    (
        CameraModel::SimpleRadialFisheye,
        8,
        "SIMPLE_RADIAL_FISHEYE",
        4,
    ),
    (CameraModel::RadialFisheye, 9, "RADIAL_FISHEYE", 5),
    (CameraModel::ThinPrismFisheye, 10, "THIN_PRISM_FISHEYE", 12),
];

impl CameraModel {
    fn row(self) -> &'static (CameraModel, i32, &'static str, usize) {
        MODELS
            .iter()
            .find(|m| m.0 == self)
            .expect("every model is in the table")
    }
    /// The id used in `cameras.bin`.
    pub fn id(self) -> i32 {
        self.row().1
    }
    /// The name used in `cameras.txt`.
    pub fn name(self) -> &'static str {
        self.row().2
    }
    /// How many parameters the model has.
    pub fn num_params(self) -> usize {
        self.row().3
    }
    /// The model with binary id `id`.
    pub fn from_id(id: i32) -> Option<Self> {
        MODELS.iter().find(|m| m.1 == id).map(|m| m.0)
    }
    /// The model named `name` (as in `cameras.txt`).
    pub fn from_name(name: &str) -> Option<Self> {
        MODELS.iter().find(|m| m.2 == name).map(|m| m.0)
    }
}

/// One entry of `cameras.{txt,bin}`.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapCamera {
    /// COLMAP's camera id.
    pub id: u32,
    /// The projection model.
    pub model: CameraModel,
    /// Image width in pixels.
    pub width: u64,
    /// Image height in pixels.
    pub height: u64,
    /// The model's parameters, `model.num_params()` of them.
    pub params: Vec<f64>,
}

impl ColmapCamera {
    /// A PINHOLE camera from `K` (the skew is dropped: COLMAP has none).
    pub fn pinhole(id: u32, width: u64, height: u64, k: &Mat3) -> Self {
        ColmapCamera {
            id,
            model: CameraModel::Pinhole,
            width,
            height,
            params: vec![k[0][0], k[1][1], k[0][2], k[1][2]],
        }
    }

    /// The intrinsic matrix `K` of a PINHOLE or SIMPLE_PINHOLE camera. Distorted models are
    /// refused: their pixels do not follow a pinhole, so a depth-from-homography network would
    /// silently use wrong rays (the official colmap2mvsnet drops the distortion terms).
    pub fn intrinsic(&self) -> std::result::Result<Mat3, String> {
        let (fx, fy, cx, cy) = match self.model {
            CameraModel::SimplePinhole => (self.params[0], self.params[0], self.params[1], self.params[2]),
            CameraModel::Pinhole => (self.params[0], self.params[1], self.params[2], self.params[3]),
            other => {
                return Err(format!(
                    "camera {} uses the distorted model {}; only PINHOLE and SIMPLE_PINHOLE are supported: \
                     run `colmap image_undistorter --image_path IMAGES --input_path SPARSE --output_path DENSE` \
                     first and import DENSE/sparse with the images in DENSE/images",
                    self.id,
                    other.name()
                ))
            }
        };
        Ok([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    }
}

/// One observation of an image: a keypoint and the 3D point it belongs to, if any.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point2D {
    /// Continuous pixel coordinates (pixel centres at +0.5).
    pub xy: [f64; 2],
    /// The 3D point, or `None` (`-1` in text, `u64::MAX` in binary).
    pub point3d_id: Option<u64>,
}

/// One registered image of `images.{txt,bin}`.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapImage {
    /// COLMAP's image id.
    pub id: u32,
    /// World-to-camera rotation as a unit quaternion `(w, x, y, z)`.
    pub qvec: [f64; 4],
    /// World-to-camera translation.
    pub tvec: Vec3,
    /// The camera (intrinsics) of this image.
    pub camera_id: u32,
    /// File name relative to the image folder.
    pub name: String,
    /// Keypoints, in COLMAP's order (a track refers to them by index).
    pub points2d: Vec<Point2D>,
}

impl ColmapImage {
    /// The world-to-camera rotation matrix of the (normalized) quaternion.
    pub fn rotation(&self) -> Mat3 {
        quaternion_to_rotation(self.qvec)
    }

    /// The MVSNet camera of this image with intrinsic `k`.
    pub fn camera(&self, k: Mat3) -> Camera {
        Camera::from_rt(self.rotation(), self.tvec, k)
    }

    /// The ids of the 3D points this image observes, each once, in keypoint order.
    pub fn observed_point_ids(&self) -> Vec<u64> {
        let mut seen = std::collections::HashSet::new();
        self.points2d
            .iter()
            .filter_map(|p| p.point3d_id)
            .filter(|id| seen.insert(*id))
            .collect()
    }
}

/// One entry of `points3D.{txt,bin}`.
#[derive(Debug, Clone, PartialEq)]
pub struct Point3D {
    /// COLMAP's point id.
    pub id: u64,
    /// World position.
    pub xyz: Vec3,
    /// Colour.
    pub rgb: [u8; 3],
    /// Mean reprojection error in pixels.
    pub error: f64,
    /// `(image id, keypoint index)` of every observation.
    pub track: Vec<(u32, u32)>,
}

/// Which files a model was read from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelFormat {
    /// `cameras.txt`, `images.txt`, `points3D.txt`.
    Text,
    /// `cameras.bin`, `images.bin`, `points3D.bin`.
    Binary,
}

/// A COLMAP sparse reconstruction.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SparseModel {
    /// By camera id.
    pub cameras: BTreeMap<u32, ColmapCamera>,
    /// Registered images, by image id.
    pub images: BTreeMap<u32, ColmapImage>,
    /// By point id.
    pub points: BTreeMap<u64, Point3D>,
}

impl SparseModel {
    /// Reads the model in `dir`: the binary files when `cameras.bin`, `images.bin` and
    /// `points3D.bin` are all there, else the text files.
    pub fn read(dir: &Path) -> Result<(SparseModel, ModelFormat)> {
        let has = |names: [&str; 3]| names.iter().all(|n| dir.join(n).is_file());
        if has(["cameras.bin", "images.bin", "points3D.bin"]) {
            Ok((super::binary::read_binary(dir)?, ModelFormat::Binary))
        } else if has(["cameras.txt", "images.txt", "points3D.txt"]) {
            Ok((super::text::read_text(dir)?, ModelFormat::Text))
        } else {
            Err(Error::invalid(
                dir,
                "not a COLMAP sparse model: expected cameras, images and points3D as .bin or .txt \
                 (a mapper output folder such as sparse/0)",
            ))
        }
    }

    /// Writes the model to `dir` in `format` (creating `dir`).
    pub fn write(&self, dir: &Path, format: ModelFormat) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        match format {
            ModelFormat::Text => super::text::write_text(self, dir),
            ModelFormat::Binary => super::binary::write_binary(self, dir),
        }
    }

    /// Checks that every image's camera and every track's image and keypoint exist, naming
    /// `dir` (the model folder) and the offending ids.
    pub fn validate(&self, dir: &Path) -> Result<()> {
        for image in self.images.values() {
            if !self.cameras.contains_key(&image.camera_id) {
                return Err(Error::invalid(
                    dir,
                    format!(
                        "image {} ({}) refers to camera {}, which is not in the cameras file",
                        image.id, image.name, image.camera_id
                    ),
                ));
            }
            if let Some(p) = image
                .points2d
                .iter()
                .filter_map(|p| p.point3d_id)
                .find(|id| !self.points.contains_key(id))
            {
                return Err(Error::invalid(
                    dir,
                    format!(
                        "image {} ({}) observes point {}, which is not in the points3D file",
                        image.id, image.name, p
                    ),
                ));
            }
        }
        for point in self.points.values() {
            for &(image_id, idx) in &point.track {
                // Tracks may name images that were not registered (COLMAP drops those on write),
                // but a registered image must have the keypoint.
                if let Some(image) = self.images.get(&image_id) {
                    if idx as usize >= image.points2d.len() {
                        return Err(Error::invalid(
                            dir,
                            format!(
                                "point {} has keypoint {} of image {}, which has only {} keypoints",
                                point.id,
                                idx,
                                image_id,
                                image.points2d.len()
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }
}

/// Rotation matrix of the quaternion `(w, x, y, z)`, normalized first (COLMAP's `QuaternionToRotationMatrix`).
pub fn quaternion_to_rotation(q: [f64; 4]) -> Mat3 {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    unit_quaternion_to_rotation(q.map(|v| v / n))
}

/// Unit quaternion `(w, x, y, z)` with `w >= 0` of a rotation matrix (Shepperd's method: the
/// branch on the largest diagonal term keeps it accurate near 180 degrees).
pub fn rotation_to_quaternion(r: &Mat3) -> [f64; 4] {
    let trace = r[0][0] + r[1][1] + r[2][2];
    let q = if trace > r[0][0].max(r[1][1]).max(r[2][2]) {
        let s = 2.0 * (1.0 + trace).sqrt();
        [
            s / 4.0,
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
        ]
    } else if r[0][0] >= r[1][1] && r[0][0] >= r[2][2] {
        let s = 2.0 * (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt();
        [
            (r[2][1] - r[1][2]) / s,
            s / 4.0,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
        ]
    } else if r[1][1] >= r[2][2] {
        let s = 2.0 * (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt();
        [
            (r[0][2] - r[2][0]) / s,
            (r[0][1] + r[1][0]) / s,
            s / 4.0,
            (r[1][2] + r[2][1]) / s,
        ]
    } else {
        let s = 2.0 * (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt();
        [
            (r[1][0] - r[0][1]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            s / 4.0,
        ]
    };
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    q.map(|v| sign * v / n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternion_round_trip_covers_all_branches() {
        let qs = [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.7, 0.1, -0.5, 0.3],
            [0.05, 0.9, 0.3, -0.2],
        ];
        for q in qs {
            let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            let q = q.map(|v| v / n);
            let back = rotation_to_quaternion(&quaternion_to_rotation(q));
            let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
            for i in 0..4 {
                assert!((back[i] - sign * q[i]).abs() < 1e-12, "{q:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn distorted_models_are_refused_with_the_undistorter_hint() {
        let cam = ColmapCamera {
            id: 3,
            model: CameraModel::SimpleRadial,
            width: 640,
            height: 480,
            params: vec![500.0, 320.0, 240.0, 0.01],
        };
        let msg = cam.intrinsic().unwrap_err();
        assert!(
            msg.contains("SIMPLE_RADIAL") && msg.contains("colmap image_undistorter"),
            "{msg}"
        );
        let pinhole = ColmapCamera {
            model: CameraModel::SimplePinhole,
            params: vec![500.0, 320.0, 240.0],
            ..cam
        };
        assert_eq!(
            pinhole.intrinsic().unwrap(),
            [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]
        );
    }
}
