//! The scene: a closed, textured room (floor, four walls, ceiling) around a cluster of 3-10
//! primitives (boxes at random orientations, spheres, cylinders), some of them thin poles or planks
//! placed between the cameras and the cluster so that they occlude it from nearby views.
//!
//! World frame: z up, the floor is the plane z = 0, the cluster stands around the origin.
use rand::Rng;

use super::math::{random_rotation, rotation_z_then_x, uniform};
use super::textures::{MaterialMix, Texture};
use crate::linalg::{mat_vec, norm, normalize, sub, Mat3, Vec3};

/// The solid shape of a primitive, in its local frame (centred at the origin).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// An axis-aligned box with these half extents.
    Box { half: Vec3 },
    /// A sphere.
    Sphere { radius: f64 },
    /// A capped cylinder along the local z axis.
    Cylinder { radius: f64, half_height: f64 },
}

/// A placed, textured primitive.
#[derive(Debug, Clone, PartialEq)]
pub struct Primitive {
    /// The shape in the local frame.
    pub shape: Shape,
    /// World position of the local origin.
    pub center: Vec3,
    /// World to local rotation: `local = rotation (world - center)`.
    pub rotation: Mat3,
    /// Solid texture, evaluated at local coordinates.
    pub texture: Texture,
    /// Radius of a sphere around `center` that holds the shape (for ray culling).
    pub bound_radius: f64,
    /// Whether this is a thin occluder (pole or plank) placed near the cameras.
    pub thin: bool,
}

/// The room: an axis-aligned box seen from inside, one texture per face.
#[derive(Debug, Clone, PartialEq)]
pub struct Room {
    /// Lower corner (`z = 0` is the floor).
    pub min: Vec3,
    /// Upper corner.
    pub max: Vec3,
    /// Textures of the faces -x, +x, -y, +y, floor, ceiling (evaluated at world coordinates).
    pub textures: [Texture; 6],
}

/// Two directional lights and an ambient term (Lambertian shading plus the glossy materials'
/// highlights of the key light, no shadows).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Unit direction towards the key light.
    pub key: Vec3,
    /// Unit direction towards the fill light.
    pub fill: Vec3,
    /// Ambient fraction in `[0, 1)`.
    pub ambient: f64,
    /// Overall brightness: 1, or 0.25-0.55 in a dim scene.
    pub intensity: f64,
}

/// A whole scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// The enclosure.
    pub room: Room,
    /// The objects.
    pub primitives: Vec<Primitive>,
    /// The lights.
    pub lighting: Lighting,
}

impl Shape {
    /// Radius of the smallest origin-centred sphere that holds the shape.
    pub fn bound_radius(&self) -> f64 {
        match *self {
            Shape::Box { half } => norm(half),
            Shape::Sphere { radius } => radius,
            Shape::Cylinder {
                radius,
                half_height,
            } => (radius * radius + half_height * half_height).sqrt(),
        }
    }
}

impl Primitive {
    /// Builds a primitive and its culling radius.
    pub fn new(shape: Shape, center: Vec3, rotation: Mat3, texture: Texture, thin: bool) -> Self {
        Primitive {
            shape,
            center,
            rotation,
            texture,
            bound_radius: shape.bound_radius(),
            thin,
        }
    }

    /// World point to local coordinates.
    #[inline]
    pub fn to_local(&self, p: Vec3) -> Vec3 {
        mat_vec(&self.rotation, sub(p, self.center))
    }

    /// Signed distance from a world point to the surface (negative inside).
    pub fn signed_distance(&self, p: Vec3) -> f64 {
        let q = self.to_local(p);
        match self.shape {
            Shape::Sphere { radius } => norm(q) - radius,
            Shape::Box { half } => {
                let d = [
                    q[0].abs() - half[0],
                    q[1].abs() - half[1],
                    q[2].abs() - half[2],
                ];
                let outside = norm([d[0].max(0.0), d[1].max(0.0), d[2].max(0.0)]);
                outside + d[0].max(d[1]).max(d[2]).min(0.0)
            }
            Shape::Cylinder {
                radius,
                half_height,
            } => {
                let dr = (q[0] * q[0] + q[1] * q[1]).sqrt() - radius;
                let dz = q[2].abs() - half_height;
                let outside = (dr.max(0.0).powi(2) + dz.max(0.0).powi(2)).sqrt();
                outside + dr.max(dz).min(0.0)
            }
        }
    }
}

impl Room {
    /// A random room of half-width 4-6 and height 4-5.5 scene units, centred over the origin.
    /// One wall is weakly textured half of the time, the ceiling always; the floor may be glossy.
    pub fn random(rng: &mut impl Rng, mix: &MaterialMix) -> Room {
        let hx = uniform(rng, 4.0, 6.0);
        let hy = uniform(rng, 4.0, 6.0);
        let h = uniform(rng, 4.0, 5.5);
        let weak_wall = if rng.random_bool(0.5) {
            Some(rng.random_range(0..4))
        } else {
            None
        };
        let textures = std::array::from_fn(|face| match face {
            4 => mix.rich(rng, 1.5, true),
            5 => mix.weak(rng, 3.0, false),
            f if Some(f) == weak_wall => mix.weak(rng, 3.0, false),
            _ => mix.rich(rng, 2.5, false),
        });
        Room {
            min: [-hx, -hy, 0.0],
            max: [hx, hy, h],
            textures,
        }
    }

    /// Whether `p` is inside the room with at least `margin` to every face.
    pub fn contains(&self, p: Vec3, margin: f64) -> bool {
        (0..3).all(|i| p[i] > self.min[i] + margin && p[i] < self.max[i] - margin)
    }
}

impl Lighting {
    /// A key light from above (elevation 35-70 degrees), a weaker fill light from the other side;
    /// dim (intensity 0.25-0.55) with probability `dim_probability`.
    pub fn random(rng: &mut impl Rng, dim_probability: f64) -> Lighting {
        let dir = |az: f64, el: f64| {
            normalize([
                libm::cos(el) * libm::cos(az),
                libm::cos(el) * libm::sin(az),
                libm::sin(el),
            ])
        };
        let az = uniform(rng, 0.0, std::f64::consts::TAU);
        Lighting {
            key: dir(az, uniform(rng, 35f64.to_radians(), 70f64.to_radians())),
            fill: dir(
                az + std::f64::consts::PI + uniform(rng, -0.5, 0.5),
                uniform(rng, 10f64.to_radians(), 40f64.to_radians()),
            ),
            ambient: uniform(rng, 0.25, 0.4),
            intensity: if rng.random_bool(dim_probability.clamp(0.0, 1.0)) {
                uniform(rng, 0.25, 0.55)
            } else {
                1.0
            },
        }
    }

    /// The Lambertian shading factor in `[0, 1]` for a unit normal facing the viewer.
    #[inline]
    pub fn shade(&self, n: Vec3) -> f64 {
        let d = |l: Vec3| (n[0] * l[0] + n[1] * l[1] + n[2] * l[2]).max(0.0);
        self.intensity
            * (self.ambient + (1.0 - self.ambient) * (0.75 * d(self.key) + 0.25 * d(self.fill)))
    }

    /// The Blinn-Phong factor `max(0, n.h)^exponent` of the key light for a unit normal `n`
    /// facing the viewer and the unit view ray `d` (from the eye to the point).
    #[inline]
    pub fn highlight(&self, n: Vec3, d: Vec3, exponent: f64) -> f64 {
        let h = normalize(sub(self.key, d));
        let c = (n[0] * h[0] + n[1] * h[1] + n[2] * h[2]).max(0.0);
        if c <= 0.0 {
            0.0
        } else {
            self.intensity * libm::pow(c, exponent)
        }
    }
}

/// What the primitives are placed around: the camera centres and the point they look at.
pub struct Placement<'a> {
    /// World camera centres.
    pub centers: &'a [Vec3],
    /// The look-at point of each camera.
    pub targets: &'a [Vec3],
}

/// Places `count` primitives (3-10), of which up to two thin occluders with probability
/// `thin_probability`. Every primitive keeps a clearance from every camera centre (0.5 units for
/// the cluster, a quarter of the camera distance for the thin ones) and stays inside the room.
pub fn random_primitives(
    rng: &mut impl Rng,
    room: &Room,
    count: usize,
    thin_probability: f64,
    place: &Placement,
    mix: &MaterialMix,
) -> Vec<Primitive> {
    let mut out = Vec::with_capacity(count);
    let thin = if count >= 2 && rng.random_bool(thin_probability.clamp(0.0, 1.0)) {
        rng.random_range(1..=2usize).min(count - 1)
    } else {
        0
    };
    let clear =
        |p: &Primitive, min: f64| place.centers.iter().all(|&c| p.signed_distance(c) >= min);
    for _ in 0..thin {
        for _try in 0..40 {
            let (p, dist) = random_thin(rng, room, place, mix);
            if clear(&p, 0.25 * dist) && room.contains(p.center, 0.0) {
                out.push(p);
                break;
            }
        }
    }
    while out.len() < count {
        let p = random_cluster_member(rng, mix);
        if clear(&p, 0.5) {
            out.push(p);
        }
    }
    out
}

fn object_texture(rng: &mut impl Rng, mix: &MaterialMix) -> Texture {
    if rng.random_bool(0.15) {
        mix.weak(rng, 1.0, true)
    } else {
        mix.rich(rng, 1.0, true)
    }
}

/// A box, sphere or cylinder of the central cluster (within 1.1 units of the z axis).
fn random_cluster_member(rng: &mut impl Rng, mix: &MaterialMix) -> Primitive {
    let r = 1.1 * rng.random::<f64>().sqrt();
    let a = uniform(rng, 0.0, std::f64::consts::TAU);
    let (x, y) = (r * libm::cos(a), r * libm::sin(a));
    let tex = object_texture(rng, mix);
    let yaw = uniform(rng, 0.0, std::f64::consts::TAU);
    match rng.random_range(0..10) {
        0..=3 => {
            let half = [
                uniform(rng, 0.08, 0.45),
                uniform(rng, 0.08, 0.45),
                uniform(rng, 0.08, 0.45),
            ];
            if rng.random_bool(0.5) {
                // Resting on the floor, turned about the vertical.
                let rot = rotation_z_then_x(yaw, 0.0);
                Primitive::new(Shape::Box { half }, [x, y, half[2]], rot, tex, false)
            } else {
                // Any orientation, partly sunk into the floor or floating above it.
                let rot = random_rotation(rng);
                let b = norm(half);
                let z = b * uniform(rng, 0.3, 1.6);
                Primitive::new(Shape::Box { half }, [x, y, z], rot, tex, false)
            }
        }
        4..=6 => {
            let radius = uniform(rng, 0.12, 0.45);
            let z = if rng.random_bool(0.7) {
                radius
            } else {
                radius + uniform(rng, 0.1, 0.7)
            };
            Primitive::new(
                Shape::Sphere { radius },
                [x, y, z],
                random_rotation(rng),
                tex,
                false,
            )
        }
        _ => {
            let radius = uniform(rng, 0.06, 0.3);
            let half_height = uniform(rng, 0.15, 0.7);
            let shape = Shape::Cylinder {
                radius,
                half_height,
            };
            match rng.random_range(0..3) {
                0 | 1 => Primitive::new(
                    shape,
                    [x, y, half_height],
                    rotation_z_then_x(yaw, 0.0),
                    tex,
                    false,
                ),
                _ => {
                    // Lying on its side.
                    let rot = rotation_z_then_x(yaw, std::f64::consts::FRAC_PI_2);
                    Primitive::new(shape, [x, y, radius], rot, tex, false)
                }
            }
        }
    }
}

/// A pole or a plank between a random camera and its target, 30-55% of the way, offset sideways;
/// also returns that camera's distance to its target.
fn random_thin(
    rng: &mut impl Rng,
    room: &Room,
    place: &Placement,
    mix: &MaterialMix,
) -> (Primitive, f64) {
    let k = rng.random_range(0..place.centers.len());
    let (c, g) = (place.centers[k], place.targets[k]);
    let s = uniform(rng, 0.3, 0.55);
    let dir = sub(g, c);
    let side = normalize([-dir[1], dir[0], 0.0]);
    let off = uniform(rng, -0.12, 0.12) * norm(dir);
    let a = [
        c[0] + s * dir[0] + off * side[0],
        c[1] + s * dir[1] + off * side[1],
        c[2] + s * dir[2],
    ];
    let tex = object_texture(rng, mix);
    let prim = if rng.random_bool(0.6) {
        // A pole from the floor to above the camera, slightly tilted.
        let top = uniform(rng, c[2] + 0.5, room.max[2]).min(room.max[2]);
        let half_height = 0.5 * top;
        let radius = uniform(rng, 0.012, 0.035);
        let rot = rotation_z_then_x(
            uniform(rng, 0.0, std::f64::consts::TAU),
            uniform(rng, -0.15, 0.15),
        );
        Primitive::new(
            Shape::Cylinder {
                radius,
                half_height,
            },
            [a[0], a[1], half_height],
            rot,
            tex,
            true,
        )
    } else {
        // A plank: wide, tall and thin, turned and tilted.
        let half = [
            uniform(rng, 0.08, 0.25),
            uniform(rng, 0.008, 0.025),
            uniform(rng, 0.2, 0.6),
        ];
        let rot = rotation_z_then_x(
            uniform(rng, 0.0, std::f64::consts::TAU),
            uniform(rng, -0.5, 0.5),
        );
        Primitive::new(Shape::Box { half }, a, rot, tex, true)
    };
    (prim, norm(dir))
}
