//! The integration tests: one crate, so libtorch links once.
mod cli;
mod colmap;
mod common;
mod config;
mod data;
mod devices;
mod docs;
mod eval_dtu;
mod eval_tnt;
mod export;
mod fusion;
mod fusion_official;
mod gpu_check;
mod inference;
mod io;
mod mat;
mod metrics;
mod model;
mod parity;
mod pipeline;
mod synth;
mod training;

/// libtorch links and runs with nothing exported (build.rs sets the rpath).
#[test]
fn libtorch_runs() {
    let t = tch::Tensor::from_slice(&[1f32, 2., 3.]);
    assert_eq!(f64::try_from(t.sum(tch::Kind::Float)).unwrap(), 6.0);
}
