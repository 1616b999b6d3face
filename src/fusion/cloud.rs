//! From a filtered depth map to coloured, oriented points, and voxel down-sampling.
use std::collections::HashMap;

use image::RgbImage;

use crate::camera::{Camera, Vec3};
use crate::io::ply::PointCloud;
use crate::io::Map;

/// Neighbours whose depth differs by more than this share are taken to lie across a depth edge
/// and are not used for the normal.
const NORMAL_CONTINUITY: f64 = 0.05;

/// Back-projects every pixel of `depth` (`[height, width]`, 0 = no point) through `camera` (at the
/// depth map's resolution, pixel centres at +0.5). Colours come from `image` sampled at the same
/// relative position (nearest pixel; grey without an image). Normals come from the depth map's
/// local surface (central differences, one-sided at edges and holes) and face the camera; a
/// pixel without a usable neighbour gets the direction to the camera.
pub fn back_project(camera: &Camera, depth: &Map, image: Option<&RgbImage>) -> PointCloud {
    let (w, h) = (depth.width, depth.height);
    let center = camera.center();
    let n_points = depth.data.iter().filter(|&&d| d > 0.0).count();
    let mut points = Vec::with_capacity(n_points);
    let mut normals = Vec::with_capacity(n_points);
    let mut colors = Vec::with_capacity(n_points);
    // Every pixel's point once; the normals look at the neighbours.
    let grid: Vec<Option<(Vec3, f64)>> = (0..w * h)
        .map(|i| {
            let d = depth.data[i] as f64;
            let (x, y) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
            (d > 0.0).then(|| (camera.unproject(x, y, d), d))
        })
        .collect();
    let point_at = |x: usize, y: usize| grid[y * w + x];
    for y in 0..h {
        for x in 0..w {
            let Some((p, d)) = point_at(x, y) else {
                continue;
            };
            let near = |q: Option<(Vec3, f64)>| {
                q.filter(|(_, dq)| (dq - d).abs() < NORMAL_CONTINUITY * d)
                    .map(|(q, _)| q)
            };
            let left = if x > 0 {
                near(point_at(x - 1, y))
            } else {
                None
            };
            let right = if x + 1 < w {
                near(point_at(x + 1, y))
            } else {
                None
            };
            let up = if y > 0 {
                near(point_at(x, y - 1))
            } else {
                None
            };
            let down = if y + 1 < h {
                near(point_at(x, y + 1))
            } else {
                None
            };
            let to_cam = sub(center, p);
            let tangent = |a: Option<Vec3>, b: Option<Vec3>| match (a, b) {
                (Some(a), Some(b)) => Some(sub(b, a)),
                (Some(a), None) => Some(sub(p, a)),
                (None, Some(b)) => Some(sub(b, p)),
                (None, None) => None,
            };
            let mut n = match (tangent(left, right), tangent(up, down)) {
                (Some(tx), Some(ty)) => cross(tx, ty),
                _ => to_cam,
            };
            let len = dot(n, n).sqrt();
            if !(len > 0.0 && len.is_finite()) {
                n = to_cam;
            }
            let len = dot(n, n).sqrt().max(f64::MIN_POSITIVE);
            let sign = if dot(n, to_cam) < 0.0 { -1.0 } else { 1.0 };
            let n = [n[0] * sign / len, n[1] * sign / len, n[2] * sign / len];
            points.push([p[0] as f32, p[1] as f32, p[2] as f32]);
            normals.push([n[0] as f32, n[1] as f32, n[2] as f32]);
            colors.push(match image {
                Some(img) => {
                    let ix = ((x as u64 * img.width() as u64) / w as u64) as u32;
                    let iy = ((y as u64 * img.height() as u64) / h as u64) as u32;
                    img.get_pixel(ix.min(img.width() - 1), iy.min(img.height() - 1))
                        .0
                }
                None => [128, 128, 128],
            });
        }
    }
    PointCloud {
        points,
        normals: Some(normals),
        colors: Some(colors),
    }
}

/// Appends `more` to `cloud` (both with normals and colours, or the missing arrays stay missing).
pub fn append(cloud: &mut PointCloud, more: PointCloud) {
    cloud.points.extend(more.points);
    if let (Some(a), Some(b)) = (cloud.normals.as_mut(), more.normals) {
        a.extend(b);
    }
    if let (Some(a), Some(b)) = (cloud.colors.as_mut(), more.colors) {
        a.extend(b);
    }
}

/// Voxel down-sampling: one point per occupied cube `floor(p / size)`, the mean of its points
/// (normals averaged and re-normalized, colours averaged), in the order the voxels are first hit.
pub fn voxel_down_sample(cloud: &PointCloud, size: f64) -> PointCloud {
    struct Acc {
        p: [f64; 3],
        n: [f64; 3],
        c: [f64; 3],
        count: f64,
    }
    let mut slots: HashMap<[i64; 3], usize> = HashMap::new();
    let mut accs: Vec<Acc> = Vec::new();
    for (i, p) in cloud.points.iter().enumerate() {
        let key = p.map(|v| (v as f64 / size).floor() as i64);
        let slot = *slots.entry(key).or_insert_with(|| {
            accs.push(Acc {
                p: [0.0; 3],
                n: [0.0; 3],
                c: [0.0; 3],
                count: 0.0,
            });
            accs.len() - 1
        });
        let a = &mut accs[slot];
        for k in 0..3 {
            a.p[k] += p[k] as f64;
            if let Some(n) = &cloud.normals {
                a.n[k] += n[i][k] as f64;
            }
            if let Some(c) = &cloud.colors {
                a.c[k] += c[i][k] as f64;
            }
        }
        a.count += 1.0;
    }
    let points = accs
        .iter()
        .map(|a| a.p.map(|v| (v / a.count) as f32))
        .collect();
    let normals = cloud.normals.as_ref().map(|_| {
        accs.iter()
            .map(|a| {
                let len = dot(a.n, a.n).sqrt();
                if len > 0.0 {
                    a.n.map(|v| (v / len) as f32)
                } else {
                    [0.0; 3]
                }
            })
            .collect()
    });
    let colors = cloud.colors.as_ref().map(|_| {
        accs.iter()
            .map(|a| a.c.map(|v| (v / a.count).round().clamp(0.0, 255.0) as u8))
            .collect()
    });
    PointCloud {
        points,
        normals,
        colors,
    }
}

fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A plane tilted about the y axis: normals are its normal, facing the camera.
    #[test]
    fn plane_normals_face_the_camera() {
        let k = [[50.0, 0.0, 16.0], [0.0, 50.0, 12.0], [0.0, 0.0, 1.0]];
        let eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let cam = Camera::from_rt(eye, [0.0; 3], k);
        // Plane z = 4 + 0.5 x  ->  normal ∝ (0.5, 0, -1), towards the camera at the origin.
        let (w, h) = (32, 24);
        let mut depth = Map::filled(w, h, 0.0);
        for y in 0..h {
            for x in 0..w {
                let a = (x as f64 + 0.5 - 16.0) / 50.0;
                depth.data[y * w + x] = (4.0 / (1.0 - 0.5 * a)) as f32;
            }
        }
        let c = back_project(&cam, &depth, None);
        assert_eq!(c.points.len(), w * h);
        let want = [0.5 / 1.25f64.sqrt(), 0.0, -1.0 / 1.25f64.sqrt()];
        for (p, n) in c.points.iter().zip(c.normals.as_ref().unwrap()) {
            assert!((p[2] as f64 - 4.0 - 0.5 * p[0] as f64).abs() < 1e-4);
            for k in 0..3 {
                assert!((n[k] as f64 - want[k]).abs() < 1e-3, "{n:?}");
            }
        }
        // The streamed encoding is the PLY writer's, byte for byte.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.ply");
        crate::io::ply::write_ply(&path, &c).unwrap();
        let mut streamed = crate::io::ply::ply_header(c.points.len(), true, true).into_bytes();
        streamed.extend(crate::io::ply::ply_records(&c));
        assert_eq!(std::fs::read(&path).unwrap(), streamed);
        // Huge voxels: one per sign quadrant of (x, y) around the optical axis.
        let v = voxel_down_sample(&c, 1e6);
        assert_eq!(v.points.len(), 4);
        let n = v.normals.as_ref().unwrap();
        assert!((n[0][0] as f64 - want[0]).abs() < 1e-3);
    }
}
