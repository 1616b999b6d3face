//! Portable randomness for the generator (the vector helpers are in [`crate::linalg`]).
//!
//! Transcendental functions go through the `libm` crate (a pure-Rust libm), not the platform's,
//! so a seed gives the same bytes on every machine; `+ - * / sqrt floor` are exact IEEE ops.
use rand::Rng;

use crate::linalg::{mat_mul, unit_quaternion_to_rotation, Mat3};

/// A uniform random rotation (Shoemake's quaternion method), as a row-major matrix.
pub fn random_rotation(rng: &mut impl Rng) -> Mat3 {
    let u1: f64 = rng.random();
    let u2: f64 = rng.random();
    let u3: f64 = rng.random();
    let tau = std::f64::consts::TAU;
    let a = (1.0 - u1).sqrt();
    let b = u1.sqrt();
    let (x, y) = (a * libm::sin(tau * u2), a * libm::cos(tau * u2));
    let (z, w) = (b * libm::sin(tau * u3), b * libm::cos(tau * u3));
    unit_quaternion_to_rotation([w, x, y, z])
}

/// Rotation about the world z axis by `angle` radians, then about x by `tilt`.
pub fn rotation_z_then_x(angle: f64, tilt: f64) -> Mat3 {
    let (s, c) = (libm::sin(angle), libm::cos(angle));
    let (st, ct) = (libm::sin(tilt), libm::cos(tilt));
    let rz = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
    let rx = [[1.0, 0.0, 0.0], [0.0, ct, -st], [0.0, st, ct]];
    mat_mul(&rx, &rz)
}

/// Uniform in `[lo, hi)`.
#[inline]
pub fn uniform(rng: &mut impl Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

/// A standard normal sample (Box-Muller with portable `log`/`cos`).
pub fn normal(rng: &mut impl Rng) -> f64 {
    // 1 - u lies in (0, 1], so the log is finite.
    let u1 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * libm::log(u1)).sqrt() * libm::cos(std::f64::consts::TAU * u2)
}

/// A 64-bit integer hash (splitmix64's finaliser): the generator's stateless randomness for
/// per-pixel jitter and texture lattices, identical on every machine and thread schedule.
#[inline]
pub fn hash64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// Hashes several integers into one.
#[inline]
pub fn hash_combine(parts: &[u64]) -> u64 {
    parts
        .iter()
        .fold(0x1234_5678_9ABC_DEF0, |h, &p| hash64(h ^ p))
}

/// A hash mapped to `[0, 1)` (53 random bits).
#[inline]
pub fn hash_unit(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}
