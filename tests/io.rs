//! File formats: round trips for every reader/writer and one test per malformed-input error,
//! each checking that the message names the file and the problem.
use std::path::{Path, PathBuf};

use vismvsnet::io::{
    self, cam, colmap, pair, pfm, ply, ColmapArray, Map, PairEntry, PairList, Pfm, PointCloud,
};
use vismvsnet::{Camera, DepthRange};

use crate::common::tmpdir;

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// Asserts `r` is an error whose message names `path` and contains every word of `needles`.
fn assert_err<T: std::fmt::Debug>(r: vismvsnet::Result<T>, path: &Path, needles: &[&str]) {
    let e = r.expect_err("expected an error");
    let msg = e.to_string();
    assert!(
        msg.contains(&path.display().to_string()),
        "{msg:?} does not name {}",
        path.display()
    );
    for n in needles {
        assert!(msg.contains(n), "{msg:?} does not contain {n:?}");
    }
}

// ---------------------------------------------------------------- PFM

fn sample_pfm(width: usize, height: usize, channels: usize) -> Pfm {
    let data = (0..width * height * channels)
        .map(|i| i as f32 * 0.25 - 3.0)
        .collect();
    Pfm {
        width,
        height,
        channels,
        data,
    }
}

#[test]
fn pfm_round_trip_one_and_three_channels() {
    let dir = tmpdir();
    for channels in [1, 3] {
        let p = dir.path().join(format!("c{channels}.pfm"));
        let mut img = sample_pfm(5, 3, channels);
        img.data[4] = f32::NAN;
        img.data[7] = f32::INFINITY;
        pfm::write_pfm(&p, &img).unwrap();
        let back = pfm::read_pfm(&p).unwrap();
        assert_eq!((back.width, back.height, back.channels), (5, 3, channels));
        assert_eq!(pfm::count_non_finite(&back.data), 2);
        for (a, b) in img.data.iter().zip(&back.data) {
            assert!(a.to_bits() == b.to_bits(), "{a} != {b}");
        }
    }
    // The file is little-endian with scale -1 and the bottom row first.
    let bytes = std::fs::read(dir.path().join("c1.pfm")).unwrap();
    assert!(bytes.starts_with(b"Pf\n5 3\n-1\n"));
    let first = f32::from_le_bytes(bytes[10..14].try_into().unwrap());
    assert_eq!(first, sample_pfm(5, 3, 1).data[2 * 5]);
}

#[test]
fn pfm_map_round_trip_and_three_channels_rejected() {
    let dir = tmpdir();
    let p = dir.path().join("d.pfm");
    let map = Map::from_vec(4, 2, vec![1., 2., 3., 4., 5., 6., 7., 8.]);
    pfm::write_pfm_map(&p, &map).unwrap();
    assert_eq!(pfm::read_pfm_map(&p).unwrap(), map);
    let p3 = dir.path().join("rgb.pfm");
    pfm::write_pfm(&p3, &sample_pfm(2, 2, 3)).unwrap();
    assert_err(pfm::read_pfm_map(&p3), &p3, &["1-channel", "3 channels"]);
}

/// A big-endian 3-channel PFM as `numpy` writers make it: `'PF\n'`, `'%d %d\n'`, a positive
/// scale, then `np.flipud(img).astype('>f4').tobytes()`.
#[test]
fn pfm_big_endian_numpy_style() {
    let dir = tmpdir();
    let (w, h) = (3usize, 2usize);
    let img: Vec<f32> = (0..w * h * 3).map(|i| i as f32 + 0.5).collect(); // HWC top row first
    let mut bytes = format!("PF\n{w} {h}\n1.000000\n").into_bytes();
    for y in (0..h).rev() {
        for v in &img[y * w * 3..(y + 1) * w * 3] {
            bytes.extend_from_slice(&v.to_be_bytes());
        }
    }
    let p = write(dir.path(), "numpy_be.pfm", &bytes);
    let back = pfm::read_pfm(&p).unwrap();
    assert_eq!((back.width, back.height, back.channels), (w, h, 3));
    assert_eq!(back.data, img);
}

#[test]
fn pfm_header_whitespace_variants() {
    let dir = tmpdir();
    let data: Vec<u8> = [1f32, 2., 3., 4.]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    // 2x2: file rows bottom first -> image [[3,4],[1,2]].
    for (i, header) in [
        "Pf\n2 2\n-1\n",
        "Pf\r\n2 2\r\n-1.0\r\n",
        "Pf\n2   2\n-1\n",
        "Pf\n2\n2\n-1\n",
        "Pf 2 2 -1\n",
    ]
    .iter()
    .enumerate()
    {
        let mut bytes = header.as_bytes().to_vec();
        bytes.extend_from_slice(&data);
        let p = write(dir.path(), &format!("v{i}.pfm"), &bytes);
        let m = pfm::read_pfm_map(&p).unwrap_or_else(|e| panic!("{header:?}: {e}"));
        assert_eq!(m.as_slice(), [3., 4., 1., 2.], "{header:?}");
    }
}

#[test]
fn pfm_truncated_names_byte_offset() {
    let dir = tmpdir();
    let mut bytes = b"Pf\n4 4\n-1\n".to_vec();
    bytes.extend_from_slice(&[0u8; 60]); // 64 needed
    let p = write(dir.path(), "short.pfm", &bytes);
    assert_err(
        pfm::read_pfm(&p),
        &p,
        &["at byte 70", "truncated", "64 bytes"],
    );
}

#[test]
fn pfm_wrong_magic() {
    let dir = tmpdir();
    let p = write(dir.path(), "magic.pfm", b"P6\n2 2\n255\n0000");
    assert_err(pfm::read_pfm(&p), &p, &["at byte 0", "magic"]);
}

#[test]
fn pfm_non_numeric_size() {
    let dir = tmpdir();
    let p = write(dir.path(), "size.pfm", b"Pf\nabc 2\n-1\n00000000");
    assert_err(pfm::read_pfm(&p), &p, &["at byte 3", "width", "\"abc\""]);
}

#[test]
fn pfm_size_larger_than_data() {
    let dir = tmpdir();
    let mut bytes = b"Pf\n1000 1000\n-1\n".to_vec();
    bytes.extend_from_slice(&[0u8; 16]);
    let p = write(dir.path(), "big.pfm", &bytes);
    assert_err(
        pfm::read_pfm(&p),
        &p,
        &["truncated", "1000x1000x1", "4000000 bytes"],
    );
}

// ---------------------------------------------------------------- cam

fn sample_cam() -> Camera {
    let (c, s) = (0.3f64.cos(), 0.3f64.sin());
    Camera::from_rt(
        [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
        [0.1, -0.25, 3.5],
        [
            [361.54125, 0.0, 82.900625],
            [0.0, 360.3975, 66.383875],
            [0.0, 0.0, 1.0],
        ],
    )
}

#[test]
fn cam_round_trip_with_two_three_four_depth_numbers() {
    let dir = tmpdir();
    let cam = sample_cam();
    for depth in [
        DepthRange {
            start: 425.0,
            interval: 2.5,
            num: None,
            max: None,
        },
        DepthRange {
            start: 425.0,
            interval: 2.5,
            num: Some(192.0),
            max: None,
        },
        DepthRange::new(425.0, 2.5, 192.0, 902.5),
        DepthRange::new(0.1234567890123, 1e-3, 100.5, 7.0 / 3.0),
    ] {
        let p = dir.path().join("cam.txt");
        cam::write_cam(&p, &cam, &depth).unwrap();
        let (c2, d2) = cam::read_cam(&p).unwrap();
        assert_eq!(c2, cam);
        assert_eq!(d2, depth);
    }
}

#[test]
fn cam_reads_official_layout() {
    // As io_utils.write_cam writes it (blank lines, no trailing newline), with extra spaces.
    let text = "extrinsic\n1.0 0.0 0.0 0.5\n0.0 1.0 0.0 0.0\n0.0 0.0 1.0 0.0\n0.0 0.0 0.0 1.0\n\n\
                intrinsic\n2892.33  0 823.205\n0 2883.17 619.07\n0 0 1\n\n425.0 2.5 192 902.5";
    let dir = tmpdir();
    let p = write(dir.path(), "00000000_cam.txt", text.as_bytes());
    let (c, d) = cam::read_cam(&p).unwrap();
    assert_eq!(c.extrinsic[0][3], 0.5);
    assert_eq!(c.intrinsic[1][2], 619.07);
    assert_eq!(d, DepthRange::new(425.0, 2.5, 192.0, 902.5));
}

#[test]
fn cam_wrong_token_counts() {
    let dir = tmpdir();
    let full = cam::cam_to_string(&sample_cam(), &DepthRange::new(1.0, 0.1, 10.0, 2.0));
    let tokens: Vec<&str> = full.split_whitespace().collect();
    for n in [1usize, 5, 28] {
        let p = write(
            dir.path(),
            &format!("cam{n}.txt"),
            tokens[..n].join(" ").as_bytes(),
        );
        assert_err(
            cam::read_cam(&p),
            &p,
            &["29, 30 or 31 tokens", &format!("found {n}")],
        );
    }
    let mut extra = tokens.clone();
    extra.push("5");
    let p = write(dir.path(), "cam32.txt", extra.join("\n").as_bytes());
    assert_err(cam::read_cam(&p), &p, &["found 32"]);
}

#[test]
fn cam_non_numeric_token_names_line() {
    let dir = tmpdir();
    let full = cam::cam_to_string(&sample_cam(), &DepthRange::new(1.0, 0.1, 10.0, 2.0));
    // Line 3 is the second extrinsic row.
    let bad = full.replacen("\n0 1 0 -0.25\n", "\n0 one 0 -0.25\n", 1);
    assert_ne!(bad, full);
    let p = write(dir.path(), "bad_cam.txt", bad.as_bytes());
    assert_err(
        cam::read_cam(&p),
        &p,
        &[":3:", "extrinsic[1][1]", "\"one\""],
    );
    let nan = full.replace("\n1 0.1 10 2\n", "\n1 nan 10 2\n");
    let p = write(dir.path(), "nan_cam.txt", nan.as_bytes());
    assert_err(cam::read_cam(&p), &p, &[":12:", "interval", "finite"]);
}

#[test]
fn cam_singular_intrinsic() {
    let dir = tmpdir();
    let mut c = sample_cam();
    c.intrinsic[0][0] = 0.0;
    let text = cam::cam_to_string(&c, &DepthRange::new(1.0, 0.1, 10.0, 2.0));
    let p = write(dir.path(), "singular_cam.txt", text.as_bytes());
    assert_err(cam::read_cam(&p), &p, &[":7:", "singular"]);
}

#[test]
fn cam_missing_keyword() {
    let dir = tmpdir();
    let text = cam::cam_to_string(&sample_cam(), &DepthRange::new(1.0, 0.1, 10.0, 2.0))
        .replace("intrinsic", "intrinsics");
    let p = write(dir.path(), "kw_cam.txt", text.as_bytes());
    assert_err(cam::read_cam(&p), &p, &[":7:", "\"intrinsic\""]);
}

// ---------------------------------------------------------------- pair

fn sample_pairs() -> PairList {
    PairList {
        entries: vec![
            PairEntry {
                ref_id: 2,
                sources: vec![(0, 0.5), (1, 1234.125)],
            },
            PairEntry {
                ref_id: 0,
                sources: vec![(2, 3.0)],
            },
            PairEntry {
                ref_id: 1,
                sources: vec![],
            },
        ],
    }
}

#[test]
fn pair_round_trip_keeps_file_order() {
    let dir = tmpdir();
    let p = dir.path().join("pair.txt");
    pair::write_pair(&p, &sample_pairs()).unwrap();
    let back = pair::read_pair(&p).unwrap();
    assert_eq!(back, sample_pairs());
    assert_eq!(back.sources_of(2).unwrap(), &[(0, 0.5), (1, 1234.125)]);
    assert_eq!(back.sources_of(1).unwrap(), &[]);
    assert!(back.sources_of(7).is_none());
}

#[test]
fn pair_reads_mvsnet_style_file() {
    let text = "3\n0\n2 1 2045.46 2 1020.21\n1\n2 0 2045.46 2 99.0 \n2\n2 1 99.0 0 1020.21\n\n";
    let dir = tmpdir();
    let p = write(dir.path(), "pair.txt", text.as_bytes());
    let l = pair::read_pair(&p).unwrap();
    assert_eq!(l.entries.len(), 3);
    assert_eq!(l.sources_of(1).unwrap(), &[(0, 2045.46), (2, 99.0)]);
}

#[test]
fn pair_count_mismatch() {
    let dir = tmpdir();
    let p = write(dir.path(), "few.txt", b"4\n0\n1 1 1.0\n1\n1 0 1.0\n");
    assert_err(pair::read_pair(&p), &p, &[":5:", "N = 4", "record 3 of 4"]);
    let p = write(dir.path(), "many.txt", b"1\n0\n0\n1\n0\n");
    assert_err(pair::read_pair(&p), &p, &[":4:", "N = 1", "more records"]);
}

#[test]
fn pair_source_out_of_range_or_non_numeric() {
    let dir = tmpdir();
    let p = write(dir.path(), "range.txt", b"2\n0\n1 1 1.0\n1\n1 5 1.0\n");
    assert_err(
        pair::read_pair(&p),
        &p,
        &[":5:", "source view id 5", "out of range"],
    );
    let p = write(dir.path(), "nonnum.txt", b"2\n0\n1 x 1.0\n1\n1 0 1.0\n");
    assert_err(pair::read_pair(&p), &p, &[":3:", "\"x\""]);
    let p = write(dir.path(), "score.txt", b"2\n0\n1 1 high\n1\n1 0 1.0\n");
    assert_err(pair::read_pair(&p), &p, &[":3:", "score \"high\""]);
    let p = write(dir.path(), "dup.txt", b"2\n0\n1 1 1.0\n0\n1 1 1.0\n");
    assert_err(pair::read_pair(&p), &p, &[":4:", "second record"]);
    let p = write(dir.path(), "refrange.txt", b"2\n0\n1 1 1.0\n2\n1 0 1.0\n");
    assert_err(pair::read_pair(&p), &p, &[":4:", "reference view id 2"]);
}

// ---------------------------------------------------------------- PLY

fn sample_cloud(normals: bool, colors: bool) -> PointCloud {
    let n = 7;
    PointCloud {
        points: (0..n)
            .map(|i| [i as f32, -0.5 * i as f32, 1e6 + i as f32])
            .collect(),
        normals: normals.then(|| {
            (0..n)
                .map(|i| [0.0, (i as f32).sin(), (i as f32).cos()])
                .collect()
        }),
        colors: colors.then(|| (0..n).map(|i| [i as u8 * 30, 255 - i as u8, 7]).collect()),
    }
}

#[test]
fn ply_round_trip_all_variants_and_empty() {
    let dir = tmpdir();
    for (nrm, col) in [(false, false), (true, false), (false, true), (true, true)] {
        let p = dir.path().join("c.ply");
        let c = sample_cloud(nrm, col);
        ply::write_ply(&p, &c).unwrap();
        assert_eq!(ply::read_ply(&p).unwrap(), c);
    }
    let p = dir.path().join("empty.ply");
    ply::write_ply(&p, &PointCloud::default()).unwrap();
    assert_eq!(ply::read_ply(&p).unwrap(), PointCloud::default());
}

#[test]
fn ply_reads_ascii_with_r_g_b_double_and_faces() {
    let text = "ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 2\nproperty double x\n\
                property double y\nproperty double z\nproperty float nx\nproperty float ny\nproperty float nz\n\
                property uchar r\nproperty uchar g\nproperty uchar b\nelement face 1\n\
                property list uchar int vertex_indices\nend_header\n\
                0.5 1 2 0 0 1 10 20 30\n-1 -2 -3.25 1 0 0 255 0 1\n3 0 1 1\n";
    let dir = tmpdir();
    let p = write(dir.path(), "a.ply", text.as_bytes());
    let c = ply::read_ply(&p).unwrap();
    assert_eq!(c.points, vec![[0.5, 1.0, 2.0], [-1.0, -2.0, -3.25]]);
    assert_eq!(c.normals.unwrap()[1], [1.0, 0.0, 0.0]);
    assert_eq!(c.colors.unwrap(), vec![[10, 20, 30], [255, 0, 1]]);
}

#[test]
fn ply_reads_big_endian_with_face_element_first() {
    let mut bytes = b"ply\nformat binary_big_endian 1.0\nelement face 1\nproperty list uchar int vertex_indices\n\
element vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty short quality\n\
property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
        .to_vec();
    bytes.push(3);
    for i in [0i32, 1, 1] {
        bytes.extend_from_slice(&i.to_be_bytes());
    }
    for (p, q, c) in [
        ([1f32, 2., 3.], -4i16, [1u8, 2, 3]),
        ([4., 5., 6.], 9, [4, 5, 6]),
    ] {
        for v in p {
            bytes.extend_from_slice(&v.to_be_bytes());
        }
        bytes.extend_from_slice(&q.to_be_bytes());
        bytes.extend_from_slice(&c);
    }
    let dir = tmpdir();
    let p = write(dir.path(), "be.ply", &bytes);
    let c = ply::read_ply(&p).unwrap();
    assert_eq!(c.points, vec![[1., 2., 3.], [4., 5., 6.]]);
    assert_eq!(c.colors.unwrap(), vec![[1, 2, 3], [4, 5, 6]]);
    assert!(c.normals.is_none());
}

#[test]
fn ply_header_lies_about_vertex_count() {
    let dir = tmpdir();
    let good = dir.path().join("good.ply");
    ply::write_ply(&good, &sample_cloud(false, true)).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let text = String::from_utf8_lossy(&bytes);
    let lie = bytes
        .windows(16)
        .position(|w| w == b"element vertex 7")
        .unwrap();
    let mut liar = bytes.clone();
    liar[lie + 15] = b'9';
    assert!(text.contains("element vertex 7"));
    let p = write(dir.path(), "liar.ply", &liar);
    assert_err(
        ply::read_ply(&p),
        &p,
        &["at byte", "truncated", "9 vertex records", "record 7"],
    );
    let ascii = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
                 property float z\nend_header\n1 2 3\n4 5 6\n";
    let p = write(dir.path(), "liar_ascii.ply", ascii.as_bytes());
    assert_err(
        ply::read_ply(&p),
        &p,
        &["truncated", "3 vertex records", "record 2"],
    );
}

#[test]
fn ply_without_xyz_or_not_ply() {
    let dir = tmpdir();
    let p = write(
        dir.path(),
        "noz.ply",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
    );
    assert_err(ply::read_ply(&p), &p, &[":3:", "x, y, z"]);
    let p = write(dir.path(), "notply.ply", b"OFF\n0 0 0\n");
    assert_err(ply::read_ply(&p), &p, &[":1:", "not a PLY file"]);
}

// ---------------------------------------------------------------- COLMAP

#[test]
fn colmap_round_trip_and_layout() {
    let dir = tmpdir();
    let p = dir.path().join("0.png.geometric.bin");
    let a = ColmapArray {
        width: 3,
        height: 2,
        channels: 3,
        data: (0..18).map(|i| i as f32 * 1.5).collect(),
    };
    colmap::write_colmap_array(&p, &a).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    assert!(bytes.starts_with(b"3&2&3&"));
    assert_eq!(bytes.len(), 6 + 18 * 4);
    assert_eq!(colmap::read_colmap_array(&p).unwrap(), a);
}

#[test]
fn colmap_truncated_and_bad_header() {
    let dir = tmpdir();
    let mut bytes = b"4&4&1&".to_vec();
    bytes.extend_from_slice(&[0u8; 12]);
    let p = write(dir.path(), "short.bin", &bytes);
    assert_err(
        colmap::read_colmap_array(&p),
        &p,
        &["at byte 18", "truncated", "64 bytes"],
    );
    let p = write(dir.path(), "hdr.bin", b"4&x&1&0000");
    assert_err(
        colmap::read_colmap_array(&p),
        &p,
        &["at byte 2", "height", "\"x\""],
    );
}

// ---------------------------------------------------------------- images

fn sample_rgb() -> image::RgbImage {
    image::RgbImage::from_fn(6, 4, |x, y| {
        image::Rgb([(x * 40) as u8, (y * 60) as u8, 200])
    })
}

#[test]
fn image_png_round_trip_and_decoding_by_content() {
    let dir = tmpdir();
    let p = dir.path().join("a.png");
    let img = sample_rgb();
    io::write_rgb(&p, &img).unwrap();
    assert_eq!(io::read_rgb(&p).unwrap(), img);
    // A PNG named .jpg is still read.
    let q = dir.path().join("really_png.jpg");
    std::fs::copy(&p, &q).unwrap();
    assert_eq!(io::read_rgb(&q).unwrap(), img);
    let g = image::GrayImage::from_fn(5, 3, |x, y| image::Luma([(x * 50 + y) as u8]));
    let pg = dir.path().join("g.png");
    io::write_gray(&pg, &g).unwrap();
    assert_eq!(
        io::read_rgb(&pg).unwrap().get_pixel(4, 2).0,
        [202, 202, 202]
    );
}

#[test]
fn image_jpeg_round_trip_is_close() {
    let dir = tmpdir();
    let p = dir.path().join("a.jpg");
    let img = image::RgbImage::from_pixel(16, 16, image::Rgb([120, 60, 30]));
    io::write_rgb(&p, &img).unwrap();
    assert_eq!(&std::fs::read(&p).unwrap()[..2], &[0xFF, 0xD8]);
    let back = io::read_rgb(&p).unwrap();
    for (a, b) in img.pixels().zip(back.pixels()) {
        for c in 0..3 {
            assert!((a.0[c] as i32 - b.0[c] as i32).abs() <= 3, "{a:?} vs {b:?}");
        }
    }
}

#[test]
fn image_not_an_image() {
    let dir = tmpdir();
    let p = write(dir.path(), "fake.jpg", b"this is not a jpeg");
    assert_err(io::read_rgb(&p), &p, &["not a readable JPEG/PNG image"]);
    let q = dir.path().join("out.bmp");
    assert_err(io::write_rgb(&q, &sample_rgb()), &q, &["extension"]);
}

#[test]
fn image_network_layout_values_and_inverse() {
    let img = sample_rgb();
    let t = io::rgb_to_network(&img);
    assert_eq!(t.size(), vec![3, 4, 6]);
    assert_eq!(t.kind(), tch::Kind::Float);
    // Pixel (x=2, y=1) is RGB (80, 60, 200); channel 0 is B.
    let b = f64::try_from(t.get(0).get(1).get(2)).unwrap();
    let r = f64::try_from(t.get(2).get(1).get(2)).unwrap();
    assert!((b - (200.0 / 255.0 - 0.406) / (0.225 + 1e-8)).abs() < 1e-5);
    assert!((r - (80.0 / 255.0 - 0.485) / (0.229 + 1e-8)).abs() < 1e-5);
    assert_eq!(io::network_to_rgb(&t).unwrap(), img);
    assert!(io::network_to_rgb(&t.get(0)).is_err());
}

/// A TIFF block holding only the EXIF orientation tag (0x0112, SHORT) = `n`.
fn exif_orientation(n: u16) -> Vec<u8> {
    let mut t = b"II*\0".to_vec();
    t.extend_from_slice(&8u32.to_le_bytes()); // the IFD follows the header
    t.extend_from_slice(&1u16.to_le_bytes()); // one entry
    t.extend_from_slice(&0x0112u16.to_le_bytes());
    t.extend_from_slice(&3u16.to_le_bytes()); // SHORT
    t.extend_from_slice(&1u32.to_le_bytes()); // count
    t.extend_from_slice(&n.to_le_bytes());
    t.extend_from_slice(&[0, 0]); // value padding
    t.extend_from_slice(&0u32.to_le_bytes()); // no next IFD
    t
}

/// A 7x4 JPEG of distinct colours, with the EXIF orientation `n` if given.
fn tiny_jpeg(n: Option<u16>) -> Vec<u8> {
    use image::ImageEncoder;
    let img = image::RgbImage::from_fn(7, 4, |x, y| {
        image::Rgb([(x * 36) as u8, (y * 80) as u8, ((x + y) * 20) as u8])
    });
    let mut bytes = Vec::new();
    let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90);
    if let Some(n) = n {
        enc.set_exif_metadata(exif_orientation(n)).unwrap();
    }
    enc.write_image(img.as_raw(), 7, 4, image::ExtendedColorType::Rgb8)
        .unwrap();
    bytes
}

/// The EXIF transform of orientation `n` applied to `s` by index arithmetic (EXIF 2.3, tag
/// 0x0112; cv2's `ExifTransform`): the pixel of the displayed image at (x, y).
fn oriented(s: &image::RgbImage, n: u16) -> image::RgbImage {
    let (w, h) = (s.width(), s.height());
    let turned = n >= 5;
    let (dw, dh) = if turned { (h, w) } else { (w, h) };
    image::RgbImage::from_fn(dw, dh, |x, y| {
        let (sx, sy) = match n {
            1 => (x, y),
            2 => (w - 1 - x, y),
            3 => (w - 1 - x, h - 1 - y),
            4 => (x, h - 1 - y),
            5 => (y, x),
            6 => (y, h - 1 - x),
            7 => (w - 1 - y, h - 1 - x),
            8 => (w - 1 - y, x),
            _ => unreachable!(),
        };
        *s.get_pixel(sx, sy)
    })
}

#[test]
fn images_apply_all_eight_exif_orientations() {
    let dir = tmpdir();
    let plain = io::image::read_rgb(&write(dir.path(), "plain.jpg", &tiny_jpeg(None))).unwrap();
    assert_eq!(plain.dimensions(), (7, 4));
    for n in 1..=8 {
        let p = write(dir.path(), &format!("o{n}.jpg"), &tiny_jpeg(Some(n)));
        let got = io::image::read_rgb(&p).unwrap();
        let want = oriented(&plain, n);
        assert_eq!(got.dimensions(), want.dimensions(), "orientation {n}");
        assert!(got == want, "orientation {n}: pixels differ");
        assert_eq!(
            io::image::dimensions(&p).unwrap(),
            want.dimensions(),
            "orientation {n}"
        );
    }
}

#[test]
fn images_are_decoded_by_content_not_by_extension() {
    let dir = tmpdir();
    let img = image::RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8 * 50, y as u8 * 90, 7]));
    // A PNG named .jpg (and a JPEG named .png) read as what they are.
    let png = dir.path().join("real.png");
    io::write_rgb(&png, &img).unwrap();
    let disguised = write(dir.path(), "disguised.jpg", &std::fs::read(&png).unwrap());
    assert!(io::image::read_rgb(&disguised).unwrap() == img);
    assert_eq!(io::image::dimensions(&disguised).unwrap(), (5, 3));
    let jpeg = write(dir.path(), "jpeg.png", &tiny_jpeg(None));
    assert_eq!(io::image::read_rgb(&jpeg).unwrap().dimensions(), (7, 4));
    // Neither: an error naming the file.
    let junk = write(dir.path(), "junk.jpg", b"GIF89a? no");
    assert_err(io::image::read_rgb(&junk), &junk, &["not a readable"]);
    assert_err(io::image::dimensions(&junk), &junk, &["not a readable"]);
}

#[test]
fn jpeg_pixels_are_cv2s() {
    // tests/jpeg: JPEGs and the pixels cv2.imread decodes from them (tests/jpeg/make_fixtures.py).
    let dir = crate::common::root().join("tests/jpeg");
    let mut other_decoder_differs = 0;
    for name in [
        "baseline_420_q75",
        "progressive_420_q90",
        "baseline_444_q95",
    ] {
        let jpg = dir.join(format!("{name}.jpg"));
        let cv2 = image::open(dir.join(format!("{name}.cv2.png")))
            .unwrap()
            .into_rgb8();
        let ours = io::image::read_rgb(&jpg).unwrap();
        assert_eq!(ours.dimensions(), cv2.dimensions(), "{name}");
        let worst = ours
            .as_raw()
            .iter()
            .zip(cv2.as_raw())
            .map(|(a, b)| a.abs_diff(*b))
            .max();
        assert_eq!(worst, Some(0), "{name}: pixels differ from cv2's");
        // The fixtures tell decoders apart: the image crate's own JPEG decoder differs.
        let zune = image::load_from_memory(&std::fs::read(&jpg).unwrap())
            .unwrap()
            .into_rgb8();
        other_decoder_differs += usize::from(zune != cv2);
    }
    assert!(other_decoder_differs >= 2, "{other_decoder_differs}");
}
