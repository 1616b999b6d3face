//! MVS datasets as tensors: one [`MvsDataset`] whose folder layout is data ([`LayoutPaths`], with
//! presets for BlendedMVS, DTU, Tanks and Temples and colmap2mvsnet output), the official
//! preprocessing (the official `train.py` and data loaders), and a seeded, multi-threaded
//! [`Loader`].
//!
//! A sample is one reference view with its sources: images `[V+1, 3, H, W]` (BGR,
//! ImageNet-normalised, reference first), cameras `[V+1, 2, 4, 4]` in the official layout, GT depth
//! `[1, H, W]` and occlusion masks `[V, 1, H, W]` where the dataset has them. The loader stacks
//! them into a [`Batch`] with a leading `B`.
pub mod config;
pub mod dataset;
pub mod layout;
pub mod loader;
pub mod transform;

pub use config::{DatasetConfig, Mode, Resize, Size};
pub use dataset::{
    read_scene_list, sample_rng, Item, MvsDataset, Sample, SampleMeta, Scene, ViewFiles,
};
pub use layout::{Layout, LayoutPaths};
pub use loader::{Batch, Loader, Position, Skipped};
pub use transform::{Augmentation, Geometry, Window};
