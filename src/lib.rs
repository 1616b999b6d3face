//! # vismvsnet
//!
//! Vis-MVSNet ("Visibility-aware Multi-view Stereo Network", Zhang et al., BMVC 2020,
//! <https://arxiv.org/abs/2008.07928>) on tch-rs / libtorch, checkpoint-compatible with the official
//! PyTorch release.
//!
//! The pipeline in five lines:
//! 1. [`synth`] renders occlusion-heavy scenes with exact ground truth (or [`colmap`] imports your photos);
//! 2. [`data`] reads MVSNet-style layouts (BlendedMVS, DTU, Tanks and Temples, general) into batches;
//! 3. [`model`] estimates depth, per-source pair depth and uncertainty, coarse to fine, and [`training`] fits it;
//! 4. [`inference`] writes depth and probability maps per reference view;
//! 5. [`fusion`] filters and merges them into a point cloud and [`metrics`] scores depth maps and clouds
//!    ([`benchmark`]: the benchmarks' own evaluations, e.g. DTU's; [`evaluation`]: their config section).

pub mod benchmark;
pub mod camera;
pub mod checkpoint;
pub mod cli;
pub mod colmap;
pub mod config;
pub mod data;
pub mod error;
pub mod evaluation;
pub mod export;
pub mod fusion;
pub mod geometry;
pub mod inference;
pub mod io;
pub mod kernels;
pub mod linalg;
pub mod metrics;
pub mod model;
pub mod optim;
pub mod runtime;
pub mod synth;
pub mod traceable;
pub mod training;
pub mod viz;

pub use camera::{Camera, DepthRange};
pub use error::{Error, Result};
