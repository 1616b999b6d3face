//! COLMAP interoperability.
//!
//! * [`SparseModel`] reads and writes COLMAP sparse models (text and binary, [`text`], [`binary`]);
//! * [`import_sparse`] turns a sparse model of undistorted (PINHOLE / SIMPLE_PINHOLE) images into
//!   the MVSNet "general" layout (`images/%08d.jpg`, `cams/%08d_cam.txt`, `pair.txt`), computing depth
//!   ranges and view selection as the official `colmap2mvsnet.py` does;
//! * [`export_workspace`] writes depth maps of an MVSNet-layout folder as a COLMAP dense workspace
//!   (`stereo/depth_maps/*.geometric.bin`, normal maps, sparse model, images) for `colmap
//! stereo_fusion`;
//! * [`align`] fits a similarity between two sets of camera centres (Umeyama), to compare an SfM
//!   reconstruction with ground truth.
pub mod align;
pub mod binary;
pub mod export;
pub mod import;
pub mod model;
pub mod text;

pub use export::{export_workspace, ExportOptions, ExportReport, MvsLayout};
pub use import::{import_sparse, ImportJob, ImportOptions, ImportReport};
pub use model::{
    CameraModel, ColmapCamera, ColmapImage, ModelFormat, Point2D, Point3D, SparseModel,
};
