//! From a filtered depth map to coloured, oriented points, and voxel down-sampling.

use image::RgbImage;
use ndarray::Zip;

use crate::camera::Camera;
use crate::io::ply::PointCloud;
use crate::io::Map;
use crate::linalg::{dot, mat_t_vec};

/// Back-projects every pixel of `depth` (`[height, width]`, 0 = no point) through `camera` (at the
/// depth map's resolution, pixel centres at +0.5). Colours come from `image` sampled at the same
/// relative position (nearest pixel; grey without an image). Normals are
/// [`crate::camera::surface_normals`] turned into the world frame.
pub fn back_project(camera: &Camera, depth: &Map, image: Option<&RgbImage>) -> PointCloud {
    let (h, w) = depth.dim();
    let n_points = depth.iter().filter(|&&d| d > 0.0).count();
    let mut points = Vec::with_capacity(n_points);
    let mut normals = Vec::with_capacity(n_points);
    let mut colors = Vec::with_capacity(n_points);
    let rotation = camera.rotation();
    let normals_cam = crate::camera::surface_normals(camera, depth);
    // The image column of each depth-map column and the row of each row: two integer
    // divisions per point otherwise.
    let lookup = image.map(|img| {
        let scale = |n: usize, size: u32| -> Vec<u32> {
            (0..n)
                .map(|i| (((i as u64 * size as u64) / n as u64) as u32).min(size - 1))
                .collect()
        };
        (img, scale(w, img.width()), scale(h, img.height()))
    });
    Zip::indexed(&normals_cam)
        .and(depth.view())
        .for_each(|(y, x), &normal, &d| {
            let Some(n) = normal else {
                return;
            };
            let d = d as f64;
            let p = camera.unproject(x as f64 + 0.5, y as f64 + 0.5, d);
            let n = mat_t_vec(&rotation, n); // camera to world: a direction turns with Rᵀ
            points.push([p[0] as f32, p[1] as f32, p[2] as f32]);
            normals.push([n[0] as f32, n[1] as f32, n[2] as f32]);
            colors.push(match &lookup {
                Some((img, ix, iy)) => img.get_pixel(ix[x], iy[y]).0,
                None => [128, 128, 128],
            });
        });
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
    let mut slots: rustc_hash::FxHashMap<[i64; 3], usize> = rustc_hash::FxHashMap::default();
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
        let depth = Map::from(ndarray::Array2::from_shape_fn((h, w), |(_, x)| {
            let a = (x as f64 + 0.5 - 16.0) / 50.0;
            (4.0 / (1.0 - 0.5 * a)) as f32
        }));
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
