//! Preprocessing (the official `train.py` and data loaders): photometric augmentation on the 8-bit
//! image, then normalisation, bilinear resize and centre crop, with the cameras adjusted to match.
use image::{GrayImage, RgbImage};
use rand::Rng;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use super::config::{Resize, Size};
use crate::{Error, Result};

/// The pixel window cut out of the resized image: network pixel `(x, y)` is resized-image pixel
/// `(x + x0, y + y0)`. Negative offsets or a window past the edge mean zero padding there.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Window {
    /// Column of the resized image where the network image starts.
    pub x0: i64,
    /// Row of the resized image where the network image starts.
    pub y0: i64,
    /// Network image columns.
    pub width: usize,
    /// Network image rows.
    pub height: usize,
}

/// What was done to a reference image: original size -> resized -> window.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Geometry {
    /// The file's size.
    pub original: Size,
    /// The size after resizing.
    pub resized: Size,
    /// The window of the resized image the network sees.
    pub window: Window,
    /// Whether the window reaches outside the resized image (zero padding).
    pub padded: bool,
}

impl Geometry {
    /// Horizontal and vertical resize factors.
    pub fn scale(&self) -> (f64, f64) {
        (
            self.resized.width as f64 / self.original.width as f64,
            self.resized.height as f64 / self.original.height as f64,
        )
    }

    /// The network input size.
    pub fn size(&self) -> Size {
        Size::new(self.window.width, self.window.height)
    }
}

/// Plans the resize and crop of an image of `original` size.
pub fn plan(resize: &Resize, crop: Option<Size>, original: Size) -> Result<Geometry> {
    let resized = match *resize {
        Resize::Keep => original,
        Resize::Fixed { width, height } => Size::new(width, height),
        Resize::FitMultiple { max_dim, .. } => {
            let long = original.width.max(original.height);
            if long <= max_dim {
                original
            } else {
                let s = max_dim as f64 / long as f64;
                Size::new(
                    ((original.width as f64 * s).round() as usize).max(1),
                    ((original.height as f64 * s).round() as usize).max(1),
                )
            }
        }
    };
    let window = match (*resize, crop) {
        (Resize::FitMultiple { multiple, pad, .. }, _) => {
            let fit = |n: usize| {
                if pad {
                    n.div_ceil(multiple) * multiple
                } else {
                    (n / multiple) * multiple
                }
            };
            let (w, h) = (fit(resized.width), fit(resized.height));
            if w == 0 || h == 0 {
                return Err(Error::Msg(format!(
                    "image of {}x{} is smaller than one block of {multiple} pixels",
                    resized.width, resized.height
                )));
            }
            if pad {
                // Pad right and bottom: the intrinsics stay as they are.
                Window {
                    x0: 0,
                    y0: 0,
                    width: w,
                    height: h,
                }
            } else {
                centre(resized, Size::new(w, h))
            }
        }
        (_, Some(c)) => {
            if c.width > resized.width || c.height > resized.height {
                return Err(Error::Msg(format!(
                    "crop {}x{} is larger than the resized image {}x{}",
                    c.width, c.height, resized.width, resized.height
                )));
            }
            centre(resized, c)
        }
        (_, None) => centre(resized, resized),
    };
    let padded = window.x0 < 0
        || window.y0 < 0
        || window.x0 + window.width as i64 > resized.width as i64
        || window.y0 + window.height as i64 > resized.height as i64;
    Ok(Geometry {
        original,
        resized,
        window,
        padded,
    })
}

/// The official centre crop: start = ((W - w) // 2, (H - h) // 2).
fn centre(from: Size, to: Size) -> Window {
    Window {
        x0: ((from.width - to.width) / 2) as i64,
        y0: ((from.height - to.height) / 2) as i64,
        width: to.width,
        height: to.height,
    }
}

/// Bilinear resize of `[C, H, W]` float to `[C, h, w]`, like cv2 INTER_LINEAR: half-pixel centres
/// (align_corners = false) and no antialiasing when shrinking (cv2 does none either). Identity when
/// the size already matches. Used for images and, as officially, for GT depth, so invalid zeros
/// get blended into their neighbours.
pub fn resize_bilinear(t: &Tensor, to: Size) -> Tensor {
    let s = t.size();
    if s[1] == to.height as i64 && s[2] == to.width as i64 {
        return t.shallow_clone();
    }
    t.unsqueeze(0)
        .upsample_bilinear2d([to.height as i64, to.width as i64], false, None, None)
        .squeeze_dim(0)
}

/// Nearest-neighbour resize of an 8-bit mask like cv2 INTER_NEAREST: source index
/// `floor(dst * src_size / dst_size)` (not pixel-centre aligned, as cv2 does).
pub fn resize_nearest(img: &GrayImage, to: Size) -> GrayImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == to.width && h == to.height {
        return img.clone();
    }
    let fx = w as f64 / to.width as f64;
    let fy = h as f64 / to.height as f64;
    GrayImage::from_fn(to.width as u32, to.height as u32, |x, y| {
        let sx = ((x as f64 * fx).floor() as usize).min(w - 1);
        let sy = ((y as f64 * fy).floor() as usize).min(h - 1);
        *img.get_pixel(sx as u32, sy as u32)
    })
}

/// Cuts `window` out of `[C, H, W]`, zero-padding where it reaches outside.
pub fn apply_window(t: &Tensor, window: &Window) -> Tensor {
    let s = t.size();
    let (h, w) = (s[1], s[2]);
    // Per axis: what part of the source is kept, and how much padding goes before and after.
    let axis = |offset: i64, len: i64, size: i64| {
        let start = offset.max(0).min(size);
        let end = (offset + len).min(size).max(start);
        let before = (-offset).max(0).min(len);
        let after = len - before - (end - start);
        (start, end - start, before, after)
    };
    let (xs, xl, xb, xa) = axis(window.x0, window.width as i64, w);
    let (ys, yl, yb, ya) = axis(window.y0, window.height as i64, h);
    let kept = t.narrow(2, xs, xl).narrow(1, ys, yl);
    if xb == 0 && xa == 0 && yb == 0 && ya == 0 {
        kept.contiguous()
    } else {
        kept.constant_pad_nd([xb, xa, yb, ya])
    }
}

/// An 8-bit mask as float `[1, H, W]`: 1 where the value is at least 128.
pub fn mask_to_tensor(img: &GrayImage) -> Tensor {
    let v: Vec<f32> = img
        .as_raw()
        .iter()
        .map(|&p| if p >= 128 { 1.0 } else { 0.0 })
        .collect();
    Tensor::from_slice(&v).view([1, img.height() as i64, img.width() as i64])
}

/// A float map as `[1, H, W]`.
pub fn map_to_tensor(map: &crate::io::Map) -> Tensor {
    Tensor::from_slice(map.as_slice())
        .view([1, map.height() as i64, map.width() as i64])
        .to_kind(Kind::Float)
}

/// The photometric augmentation drawn for one image (the official `preproc.py`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Augmentation {
    /// Contrast strength s ~ U[0.3, 1.5]: `(x - 128) * s + 128`.
    pub contrast: f64,
    /// Brightness change of the HSV V channel, in [-50, 49].
    pub brightness: i32,
    /// Motion blur direction: 0 horizontal, 1 vertical, 2 diagonal down, 3 diagonal up.
    pub blur_direction: usize,
    /// Motion blur kernel size, 1 (none) or 3.
    pub blur_size: usize,
}

impl Augmentation {
    /// Draws the contrast, brightness and blur of `n` images in the official order (all contrasts,
    /// then all brightness changes, then all blurs).
    pub fn draw_many(rng: &mut impl Rng, n: usize) -> Vec<Augmentation> {
        let contrast: Vec<f64> = (0..n).map(|_| 0.3 + rng.random::<f64>() * 1.2).collect();
        let brightness: Vec<i32> = (0..n).map(|_| rng.random_range(-50..50)).collect();
        (0..n)
            .map(|i| Augmentation {
                contrast: contrast[i],
                brightness: brightness[i],
                blur_direction: rng.random_range(0..4),
                blur_size: 2 * rng.random_range(0..2usize) + 1,
            })
            .collect()
    }

    /// Applies it: contrast, then brightness, then blur, each rounding to 8 bits as the official
    /// cv2/numpy code does.
    pub fn apply(&self, img: &mut RgbImage) {
        random_contrast(img, self.contrast);
        random_brightness(img, self.brightness);
        motion_blur(img, self.blur_direction, self.blur_size);
    }
}

/// `clip((x - 128) * s + 128, 0, 255)` truncated to u8 (numpy `astype(uint8)`).
pub fn random_contrast(img: &mut RgbImage, s: f64) {
    for p in img.iter_mut() {
        let v = (*p as f64 - 128.0) * s + 128.0;
        *p = v.clamp(0.0, 255.0) as u8;
    }
}

/// cv2 BGR2HSV (8-bit), V + dv clipped, HSV2BGR (8-bit), the official `random_brightness`.
/// Follows OpenCV's fixed-point 8-bit conversions, so hue and saturation are quantised like cv2.
pub fn random_brightness(img: &mut RgbImage, dv: i32) {
    const SHIFT: i32 = 12;
    // OpenCV's division tables: round((255 << 12) / v) and round((180 << 12) / (6 d)).
    let mut sdiv = [0i32; 256];
    let mut hdiv = [0i32; 256];
    for i in 1..256 {
        sdiv[i] = ((255 << SHIFT) as f64 / i as f64).round() as i32;
        hdiv[i] = ((180 << SHIFT) as f64 / (6.0 * i as f64)).round() as i32;
    }
    for px in img.pixels_mut() {
        let [r, g, b] = px.0.map(|c| c as i32);
        // RGB2HSV_b
        let v = r.max(g).max(b);
        let vmin = r.min(g).min(b);
        let diff = v - vmin;
        let s = (diff * sdiv[v as usize] + (1 << (SHIFT - 1))) >> SHIFT;
        let hraw = if v == r {
            g - b
        } else if v == g {
            b - r + 2 * diff
        } else {
            r - g + 4 * diff
        };
        let mut h = (hraw * hdiv[diff as usize] + (1 << (SHIFT - 1))) >> SHIFT;
        if h < 0 {
            h += 180;
        }
        let v2 = (v + dv).clamp(0, 255);
        // HSV2RGB_b: to float, HSV2RGB_f, round back.
        let (hf, sf, vf) = (
            h as f32,
            s as f32 * (1.0 / 255.0),
            v2 as f32 * (1.0 / 255.0),
        );
        let (rf, gf, bf) = if sf == 0.0 {
            (vf, vf, vf)
        } else {
            let mut hh = hf * (6.0 / 180.0);
            while hh < 0.0 {
                hh += 6.0;
            }
            while hh >= 6.0 {
                hh -= 6.0;
            }
            let mut sector = hh.floor() as usize;
            hh -= sector as f32;
            if sector >= 6 {
                sector = 0;
                hh = 0.0;
            }
            let tab = [
                vf,
                vf * (1.0 - sf),
                vf * (1.0 - sf * hh),
                vf * (1.0 - sf * (1.0 - hh)),
            ];
            // (b, g, r) indices into tab per 60-degree sector, as OpenCV's sector_data.
            const SECTOR: [[usize; 3]; 6] = [
                [1, 3, 0],
                [1, 0, 2],
                [3, 0, 1],
                [0, 2, 1],
                [0, 1, 3],
                [2, 1, 0],
            ];
            let [bi, gi, ri] = SECTOR[sector];
            (tab[ri], tab[gi], tab[bi])
        };
        let to8 = |x: f32| (x * 255.0).round_ties_even().clamp(0.0, 255.0) as u8;
        px.0 = [to8(rf), to8(gf), to8(bf)];
    }
}

/// The official motion blur kernel: a line of `size` taps in one of 4 directions, weighted by a
/// Gaussian of variance size²/16 in the distance to the centre, normalised. Row-major size x size.
pub fn motion_blur_kernel(direction: usize, size: usize) -> Vec<f64> {
    let c = (size as i64 - 1) / 2;
    let var = (size * size) as f64 / 16.0;
    let mut k = vec![0.0; size * size];
    for i in 0..size as i64 {
        for j in 0..size as i64 {
            let on_line = match direction {
                0 => i == c,
                1 => j == c,
                2 => i == j,
                _ => i + j == size as i64 - 1,
            };
            if on_line {
                let d2 = ((i - c) * (i - c) + (j - c) * (j - c)) as f64;
                k[(i * size as i64 + j) as usize] = (-d2 / (2.0 * var)).exp();
            }
        }
    }
    let sum: f64 = k.iter().sum();
    k.iter_mut().for_each(|x| *x /= sum);
    k
}

/// cv2.filter2D with the motion blur kernel, BORDER_REFLECT_101, rounded to u8. Size 1 is the
/// identity.
pub fn motion_blur(img: &mut RgbImage, direction: usize, size: usize) {
    if size <= 1 {
        return;
    }
    let k = motion_blur_kernel(direction, size);
    let (w, h) = (img.width() as usize, img.height() as usize);
    let r = (size / 2) as i64;
    let reflect = |i: i64, n: usize| -> usize {
        let n = n as i64;
        if n == 1 {
            return 0;
        }
        let mut i = i;
        while i < 0 || i >= n {
            i = if i < 0 { -i } else { 2 * n - 2 - i };
        }
        i as usize
    };
    // The non-zero taps in row-major kernel order, with their reflected columns precomputed.
    let taps: Vec<(i64, Vec<usize>, f64)> = (0..size * size)
        .filter(|&t| k[t] != 0.0)
        .map(|t| {
            let (ki, kj) = ((t / size) as i64, (t % size) as i64);
            let cols = (0..w as i64).map(|x| reflect(x + kj - r, w)).collect();
            (ki - r, cols, k[t])
        })
        .collect();
    let src = img.as_raw().clone();
    let dst: &mut [u8] = img;
    for y in 0..h {
        let rows: Vec<usize> = taps
            .iter()
            .map(|(di, _, _)| reflect(y as i64 + di, h) * w)
            .collect();
        for x in 0..w {
            let mut acc = [0f64; 3];
            for ((_, cols, wgt), row) in taps.iter().zip(&rows) {
                let p = 3 * (row + cols[x]);
                for c in 0..3 {
                    acc[c] += wgt * src[p + c] as f64;
                }
            }
            let o = 3 * (y * w + x);
            for c in 0..3 {
                dst[o + c] = acc[c].round_ties_even().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_fixed_and_crop_match_the_official_centre_crop() {
        let g = plan(
            &Resize::Fixed {
                width: 768,
                height: 576,
            },
            Some(Size::new(640, 512)),
            Size::new(1536, 1152),
        )
        .unwrap();
        assert_eq!(g.scale(), (0.5, 0.5));
        assert_eq!((g.window.x0, g.window.y0), (64, 32));
        assert!(!g.padded);
    }

    #[test]
    fn plan_fit_multiple_crops_or_pads() {
        let fit = |pad| Resize::FitMultiple {
            max_dim: 64,
            multiple: 16,
            pad,
        };
        let g = plan(&fit(false), None, Size::new(100, 70)).unwrap();
        assert_eq!(g.resized, Size::new(64, 45));
        assert_eq!(
            g.window,
            Window {
                x0: 0,
                y0: 6,
                width: 64,
                height: 32
            }
        );
        assert!(!g.padded);
        let g = plan(&fit(true), None, Size::new(100, 70)).unwrap();
        assert_eq!(
            g.window,
            Window {
                x0: 0,
                y0: 0,
                width: 64,
                height: 48
            }
        );
        assert!(g.padded);
    }

    #[test]
    fn window_pads_with_zeros() {
        let t = Tensor::ones([1, 3, 4], (Kind::Float, tch::Device::Cpu));
        let out = apply_window(
            &t,
            &Window {
                x0: -1,
                y0: 0,
                width: 6,
                height: 4,
            },
        );
        assert_eq!(out.size(), [1, 4, 6]);
        assert_eq!(f64::try_from(out.sum(Kind::Float)).unwrap(), 12.0);
        assert_eq!(f64::try_from(out.get(0).get(0).get(0)).unwrap(), 0.0);
        assert_eq!(f64::try_from(out.get(0).get(0).get(1)).unwrap(), 1.0);
    }

    #[test]
    fn contrast_and_brightness_follow_the_official_formulas() {
        let mut img = RgbImage::from_raw(2, 1, vec![0, 128, 255, 100, 50, 200]).unwrap();
        random_contrast(&mut img, 0.5);
        // (0-128)*.5+128 = 64, 128, (255-128)*.5+128 = 191.5 -> 191 (truncated).
        assert_eq!(&img.as_raw()[..3], &[64, 128, 191]);
        // Grey stays grey and moves by dv; a colour keeps its hue ordering.
        let mut img = RgbImage::from_raw(2, 1, vec![100, 100, 100, 200, 100, 50]).unwrap();
        random_brightness(&mut img, 20);
        assert_eq!(&img.as_raw()[..3], &[120, 120, 120]);
        let p = &img.as_raw()[3..];
        assert_eq!(p[0], 220);
        assert!(p[0] > p[1] && p[1] > p[2], "{p:?}");
        let mut img = RgbImage::from_raw(1, 1, vec![30, 40, 250]).unwrap();
        random_brightness(&mut img, 30);
        assert_eq!(img.as_raw()[2], 255);
    }

    /// Known answers from OpenCV 5.1 (`cvtColor` BGR2HSV, V + dv clipped, HSV2BGR), one pixel per
    /// hue sector plus black and white, written here in RGB.
    #[test]
    fn brightness_matches_opencv_in_every_hue_sector() {
        let input: [[u8; 3]; 9] = [
            [200, 100, 50],
            [150, 200, 40],
            [40, 200, 150],
            [40, 120, 200],
            [120, 40, 200],
            [200, 40, 120],
            [0, 0, 0],
            [255, 255, 255],
            [16, 114, 181],
        ];
        let expect: [(i32, [[u8; 3]; 9]); 2] = [
            (
                -23,
                [
                    [177, 89, 44],
                    [135, 177, 35],
                    [35, 177, 135],
                    [35, 106, 177],
                    [106, 35, 177],
                    [177, 35, 106],
                    [0, 0, 0],
                    [232, 232, 232],
                    [14, 101, 158],
                ],
            ),
            (
                37,
                [
                    [237, 119, 59],
                    [180, 237, 47],
                    [47, 237, 180],
                    [47, 142, 237],
                    [142, 47, 237],
                    [237, 47, 142],
                    [37, 37, 37],
                    [255, 255, 255],
                    [20, 139, 218],
                ],
            ),
        ];
        for (dv, want) in expect {
            let mut img = RgbImage::from_raw(9, 1, input.concat()).unwrap();
            random_brightness(&mut img, dv);
            let got: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
            assert_eq!(got, want.to_vec(), "dv = {dv}");
        }
    }

    /// Known answers from OpenCV 5.1 (`filter2D` with the official kernel, BORDER_REFLECT_101) on
    /// a 4x3 RGB image, per direction.
    #[test]
    fn motion_blur_matches_opencv() {
        let input: Vec<u8> = vec![
            184, 229, 168, 171, 238, 171, 245, 206, 20, 5, 204, 153, 213, 53, 37, 173, 192, 206,
            63, 120, 6, 131, 236, 96, 87, 4, 118, 71, 124, 161, 237, 73, 42, 250, 194, 16,
        ];
        let expect: [Vec<u8>; 4] = [
            vec![
                178, 233, 169, 191, 229, 136, 174, 213, 84, 113, 205, 93, 195, 116, 113, 157, 144,
                123, 103, 162, 71, 100, 184, 55, 80, 58, 137, 112, 85, 124, 202, 112, 63, 244, 139,
                28,
            ],
            vec![
                197, 150, 109, 172, 217, 187, 163, 167, 14, 62, 218, 127, 178, 82, 85, 150, 187,
                188, 143, 129, 17, 129, 219, 91, 144, 26, 81, 117, 155, 181, 158, 94, 26, 196, 213,
                52,
            ],
            vec![
                181, 220, 178, 163, 200, 133, 222, 208, 53, 20, 183, 116, 190, 85, 70, 182, 182,
                180, 100, 144, 28, 159, 212, 80, 109, 51, 140, 88, 115, 126, 216, 109, 70, 203,
                175, 13,
            ],
            vec![
                181, 220, 178, 163, 200, 133, 222, 208, 53, 20, 183, 116, 190, 85, 70, 171, 170,
                171, 57, 131, 44, 159, 212, 80, 109, 51, 140, 88, 115, 126, 216, 109, 70, 203, 175,
                13,
            ],
        ];
        for (dir, want) in expect.iter().enumerate() {
            let mut img = RgbImage::from_raw(4, 3, input.clone()).unwrap();
            motion_blur(&mut img, dir, 3);
            assert_eq!(img.as_raw(), want, "direction {dir}");
        }
    }

    #[test]
    fn blur_kernel_is_a_normalised_gaussian_line() {
        let k = motion_blur_kernel(0, 3);
        let e = (-1.0f64 / (2.0 * 9.0 / 16.0)).exp();
        let s = 1.0 + 2.0 * e;
        assert!((k[3] - e / s).abs() < 1e-12 && (k[4] - 1.0 / s).abs() < 1e-12);
        assert_eq!(k[0], 0.0);
        let d = motion_blur_kernel(3, 3);
        assert!(d[2] > 0.0 && d[6] > 0.0 && d[0] == 0.0);
        assert!((d.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        // A constant image is unchanged; size 1 is the identity.
        let mut img = RgbImage::from_pixel(4, 3, image::Rgb([7, 8, 9]));
        motion_blur(&mut img, 2, 3);
        assert!(img.pixels().all(|p| p.0 == [7, 8, 9]));
    }
}
