//! The benchmarks' own evaluations, computed as their official code computes them.
pub mod dtu;
