//! Surface materials: procedural solid textures (multi-octave value noise, warped stripes, checks,
//! marble, repetitive tiles and grilles, or a weak near-uniform field) mapped through a colour
//! palette with a fine noise overlay, or real photographs projected onto the surface; plus an
//! optional glossy (Blinn-Phong) highlight, the one view-dependent part of the shading.
//!
//! Textures are functions of the hit point and normal in the surface's own frame, so they need
//! no surface parametrisation and their albedo is the same from every view. Photographs are
//! projected triplanarly: along the dominant axis of the normal (exact on the flat faces of boxes
//! and of the room), blended over the axes on curved surfaces.
use std::path::Path;
use std::sync::Arc;

use rand::Rng;

use super::math::{hash64, hash_unit, uniform};
use crate::linalg::{dot, normalize, scale, Vec3};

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
    /// Square tiles (floor tiles, wallpaper cells) of near-uniform shade separated by grout lines
    /// `grout` (fraction of a cell) wide: strongly repetitive, weak inside a tile.
    Tiles { grout: f64 },
    /// Parallel bars of duty cycle `duty` across one in-plane axis (grilles, blinds): the
    /// repetitive pattern that has many equally good matches along the bars' normal.
    Grille { duty: f64 },
    /// A photograph, `freq` copies per scene unit, mirrored at its edges, turned by `angle`
    /// radians in the projection plane and shifted by `offset` (in photo widths).
    Photo {
        photo: Arc<Photo>,
        angle: f64,
        offset: [f64; 2],
        tint: Vec3,
    },
}

/// An RGB photograph in `[0, 1]`, row-major `[height * width]`.
#[derive(Clone, PartialEq)]
pub struct Photo {
    /// File name (for the summary and error messages).
    pub name: String,
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Pixels, top row first.
    pub pixels: Vec<[f32; 3]>,
}

impl std::fmt::Debug for Photo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Photo({} {}x{})", self.name, self.width, self.height)
    }
}

impl Photo {
    /// Reads a photograph (any format the `image` crate decodes; grey is replicated to RGB).
    /// Decoded by the `image` crate, not [`crate::io::image::read_rgb`] (libjpeg-turbo, as the
    /// network's inputs): the rendered training set of the shipped checkpoint was made with these
    /// pixels, and a texture needs no cv2 parity.
    pub fn read(path: &Path) -> crate::Result<Photo> {
        let img = image::ImageReader::open(path)
            .map_err(|e| crate::Error::io(path, e))?
            .with_guessed_format()
            .map_err(|e| crate::Error::io(path, e))?
            .decode()
            .map_err(|e| crate::Error::Msg(format!("{}: {e}", path.display())))?
            .to_rgb8();
        let (width, height) = (img.width() as usize, img.height() as usize);
        if width < 8 || height < 8 {
            return Err(crate::Error::Msg(format!(
                "{}: photo of {width}x{height} pixels is too small to texture with",
                path.display()
            )));
        }
        let pixels = img
            .pixels()
            .map(|p| {
                [
                    p[0] as f32 / 255.0,
                    p[1] as f32 / 255.0,
                    p[2] as f32 / 255.0,
                ]
            })
            .collect();
        Ok(Photo {
            name: path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            width,
            height,
            pixels,
        })
    }

    /// Every `.png`, `.jpg` and `.jpeg` of `dir`, in file-name order (so a seed always gives the
    /// same scene for the same folder).
    pub fn read_dir(dir: &Path) -> crate::Result<Vec<Arc<Photo>>> {
        let mut paths: Vec<_> = std::fs::read_dir(dir)
            .map_err(|e| crate::Error::io(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                    matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg")
                })
            })
            .collect();
        paths.sort();
        if paths.is_empty() {
            return Err(crate::Error::Msg(format!(
                "{}: no .png or .jpg photographs in the folder (scripts/fetch_photos.sh fills it)",
                dir.display()
            )));
        }
        paths.iter().map(|p| Photo::read(p).map(Arc::new)).collect()
    }

    /// Whether the photograph is grey (every 97th pixel has equal channels).
    pub fn is_grey(&self) -> bool {
        self.pixels
            .iter()
            .step_by(97)
            .all(|p| p[0] == p[1] && p[1] == p[2])
    }

    /// Bilinear sample at continuous pixel `(x, y)`, mirrored at the borders (period 2 x size).
    fn sample(&self, x: f64, y: f64) -> Vec3 {
        let mirror = |t: i64, n: usize| -> usize {
            let n = n as i64;
            let m = t.rem_euclid(2 * n);
            (if m < n { m } else { 2 * n - 1 - m }) as usize
        };
        let (fx, fy) = (x - 0.5, y - 0.5);
        let (x0, y0) = (fx.floor(), fy.floor());
        let (wx, wy) = (fx - x0, fy - y0);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let px = |xi: i64, yi: i64| {
            self.pixels[mirror(yi, self.height) * self.width + mirror(xi, self.width)]
        };
        let (a, b, c, d) = (
            px(x0, y0),
            px(x0 + 1, y0),
            px(x0, y0 + 1),
            px(x0 + 1, y0 + 1),
        );
        std::array::from_fn(|k| {
            let top = a[k] as f64 + (b[k] as f64 - a[k] as f64) * wx;
            let bot = c[k] as f64 + (d[k] as f64 - c[k] as f64) * wx;
            top + (bot - top) * wy
        })
    }
}

/// A glossy highlight: `strength * max(0, n.h)^exponent` of the key light's colour added to the
/// diffuse colour, `h` the half vector between the light and the viewer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gloss {
    /// Peak brightness of the highlight (0 = matte).
    pub strength: f64,
    /// Blinn-Phong exponent (larger = smaller, sharper highlight).
    pub exponent: f64,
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
    /// The view-dependent highlight, if the material is glossy.
    pub gloss: Option<Gloss>,
}

/// Value noise in `[0, 1]` on the integer lattice, quintic interpolation.
fn value_noise(seed: u64, p: Vec3) -> f64 {
    let fl = [p[0].floor(), p[1].floor(), p[2].floor()];
    let i = [fl[0] as i64, fl[1] as i64, fl[2] as i64];
    let f = [p[0] - fl[0], p[1] - fl[1], p[2] - fl[2]];
    let fade = |t: f64| t * t * t * (t * (t * 6.0 - 15.0) + 10.0);
    let w = [fade(f[0]), fade(f[1]), fade(f[2])];
    let corner = |dx: i64, dy: i64, dz: i64| {
        let h = ((i[0] + dx) as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93)
            ^ ((i[1] + dy) as u64).wrapping_mul(0x9E37_79B1_85EB_CA87)
            ^ ((i[2] + dz) as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
        hash_unit(hash64(seed ^ h))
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

/// The two in-plane axes of the projection along axis `k` (0, 1, 2).
#[inline]
fn plane_axes(k: usize) -> (usize, usize) {
    match k {
        0 => (1, 2),
        1 => (0, 2),
        _ => (0, 1),
    }
}

/// The axis along which the normal `n` points most.
#[inline]
fn dominant_axis(n: Vec3) -> usize {
    let a = [n[0].abs(), n[1].abs(), n[2].abs()];
    if a[0] >= a[1] && a[0] >= a[2] {
        0
    } else if a[1] >= a[2] {
        1
    } else {
        2
    }
}

impl Texture {
    /// The albedo at point `p` with unit normal `n`, both in the texture's frame.
    pub fn albedo(&self, p: Vec3, n: Vec3) -> Vec3 {
        let fine = |s: u64| fbm(self.seed ^ s, p, self.freq * 6.0, 3) - 0.5;
        let t = match &self.pattern {
            // A photograph is colour already: no palette, no detail overlay.
            Pattern::Photo {
                photo,
                angle,
                offset,
                tint,
            } => return self.photo_albedo(photo, *angle, *offset, *tint, p, n),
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
            Pattern::Tiles { grout } => {
                let (a, b) = plane_axes(dominant_axis(n));
                let (u, v) = (p[a] * self.freq + 0.31, p[b] * self.freq + 0.17);
                let (fu, fv) = (u - u.floor(), v - v.floor());
                let g = 0.5 * grout;
                if fu < g || fu > 1.0 - g || fv < g || fv > 1.0 - g {
                    0.0
                } else {
                    let cell = hash64(
                        self.seed
                            ^ hash64(
                                (u.floor() as i64 as u64)
                                    ^ (v.floor() as i64 as u64).rotate_left(29),
                            ),
                    );
                    0.75 + 0.06 * (hash_unit(cell) - 0.5)
                }
            }
            Pattern::Grille { duty } => {
                let (a, _) = plane_axes(dominant_axis(n));
                let u = p[a] * self.freq + 0.23;
                if u - u.floor() < *duty {
                    0.05
                } else {
                    0.9
                }
            }
        };
        let t = if self.detail > 0.0 {
            t + self.detail * fine(0x5EED)
        } else {
            t
        };
        self.palette_at(t)
    }

    /// Triplanar photo lookup: each projection axis weighted by `|n_k|^4` (axes under 1 % skipped;
    /// a flat axis-aligned face uses its own axis alone).
    fn photo_albedo(
        &self,
        photo: &Photo,
        angle: f64,
        offset: [f64; 2],
        tint: Vec3,
        p: Vec3,
        n: Vec3,
    ) -> Vec3 {
        let (s, c) = (libm::sin(angle), libm::cos(angle));
        let w4 = [n[0].powi(4), n[1].powi(4), n[2].powi(4)];
        let total: f64 = w4.iter().sum();
        let mut out = [0.0; 3];
        let mut used = 0.0;
        let size = photo.width as f64;
        for (k, &wk) in w4.iter().enumerate() {
            let w = if total > 0.0 { wk / total } else { 1.0 / 3.0 };
            if w < 0.01 {
                continue;
            }
            let (a, b) = plane_axes(k);
            let (u, v) = (p[a] * self.freq, p[b] * self.freq);
            let (ru, rv) = (c * u - s * v + offset[0], s * u + c * v + offset[1]);
            let rgb = photo.sample(ru * size, rv * size);
            for ch in 0..3 {
                out[ch] += w * rgb[ch];
            }
            used += w;
        }
        std::array::from_fn(|ch| (out[ch] / used * tint[ch]).clamp(0.0, 1.0))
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

    /// A random rich texture whose features span a few pixels at scene scale `unit` (1 for the
    /// objects, larger for the far room walls).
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
            gloss: None,
        }
    }

    /// A random repetitive material: tiles with grout lines or a grille of bars, a few cells per
    /// scene unit at scale `unit`.
    pub fn random_repetitive(rng: &mut impl Rng, unit: f64) -> Texture {
        let seed = rng.random();
        let palette = random_palette(rng, 2, 0.35);
        let (pattern, freq) = if rng.random_bool(0.5) {
            (
                Pattern::Tiles {
                    grout: uniform(rng, 0.05, 0.15),
                },
                uniform(rng, 2.0, 6.0),
            )
        } else {
            (
                Pattern::Grille {
                    duty: uniform(rng, 0.25, 0.6),
                },
                uniform(rng, 4.0, 12.0),
            )
        };
        Texture {
            pattern,
            freq: freq / unit,
            octaves: 1,
            detail: uniform(rng, 0.0, 0.08),
            palette,
            seed,
            gloss: None,
        }
    }

    /// A random photographic material: one of `photos`, one copy spanning 0.6-2.5 scene units at
    /// scale `unit`, turned, shifted, and tinted (grey photographs get a colour).
    pub fn random_photo(rng: &mut impl Rng, photos: &[Arc<Photo>], unit: f64) -> Texture {
        let photo = photos[rng.random_range(0..photos.len())].clone();
        let span = uniform(rng, 0.6, 2.5) * unit;
        let tint = if photo.is_grey() {
            [
                uniform(rng, 0.5, 1.0),
                uniform(rng, 0.5, 1.0),
                uniform(rng, 0.5, 1.0),
            ]
        } else {
            let g = uniform(rng, 0.85, 1.0);
            [
                g * uniform(rng, 0.9, 1.0),
                g * uniform(rng, 0.9, 1.0),
                g * uniform(rng, 0.9, 1.0),
            ]
        };
        Texture {
            pattern: Pattern::Photo {
                photo,
                angle: uniform(rng, 0.0, std::f64::consts::TAU),
                offset: [rng.random(), rng.random()],
                tint,
            },
            freq: 1.0 / span,
            octaves: 1,
            detail: 0.0,
            palette: vec![[0.5; 3]],
            seed: rng.random(),
            gloss: None,
        }
    }

    /// The same material darkened to `factor` of its albedo (dark regions: black plastic, shadowed
    /// corners), keeping its pattern.
    pub fn darkened(mut self, factor: f64) -> Texture {
        for c in &mut self.palette {
            *c = scale(*c, factor);
        }
        if let Pattern::Photo { tint, .. } = &mut self.pattern {
            *tint = scale(*tint, factor);
        }
        self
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
            gloss: None,
        }
    }
}

/// Which materials a scene draws from, and how often.
#[derive(Debug, Clone, Copy)]
pub struct MaterialMix<'a> {
    /// Photographs for photo textures (none: procedural only).
    pub photos: &'a [Arc<Photo>],
    /// Probability that a rich material is a photograph (when there are photos).
    pub photo_probability: f64,
    /// Probability that a rich material is repetitive (tiles, grilles).
    pub repetitive_probability: f64,
    /// Probability that an object's material is glossy.
    pub gloss_probability: f64,
    /// Probability that a material is dark (10-35 % of its albedo).
    pub dark_probability: f64,
}

impl MaterialMix<'_> {
    /// Procedural only, matte, nothing dark: the generator's first, plainest mix.
    pub const PLAIN: MaterialMix<'static> = MaterialMix {
        photos: &[],
        photo_probability: 0.0,
        repetitive_probability: 0.0,
        gloss_probability: 0.0,
        dark_probability: 0.0,
    };

    /// A rich (well matchable) material at scale `unit`: a photograph, a repetitive or a
    /// procedural pattern, then maybe darkened; glossy with `gloss_probability` when `glossy_ok`.
    pub fn rich(&self, rng: &mut impl Rng, unit: f64, glossy_ok: bool) -> Texture {
        let t = if !self.photos.is_empty() && rng.random_bool(self.photo_probability) {
            Texture::random_photo(rng, self.photos, unit)
        } else if rng.random_bool(self.repetitive_probability) {
            Texture::random_repetitive(rng, unit)
        } else {
            Texture::random_rich(rng, unit)
        };
        self.finish(rng, t, glossy_ok)
    }

    /// A weakly textured material at scale `unit`, maybe darkened or glossy.
    pub fn weak(&self, rng: &mut impl Rng, unit: f64, glossy_ok: bool) -> Texture {
        let t = Texture::random_weak(rng, unit);
        self.finish(rng, t, glossy_ok)
    }

    fn finish(&self, rng: &mut impl Rng, t: Texture, glossy_ok: bool) -> Texture {
        let t = if rng.random_bool(self.dark_probability) {
            let f = uniform(rng, 0.1, 0.35);
            t.darkened(f)
        } else {
            t
        };
        let gloss = (glossy_ok && rng.random_bool(self.gloss_probability)).then(|| Gloss {
            strength: uniform(rng, 0.25, 0.8),
            exponent: uniform(rng, 20.0, 200.0),
        });
        Texture { gloss, ..t }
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
                let c = t.albedo(p, [0.0, 0.0, 1.0]);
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

    fn test_photo() -> Arc<Photo> {
        // 4x3 pixels, each a distinct colour.
        let pixels = (0..12)
            .map(|i| [i as f32 / 12.0, 1.0 - i as f32 / 12.0, (i % 3) as f32 / 3.0])
            .collect();
        Arc::new(Photo {
            name: "t".into(),
            width: 4,
            height: 3,
            pixels,
        })
    }

    fn photo_texture(photo: Arc<Photo>, freq: f64) -> Texture {
        Texture {
            pattern: Pattern::Photo {
                photo,
                angle: 0.0,
                offset: [0.0, 0.0],
                tint: [1.0; 3],
            },
            freq,
            octaves: 1,
            detail: 0.0,
            palette: vec![[0.5; 3]],
            seed: 0,
            gloss: None,
        }
    }

    #[test]
    fn photo_pixel_centres_are_exact_and_mirrored() {
        let photo = test_photo();
        // freq 0.25: one photo width (4 pixels) per 4 units, so 1 unit = 1 pixel.
        let t = photo_texture(photo.clone(), 0.25);
        for y in 0..3 {
            for x in 0..4 {
                let want = photo.pixels[y * 4 + x];
                // A face with normal z projects (p0, p1); one with normal x projects (p1, p2).
                let a = t.albedo([x as f64 + 0.5, y as f64 + 0.5, 7.0], [0.0, 0.0, 1.0]);
                let b = t.albedo([-3.0, x as f64 + 0.5, y as f64 + 0.5], [-1.0, 0.0, 0.0]);
                for k in 0..3 {
                    assert!(
                        (a[k] - want[k] as f64).abs() < 1e-6,
                        "{x},{y}: {a:?} {want:?}"
                    );
                    assert!((b[k] - want[k] as f64).abs() < 1e-6);
                }
                // Mirrored repeat: pixel x at 8 - x - 1 (the first mirrored copy).
                let m = t.albedo(
                    [8.0 - (x as f64 + 0.5), y as f64 + 0.5, 0.0],
                    [0.0, 0.0, 1.0],
                );
                for k in 0..3 {
                    assert!((m[k] - want[k] as f64).abs() < 1e-6);
                }
            }
        }
        // Halfway between two pixel centres: their mean.
        let h = t.albedo([1.0, 0.5, 0.0], [0.0, 0.0, 1.0]);
        let (p0, p1) = (photo.pixels[0], photo.pixels[1]);
        assert!((h[0] - 0.5 * (p0[0] as f64 + p1[0] as f64)).abs() < 1e-6);
        // Tint and darkening scale the colour.
        let d = t
            .clone()
            .darkened(0.5)
            .albedo([0.5, 0.5, 0.0], [0.0, 0.0, 1.0]);
        assert!(
            (d[0] - 0.5 * p0[0] as f64).abs() < 1e-6 && (d[1] - 0.5 * p0[1] as f64).abs() < 1e-6
        );
    }

    #[test]
    fn repetitive_patterns_repeat_with_their_period() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut seen = [false; 2];
        for _ in 0..40 {
            let t = Texture::random_repetitive(&mut rng, 1.0);
            let period = 1.0 / t.freq;
            let is_tiles = matches!(t.pattern, Pattern::Tiles { .. });
            seen[usize::from(is_tiles)] = true;
            let n = [0.0, 0.0, 1.0];
            let mut values = Vec::new();
            for k in 0..400 {
                let p = [0.0137 * k as f64, 0.71 + 0.0291 * k as f64, 0.4];
                let a = t.albedo(p, n);
                // The in-plane period along x (tiles: also y); detail noise off for the check.
                let q = [p[0] + period, p[1], p[2]];
                let b = Texture {
                    detail: 0.0,
                    ..t.clone()
                }
                .albedo(q, n);
                let a0 = Texture {
                    detail: 0.0,
                    ..t.clone()
                }
                .albedo(p, n);
                // Tiles repeat in structure, each tile's shade jittered by up to 0.03 of the
                // palette span; bars repeat exactly.
                let tol = if is_tiles { 0.061 } else { 1e-9 };
                assert!(
                    (0..3).all(|c| (a0[c] - b[c]).abs() <= tol),
                    "{:?}",
                    t.pattern
                );
                values.push(luminance(a));
            }
            let spread = values.iter().cloned().fold(f64::MIN, f64::max)
                - values.iter().cloned().fold(f64::MAX, f64::min);
            assert!(spread > 0.05, "pattern without contrast: {:?}", t.pattern);
        }
        assert!(seen[0] && seen[1], "both tiles and grilles are drawn");
    }

    #[test]
    fn value_noise_continuous() {
        let a = value_noise(1, [0.999_999_9, 2.0, 3.0]);
        let b = value_noise(1, [1.000_000_1, 2.0, 3.0]);
        assert!((a - b).abs() < 1e-5);
    }
}
