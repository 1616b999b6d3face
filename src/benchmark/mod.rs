//! The benchmarks' own scores, computed as their official evaluation code computes them.
pub mod tnt;
