//! Exact ray casting against the scene, Lambertian shading, and the rendering of one view:
//! antialiased colour from a jittered `n x n` grid of rays per pixel; depth, normal and point
//! surface from the single ray through the pixel centre.
use ndarray::{Array2, Zip};

use super::math::{hash_combine, hash_unit};
use super::scene::{Primitive, Scene, Shape};
use super::textures::Texture;
use crate::camera::Camera;
use crate::linalg::{add, dot, mat_t_vec, mat_vec, normalize, scale, sub, Vec3};

/// Pixel block size of the [`CameraCull`] tiles.
pub const CULL_TILE: usize = 16;

/// Rays start at camera centres, outside every solid; hits closer than this are ignored.
const T_MIN: f64 = 1e-9;

/// The first surface a ray meets.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the unit ray direction.
    pub t: f64,
    /// Unit world normal, pointing out of the solid (into the room for the room's faces).
    pub normal: Vec3,
    /// Which surface: primitive index, or `primitives.len() + face` for the room.
    pub surface: usize,
    /// The hit point in the surface's texture frame (local for primitives, world for the room).
    pub texture_point: Vec3,
}

/// Entry distance and local normal of a ray (local frame, unit `d`) into a shape, if it enters
/// within `(T_MIN, t_max)`. The origin is outside the solid.
fn enter_shape(shape: &Shape, o: Vec3, d: Vec3, t_max: f64) -> Option<(f64, Vec3)> {
    match *shape {
        Shape::Sphere { radius } => {
            let b = dot(o, d);
            let c = dot(o, o) - radius * radius;
            let disc = b * b - c;
            if disc < 0.0 {
                return None;
            }
            let t = -b - disc.sqrt();
            (t > T_MIN && t < t_max).then(|| (t, scale(add(o, scale(d, t)), 1.0 / radius)))
        }
        Shape::Box { half } => {
            let (mut t_near, mut t_far) = (f64::NEG_INFINITY, f64::INFINITY);
            let mut axis = 0;
            for i in 0..3 {
                if d[i] == 0.0 {
                    if o[i].abs() > half[i] {
                        return None;
                    }
                    continue;
                }
                let inv = 1.0 / d[i];
                let (mut t1, mut t2) = ((-half[i] - o[i]) * inv, (half[i] - o[i]) * inv);
                if t1 > t2 {
                    std::mem::swap(&mut t1, &mut t2);
                }
                if t1 > t_near {
                    t_near = t1;
                    axis = i;
                }
                t_far = t_far.min(t2);
            }
            if t_near > t_far || t_near <= T_MIN || t_near >= t_max {
                return None;
            }
            let mut n = [0.0; 3];
            n[axis] = if d[axis] > 0.0 { -1.0 } else { 1.0 };
            Some((t_near, n))
        }
        Shape::Cylinder {
            radius,
            half_height,
        } => {
            let mut best: Option<(f64, Vec3)> = None;
            let a = d[0] * d[0] + d[1] * d[1];
            if a > 0.0 {
                let b = o[0] * d[0] + o[1] * d[1];
                let c = o[0] * o[0] + o[1] * o[1] - radius * radius;
                let disc = b * b - a * c;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / a;
                    let z = o[2] + t * d[2];
                    if t > T_MIN && t < t_max && z.abs() <= half_height {
                        let x = o[0] + t * d[0];
                        let y = o[1] + t * d[1];
                        best = Some((t, [x / radius, y / radius, 0.0]));
                    }
                }
            }
            if d[2] != 0.0 && o[2].abs() > half_height {
                let cap = half_height.copysign(o[2]);
                let t = (cap - o[2]) / d[2];
                let x = o[0] + t * d[0];
                let y = o[1] + t * d[1];
                if t > T_MIN
                    && t < t_max
                    && x * x + y * y <= radius * radius
                    && best.is_none_or(|(tb, _)| t < tb)
                {
                    best = Some((t, [0.0, 0.0, 1f64.copysign(o[2])]));
                }
            }
            best
        }
    }
}

impl Primitive {
    /// Entry distance and world normal of a world ray (unit `d`) into this primitive, before `t_max`.
    #[inline]
    fn enter(&self, o: Vec3, d: Vec3, t_max: f64) -> Option<(f64, Vec3)> {
        // Bounding-sphere cull: skip if the ray's line misses the sphere or enters it after t_max.
        let oc = sub(self.center, o);
        let b = dot(oc, d);
        let r2 = self.bound_radius * self.bound_radius;
        let perp2 = dot(oc, oc) - b * b;
        if perp2 > r2 {
            return None;
        }
        let half_chord = (r2 - perp2).sqrt();
        if b + half_chord < 0.0 || b - half_chord > t_max {
            return None;
        }
        let ol = self.to_local(o);
        let dl = mat_vec(&self.rotation, d);
        enter_shape(&self.shape, ol, dl, t_max).map(|(t, n)| (t, mat_t_vec(&self.rotation, n)))
    }
}

impl Scene {
    /// Number of surfaces: the primitives, then the six faces of the room.
    pub fn surface_count(&self) -> usize {
        self.primitives.len() + 6
    }

    /// The first surface hit by the ray from `o` (inside the room) along unit `d`.
    pub fn intersect(&self, o: Vec3, d: Vec3) -> Option<Hit> {
        self.intersect_among(o, d, 0..self.primitives.len())
    }

    /// [`Scene::intersect`] testing only the primitives `ids` (in increasing order, so that ties
    /// resolve as with all of them), e.g. the candidates of a [`CameraCull`] tile.
    pub fn intersect_among(
        &self,
        o: Vec3,
        d: Vec3,
        ids: impl Iterator<Item = usize>,
    ) -> Option<Hit> {
        // The room is closed and `o` is inside, so the exit through its faces bounds every ray.
        let room = &self.room;
        let (mut t_room, mut face) = (f64::INFINITY, usize::MAX);
        for i in 0..3 {
            if d[i] != 0.0 {
                let wall = if d[i] > 0.0 { room.max[i] } else { room.min[i] };
                let t = (wall - o[i]) / d[i];
                if t < t_room {
                    t_room = t;
                    face = 2 * i + usize::from(d[i] > 0.0);
                }
            }
        }
        let mut best: Option<(f64, Vec3, usize)> = None;
        let mut t_max = t_room;
        for k in ids {
            if let Some((t, n)) = self.primitives[k].enter(o, d, t_max) {
                t_max = t;
                best = Some((t, n, k));
            }
        }
        if let Some((t, normal, k)) = best {
            let point = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
            return Some(Hit {
                t,
                normal,
                surface: k,
                texture_point: self.primitives[k].to_local(point),
            });
        }
        if face == usize::MAX || !t_room.is_finite() || t_room <= 0.0 {
            return None;
        }
        let axis = face / 2;
        let mut normal = [0.0; 3];
        normal[axis] = if face % 2 == 1 { -1.0 } else { 1.0 };
        let point = [
            o[0] + t_room * d[0],
            o[1] + t_room * d[1],
            o[2] + t_room * d[2],
        ];
        Some(Hit {
            t: t_room,
            normal,
            surface: self.primitives.len() + face,
            texture_point: point,
        })
    }

    /// Whether one of the primitives `ids` blocks the segment from `o` along unit `d` before
    /// `t_max`. The room is left out: it is convex, so it never blocks a segment between two
    /// points inside it.
    pub fn blocked_among(
        &self,
        o: Vec3,
        d: Vec3,
        t_max: f64,
        mut ids: impl Iterator<Item = usize>,
    ) -> bool {
        ids.any(|k| self.primitives[k].enter(o, d, t_max).is_some())
    }

    /// Whether the surface point `x` is seen unobstructed from `eye`, testing the primitives
    /// `ids` (all of them, or a [`CameraCull`] tile's candidates for the camera at `eye`). The
    /// tolerance (1e-7 of the distance) absorbs the rounding of the hit on `x`'s own surface.
    pub fn visible_among(&self, eye: Vec3, x: Vec3, ids: impl Iterator<Item = usize>) -> bool {
        let v = sub(x, eye);
        let dist = dot(v, v).sqrt();
        if dist <= 0.0 {
            return false;
        }
        !self.blocked_among(eye, scale(v, 1.0 / dist), dist * (1.0 - 1e-7), ids)
    }

    /// [`Scene::blocked_among`] over all primitives.
    pub fn blocked(&self, o: Vec3, d: Vec3, t_max: f64) -> bool {
        self.blocked_among(o, d, t_max, 0..self.primitives.len())
    }

    /// [`Scene::visible_among`] over all primitives.
    pub fn visible(&self, eye: Vec3, x: Vec3) -> bool {
        self.visible_among(eye, x, 0..self.primitives.len())
    }

    /// The material of surface `surface` and the texture-frame normal of world normal `n` on it.
    fn material(&self, surface: usize, n: Vec3) -> (&Texture, Vec3) {
        let n_prim = self.primitives.len();
        if surface < n_prim {
            let prim = &self.primitives[surface];
            (&prim.texture, mat_vec(&prim.rotation, n))
        } else {
            (&self.room.textures[surface - n_prim], n)
        }
    }

    /// The albedo of surface `surface` at world point `p` with world normal `normal`.
    pub fn albedo(&self, surface: usize, p: Vec3, normal: Vec3) -> Vec3 {
        let (tex, n) = self.material(surface, normal);
        let q = if surface < self.primitives.len() {
            self.primitives[surface].to_local(p)
        } else {
            p
        };
        tex.albedo(q, n)
    }

    /// The diffuse colour in `[0, 1]^3` of surface `surface` at world point `p` with unit normal
    /// `normal` facing the viewer (Lambertian, so the same from every view; no highlight).
    pub fn surface_color(&self, surface: usize, p: Vec3, normal: Vec3) -> Vec3 {
        scale(self.albedo(surface, p, normal), self.lighting.shade(normal))
    }

    /// The colour in `[0, 1]^3` of a hit seen along `d`: diffuse plus, on glossy materials, the
    /// key light's highlight (which moves with the viewer).
    pub fn radiance(&self, hit: &Hit, d: Vec3) -> Vec3 {
        let n = if dot(hit.normal, d) > 0.0 {
            scale(hit.normal, -1.0)
        } else {
            hit.normal
        };
        let (tex, n_local) = self.material(hit.surface, n);
        let diffuse = scale(
            tex.albedo(hit.texture_point, n_local),
            self.lighting.shade(n),
        );
        match tex.gloss {
            Some(g) => {
                let s = g.strength * self.lighting.highlight(n, d, g.exponent);
                [diffuse[0] + s, diffuse[1] + s, diffuse[2] + s]
            }
            None => diffuse,
        }
    }
}

/// The unit world direction of the ray through continuous pixel `(u, v)` and its z per unit
/// length (so z-depth = `t * z_per_t`).
#[inline]
pub fn pixel_ray(cam: &Camera, u: f64, v: f64) -> (Vec3, f64) {
    let k = &cam.intrinsic;
    let y = (v - k[1][2]) / k[1][1];
    let x = (u - k[0][2] - k[0][1] * y) / k[0][0];
    let len = (x * x + y * y + 1.0).sqrt();
    let r = cam.rotation();
    (normalize(mat_t_vec(&r, [x, y, 1.0])), 1.0 / len)
}

/// For one camera, the primitives that a ray through each `tile x tile` block of pixels can meet:
/// those whose bounding sphere's cone (seen from the camera centre) overlaps the block's cone of
/// rays. The test is conservative (a margin of 1e-6 rad), so casting among a tile's candidates
/// gives exactly the result of casting against every primitive, only faster.
#[derive(Debug, Clone)]
pub struct CameraCull {
    tile: usize,
    tiles_x: usize,
    tiles_y: usize,
    /// `[tiles_y * tiles_x]` ascending primitive indices.
    lists: Vec<Vec<u16>>,
}

impl CameraCull {
    /// Builds the tile lists of `cam` for a `width x height` image.
    pub fn new(scene: &Scene, cam: &Camera, width: usize, height: usize, tile: usize) -> Self {
        let tile = tile.max(1);
        let (tiles_x, tiles_y) = (width.div_ceil(tile).max(1), height.div_ceil(tile).max(1));
        let eye = cam.center();
        let angle = |a: Vec3, b: Vec3| libm::acos(dot(a, b).clamp(-1.0, 1.0));
        // Per primitive: unit direction from the eye and angular radius (None: the eye is inside
        // the bounding sphere, so every ray may meet it).
        let cones: Vec<Option<(Vec3, f64)>> = scene
            .primitives
            .iter()
            .map(|p| {
                let a = sub(p.center, eye);
                let dist = dot(a, a).sqrt();
                (dist > p.bound_radius * (1.0 + 1e-9) + 1e-12)
                    .then(|| (scale(a, 1.0 / dist), libm::asin(p.bound_radius / dist)))
            })
            .collect();
        let mut lists = Vec::with_capacity(tiles_x * tiles_y);
        for ty in 0..tiles_y {
            for tx in 0..tiles_x {
                let (x0, y0) = ((tx * tile) as f64, (ty * tile) as f64);
                let (x1, y1) = (
                    ((tx + 1) * tile).min(width) as f64,
                    ((ty + 1) * tile).min(height) as f64,
                );
                let axis = pixel_ray(cam, 0.5 * (x0 + x1), 0.5 * (y0 + y1)).0;
                let half = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)]
                    .iter()
                    .map(|&(u, v)| angle(axis, pixel_ray(cam, u, v).0))
                    .fold(0.0, f64::max);
                let list = cones
                    .iter()
                    .enumerate()
                    .filter(|(_, c)| match c {
                        None => true,
                        Some((dir, r)) => angle(axis, *dir) <= half + r + 1e-6,
                    })
                    .map(|(k, _)| k as u16)
                    .collect();
                lists.push(list);
            }
        }
        CameraCull {
            tile,
            tiles_x,
            tiles_y,
            lists,
        }
    }

    /// The candidates for rays through continuous pixel `(u, v)` (clamped to the image).
    #[inline]
    pub fn at(&self, u: f64, v: f64) -> impl Iterator<Item = usize> + '_ {
        let tx = ((u.max(0.0) as usize) / self.tile).min(self.tiles_x - 1);
        let ty = ((v.max(0.0) as usize) / self.tile).min(self.tiles_y - 1);
        self.lists[ty * self.tiles_x + tx]
            .iter()
            .map(|&k| k as usize)
    }
}

/// The surface id of a pixel whose centre ray hits nothing.
pub const NO_SURFACE: u16 = u16::MAX;

/// One rendered view, row-major `[height * width]`, top row first.
#[derive(Debug, Clone)]
pub struct ViewRender {
    /// `[H, W]` z-depth of the pixel-centre ray's hit; 0 where it hits nothing.
    pub depth: Array2<f64>,
    /// `[H, W]` world normal of the pixel-centre hit (out of the solid), zero where nothing is hit.
    pub normal: Array2<[f32; 3]>,
    /// `[H, W]` surface hit by the pixel-centre ray ([`NO_SURFACE`] where none).
    pub surface: Array2<u16>,
    /// `[H, W]` antialiased shaded colour in `[0, 1]`, before exposure and sensor noise.
    pub color: Array2<[f32; 3]>,
}

/// Renders a view: per pixel, one ray through the centre for depth, normal and surface, and
/// `ss x ss` rays on a jittered grid (jitter hashed from `jitter_seed` and the pixel, so it does not
/// depend on the thread schedule) whose mean is the colour. Pixels run in parallel.
pub fn render_view(
    scene: &Scene,
    cam: &Camera,
    width: usize,
    height: usize,
    ss: usize,
    jitter_seed: u64,
) -> ViewRender {
    let eye = cam.center();
    let ss = ss.max(1);
    let cull = CameraCull::new(scene, cam, width, height, CULL_TILE);
    let mut out = ViewRender {
        depth: Array2::zeros((height, width)),
        normal: Array2::from_elem((height, width), [0.0; 3]),
        surface: Array2::from_elem((height, width), NO_SURFACE),
        color: Array2::from_elem((height, width), [0.0; 3]),
    };
    Zip::indexed(&mut out.depth)
        .and(&mut out.normal)
        .and(&mut out.surface)
        .and(&mut out.color)
        .par_for_each(|(y, x), depth, normal, surface, color| {
            let (d, z_per_t) = pixel_ray(cam, x as f64 + 0.5, y as f64 + 0.5);
            let (uc, vc) = (x as f64 + 0.5, y as f64 + 0.5);
            if let Some(h) = scene.intersect_among(eye, d, cull.at(uc, vc)) {
                *depth = h.t * z_per_t;
                *normal = [h.normal[0] as f32, h.normal[1] as f32, h.normal[2] as f32];
                *surface = h.surface as u16;
            }
            let mut sum = [0.0; 3];
            for s in 0..ss * ss {
                let h = hash_combine(&[jitter_seed, x as u64, y as u64, s as u64]);
                let jx = hash_unit(h);
                let jy = hash_unit(h.rotate_left(32) ^ 0xA5A5_A5A5);
                let u = x as f64 + ((s % ss) as f64 + jx) / ss as f64;
                let v = y as f64 + ((s / ss) as f64 + jy) / ss as f64;
                let (d, _) = pixel_ray(cam, u, v);
                if let Some(hit) = scene.intersect_among(eye, d, cull.at(uc, vc)) {
                    let c = scene.radiance(&hit, d);
                    sum = [sum[0] + c[0], sum[1] + c[1], sum[2] + c[2]];
                }
            }
            let w = 1.0 / (ss * ss) as f64;
            *color = [
                (sum[0] * w) as f32,
                (sum[1] * w) as f32,
                (sum[2] * w) as f32,
            ];
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_scene(shape: Shape) -> Scene {
        use super::super::scene::{Lighting, Room};
        use super::super::textures::Pattern;
        let tex = Texture {
            pattern: Pattern::Weak,
            freq: 1.0,
            octaves: 1,
            detail: 0.0,
            palette: vec![[0.5; 3]],
            seed: 0,
            gloss: None,
        };
        let rot = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        Scene {
            room: Room {
                min: [-10.0, -10.0, 0.0],
                max: [10.0, 10.0, 10.0],
                textures: std::array::from_fn(|_| tex.clone()),
            },
            primitives: vec![Primitive::new(shape, [0.0, 0.0, 5.0], rot, tex, false)],
            lighting: Lighting {
                key: [0.0, 0.0, 1.0],
                fill: [1.0, 0.0, 0.0],
                ambient: 0.3,
                intensity: 1.0,
            },
        }
    }

    #[test]
    fn shapes_hit_at_known_distances() {
        let o = [-5.0, 0.0, 5.0];
        let d = [1.0, 0.0, 0.0];
        for (shape, t) in [
            (Shape::Sphere { radius: 1.0 }, 4.0),
            (
                Shape::Box {
                    half: [0.5, 2.0, 2.0],
                },
                4.5,
            ),
            (
                Shape::Cylinder {
                    radius: 0.25,
                    half_height: 1.0,
                },
                4.75,
            ),
        ] {
            let s = unit_scene(shape);
            let h = s.intersect(o, d).unwrap();
            assert!((h.t - t).abs() < 1e-12, "{shape:?}: {}", h.t);
            assert_eq!(h.surface, 0);
            assert!((h.normal[0] + 1.0).abs() < 1e-12, "{:?}", h.normal);
            assert!(s.blocked(o, d, 10.0));
            assert!(!s.blocked(o, d, t - 1e-6));
        }
        // A cylinder cap from above, and a miss that ends on the room's floor.
        let s = unit_scene(Shape::Cylinder {
            radius: 0.25,
            half_height: 1.0,
        });
        let h = s.intersect([0.1, 0.0, 9.0], [0.0, 0.0, -1.0]).unwrap();
        assert!((h.t - 3.0).abs() < 1e-12 && h.normal == [0.0, 0.0, 1.0]);
        let h = s.intersect([3.0, 0.0, 9.0], [0.0, 0.0, -1.0]).unwrap();
        assert!((h.t - 9.0).abs() < 1e-12 && h.surface == 1 + 4 && h.normal == [0.0, 0.0, 1.0]);
    }

    #[test]
    fn visibility_of_back_and_front() {
        let s = unit_scene(Shape::Sphere { radius: 1.0 });
        let eye = [-5.0, 0.0, 5.0];
        assert!(s.visible(eye, [-1.0, 0.0, 5.0]));
        assert!(!s.visible(eye, [1.0, 0.0, 5.0]));
        assert!(!s.visible(eye, [3.0, 0.0, 5.0]));
    }

    /// A glossy surface's colour depends on where it is seen from, peaking in the mirror
    /// direction of the key light; a matte one's does not.
    #[test]
    fn gloss_is_view_dependent_and_peaks_at_the_mirror_direction() {
        use super::super::textures::Gloss;
        let mut s = unit_scene(Shape::Sphere { radius: 1.0 });
        // The sphere's top point (normal +z) seen along two directions; the key light is +z,
        // so the mirror direction is straight down.
        let hit = || Hit {
            t: 1.0,
            normal: [0.0, 0.0, 1.0],
            surface: 0,
            texture_point: [0.0, 0.0, 1.0],
        };
        let down = [0.0, 0.0, -1.0];
        let slant = normalize([1.0, 0.0, -1.0]);
        let matte = (s.radiance(&hit(), down), s.radiance(&hit(), slant));
        assert_eq!(matte.0, matte.1);
        s.primitives[0].texture.gloss = Some(Gloss {
            strength: 0.5,
            exponent: 50.0,
        });
        let glossy = (s.radiance(&hit(), down), s.radiance(&hit(), slant));
        // Mirror direction: n.h = 1, the full strength is added.
        assert!((glossy.0[0] - matte.0[0] - 0.5).abs() < 1e-12);
        // 45 degrees off: n.h = cos(22.5 deg), 0.5 * cos^50 = 0.0097.
        let want = 0.5 * libm::pow(libm::cos(22.5f64.to_radians()), 50.0);
        assert!((glossy.1[0] - matte.1[0] - want).abs() < 1e-12);
        // The GT point colour stays the diffuse one.
        let diffuse = s.surface_color(0, [0.0, 0.0, 6.0], [0.0, 0.0, 1.0]);
        assert!((diffuse[0] - matte.0[0]).abs() < 1e-12);
    }

    #[test]
    fn culling_changes_nothing() {
        use crate::synth::{build_scene, SceneConfig};
        let cfg = SceneConfig {
            views: 4,
            width: 80,
            height: 60,
            ..SceneConfig::default()
        };
        for seed in 0..6 {
            let (scene, rig) = build_scene(&cfg, seed, &[]);
            for cam in &rig.cameras {
                let cull = CameraCull::new(&scene, cam, 80, 60, 16);
                let eye = cam.center();
                for k in 0..2000u64 {
                    let u = 80.0 * hash_unit(hash_combine(&[seed, k, 1]));
                    let v = 60.0 * hash_unit(hash_combine(&[seed, k, 2]));
                    let (d, _) = pixel_ray(cam, u, v);
                    let all = scene.intersect(eye, d);
                    assert_eq!(all, scene.intersect_among(eye, d, cull.at(u, v)));
                    if let Some(h) = all {
                        let p = add(eye, scale(d, h.t * 1.5));
                        let q = add(eye, scale(d, h.t * 0.999));
                        for x in [p, q] {
                            assert_eq!(
                                scene.visible(eye, x),
                                scene.visible_among(eye, x, cull.at(u, v))
                            );
                        }
                    }
                }
            }
        }
    }
}
