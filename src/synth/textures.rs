//! Procedural solid textures: a scalar pattern (multi-octave value noise, warped stripes, checks,
//! marble, or a weak near-uniform field) mapped through a colour palette, plus a fine noise
//! overlay so that every rich texture can be matched at the pixel scale.
//!
//! Textures are functions of a 3D point (the hit point in the surface's own frame), so they need
//! no surface parametrisation and look the same from every view, as matching assumes.
use rand::Rng;

use super::math::{dot, hash64, hash_unit, normalize, uniform};
use crate::camera::Vec3;

/// The scalar pattern of a texture.
#[derive(Debug, Clone, PartialEq)]
pub enum Pattern {
    /// fBm value noise, contrast-stretched.
    Noise,
    /// Smooth periodic stripes across `dir`, displaced by `warp` times low-frequency noise.
    Stripes { dir: Vec3, warp: f64 },
    /// A 3D checkerboard with per-cell shade jitter.
    Checks,
    /// A low-contrast field: the weakly textured regions that stereo finds hard.
    Weak,
}

/// A solid texture: albedo in `[0, 1]^3` as a function of a 3D point.
#[derive(Debug, Clone, PartialEq)]
pub struct Texture {
    /// The pattern.
    pub pattern: Pattern,
    /// Base spatial frequency (cycles per scene unit).
    pub freq: f64,
    /// Octaves of the noise parts.
    pub octaves: u32,
    /// Amplitude of the fine-noise overlay on the palette position.
    pub detail: f64,
    /// Colour stops, evenly spaced on `[0, 1]`.
    pub palette: Vec<Vec3>,
    /// Lattice seed of the noise.
    pub seed: u64,
}

/// Value noise in `[0, 1]` on the integer lattice, quintic interpolation.
fn value_noise(seed: u64, p: Vec3) -> f64 {
    let fl = [p[0].floor(), p[1].floor(), p[2].floor()];
    let i = [fl[0] as i64, fl[1] as i64, fl[2] as i64];
    let f = [p[0] - fl[0], p[1] - fl[1], p[2] - fl[2]];
    let fade = |t: f64| t * t * t * (t * (t * 6.0 - 15.0) + 10.0);
    let w = [fade(f[0]), fade(f[1]), fade(f[2])];
    let corner = |dx: i64, dy: i64, dz: i64| {
        let h = (i[0] + dx) as u64
            ^ ((i[1] + dy) as u64).wrapping_mul(0x9E37_79B1_85EB_CA87)
            ^ ((i[2] + dz) as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
        hash_unit(hash64(seed ^ hash64(h)))
    };
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let x00 = lerp(corner(0, 0, 0), corner(1, 0, 0), w[0]);
    let x10 = lerp(corner(0, 1, 0), corner(1, 1, 0), w[0]);
    let x01 = lerp(corner(0, 0, 1), corner(1, 0, 1), w[0]);
    let x11 = lerp(corner(0, 1, 1), corner(1, 1, 1), w[0]);
    lerp(lerp(x00, x10, w[1]), lerp(x01, x11, w[1]), w[2])
}

/// Fractional Brownian motion: `octaves` of value noise, frequency x2 and amplitude x0.5 each,
/// normalised to `[0, 1]`.
fn fbm(seed: u64, p: Vec3, freq: f64, octaves: u32) -> f64 {
    let (mut sum, mut amp, mut total, mut f) = (0.0, 1.0, 0.0, freq);
    for k in 0..octaves.max(1) {
        // A fixed shift per octave keeps the lattices of the octaves from lining up.
        let s = 17.31 * k as f64;
        sum += amp
            * value_noise(
                seed.wrapping_add(k as u64),
                [p[0] * f + s, p[1] * f - s, p[2] * f + 0.5 * s],
            );
        total += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / total
}

impl Texture {
    /// The albedo at point `p`.
    pub fn albedo(&self, p: Vec3) -> Vec3 {
        let fine = |s: u64| fbm(self.seed ^ s, p, self.freq * 6.0, 3) - 0.5;
        let t = match &self.pattern {
            Pattern::Noise => 0.5 + 2.2 * (fbm(self.seed, p, self.freq, self.octaves) - 0.5),
            Pattern::Stripes { dir, warp } => {
                let x = self.freq * dot(p, *dir) + warp * fbm(self.seed, p, self.freq * 0.5, 2);
                let s = x - x.floor();
                let tri = 1.0 - (2.0 * s - 1.0).abs();
                tri * tri * (3.0 - 2.0 * tri)
            }
            Pattern::Checks => {
                // The offset keeps the cell boundaries off axis-aligned faces such as the floor.
                let q = [
                    p[0] * self.freq + 0.37,
                    p[1] * self.freq + 0.61,
                    p[2] * self.freq + 0.23,
                ];
                let c = [
                    q[0].floor() as i64,
                    q[1].floor() as i64,
                    q[2].floor() as i64,
                ];
                let parity = (c[0] + c[1] + c[2]).rem_euclid(2);
                let cell = hash64(
                    self.seed
                        ^ hash64(
                            (c[0] as u64)
                                ^ (c[1] as u64).rotate_left(21)
                                ^ (c[2] as u64).rotate_left(42),
                        ),
                );
                let jitter = 0.2 * (hash_unit(cell) - 0.5);
                (if parity == 0 { 0.2 } else { 0.8 }) + jitter
            }
            Pattern::Weak => 0.5 + 0.08 * (fbm(self.seed, p, self.freq, 2) - 0.5),
        };
        let t = if self.detail > 0.0 {
            t + self.detail * fine(0x5EED)
        } else {
            t
        };
        self.palette_at(t)
    }

    fn palette_at(&self, t: f64) -> Vec3 {
        let n = self.palette.len();
        if n == 1 {
            return self.palette[0];
        }
        let x = t.clamp(0.0, 1.0) * (n - 1) as f64;
        let i = (x.floor() as usize).min(n - 2);
        let w = x - i as f64;
        let (a, b) = (self.palette[i], self.palette[i + 1]);
        [
            a[0] + (b[0] - a[0]) * w,
            a[1] + (b[1] - a[1]) * w,
            a[2] + (b[2] - a[2]) * w,
        ]
    }

    /// A random rich texture whose features span a few pixels at scene scale `unit`
    /// (1 for the objects, larger for the far room walls).
    pub fn random_rich(rng: &mut impl Rng, unit: f64) -> Texture {
        let kind = rng.random_range(0..10);
        let seed = rng.random();
        let stops = rng.random_range(2..=4);
        let palette = random_palette(rng, stops, 0.4);
        let detail = uniform(rng, 0.15, 0.3);
        let (pattern, freq) = match kind {
            0..=3 => (Pattern::Noise, uniform(rng, 2.0, 6.0)),
            4..=5 => (
                Pattern::Stripes {
                    dir: random_direction(rng),
                    warp: uniform(rng, 0.0, 0.6),
                },
                uniform(rng, 3.0, 9.0),
            ),
            6..=7 => (
                // Marble: stripes bent strongly by the noise.
                Pattern::Stripes {
                    dir: random_direction(rng),
                    warp: uniform(rng, 1.5, 3.0),
                },
                uniform(rng, 1.5, 4.0),
            ),
            _ => (Pattern::Checks, uniform(rng, 2.0, 6.0)),
        };
        Texture {
            pattern,
            freq: freq / unit,
            octaves: rng.random_range(4..=5),
            detail,
            palette,
            seed,
        }
    }

    /// A random weakly textured material: near-uniform colour with faint low-frequency shading.
    pub fn random_weak(rng: &mut impl Rng, unit: f64) -> Texture {
        let base = [
            uniform(rng, 0.2, 0.85),
            uniform(rng, 0.2, 0.85),
            uniform(rng, 0.2, 0.85),
        ];
        let other = [
            (base[0] + uniform(rng, -0.15, 0.15)).clamp(0.0, 1.0),
            (base[1] + uniform(rng, -0.15, 0.15)).clamp(0.0, 1.0),
            (base[2] + uniform(rng, -0.15, 0.15)).clamp(0.0, 1.0),
        ];
        Texture {
            pattern: Pattern::Weak,
            freq: uniform(rng, 0.5, 1.5) / unit,
            octaves: 2,
            detail: 0.0,
            palette: vec![other, base, other],
            seed: rng.random(),
        }
    }
}

fn luminance(c: Vec3) -> f64 {
    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
}

/// `n` colour stops whose luminances span at least `min_spread` (so the texture has contrast).
fn random_palette(rng: &mut impl Rng, n: usize, min_spread: f64) -> Vec<Vec3> {
    let mut best: Vec<Vec3> = Vec::new();
    let mut best_spread = -1.0;
    for _ in 0..16 {
        let p: Vec<Vec3> = (0..n)
            .map(|_| {
                [
                    uniform(rng, 0.03, 0.97),
                    uniform(rng, 0.03, 0.97),
                    uniform(rng, 0.03, 0.97),
                ]
            })
            .collect();
        let l: Vec<f64> = p.iter().map(|&c| luminance(c)).collect();
        let spread =
            l.iter().cloned().fold(f64::MIN, f64::max) - l.iter().cloned().fold(f64::MAX, f64::min);
        if spread > best_spread {
            best_spread = spread;
            best = p;
        }
        if spread >= min_spread {
            break;
        }
    }
    best
}

fn random_direction(rng: &mut impl Rng) -> Vec3 {
    loop {
        let v = [
            uniform(rng, -1.0, 1.0),
            uniform(rng, -1.0, 1.0),
            uniform(rng, -1.0, 1.0),
        ];
        let n2 = dot(v, v);
        if n2 > 1e-4 && n2 <= 1.0 {
            return normalize(v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn albedo_in_range_and_varied() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..20 {
            let t = Texture::random_rich(&mut rng, 1.0);
            let mut lum = Vec::new();
            for k in 0..200 {
                let p = [k as f64 * 0.013, (k % 7) as f64 * 0.05, 0.3];
                let c = t.albedo(p);
                assert!(c.iter().all(|v| (0.0..=1.0).contains(v)), "{c:?}");
                lum.push(luminance(c));
            }
            let spread = lum.iter().cloned().fold(f64::MIN, f64::max)
                - lum.iter().cloned().fold(f64::MAX, f64::min);
            assert!(
                spread > 0.05,
                "rich texture too flat: {spread} {:?}",
                t.pattern
            );
        }
    }

    #[test]
    fn value_noise_continuous() {
        let a = value_noise(1, [0.999_999_9, 2.0, 3.0]);
        let b = value_noise(1, [1.000_000_1, 2.0, 3.0]);
        assert!((a - b).abs() < 1e-5);
    }
}
