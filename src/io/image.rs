//! Images: JPEG/PNG files to and from the network's input layout (the official data loaders).
//!
//! The network sees what the official code gets from `cv2.imread` + `image_net_center`: float32
//! `[3, H, W]` in **BGR** order, `(x / 255 - mean) / (std + 1e-8)` with ImageNet statistics in BGR
//! order.
use std::path::Path;

use image::metadata::Orientation;
use image::{GrayImage, ImageDecoder, ImageEncoder, RgbImage};
use ndarray::{Array3, ArrayView2, ArrayView3, ArrayViewMut3, Zip};
use tch::{Kind, Tensor};

use crate::io::{atomic_write, read_bytes};
use crate::{Error, Result};

/// ImageNet mean, BGR order.
pub const MEAN_BGR: [f32; 3] = [0.406, 0.456, 0.485];
/// ImageNet standard deviation, BGR order.
pub const STD_BGR: [f32; 3] = [0.225, 0.224, 0.229];

/// Reads a JPEG or PNG file as 8-bit RGB the way `cv2.imread` does (docs/inference.md, "Images"):
/// the format is taken from the content, not the extension (a PNG named `.jpg` reads), JPEGs are
/// decoded by libjpeg-turbo's decoder (the same pixels as cv2), and the EXIF orientation is
/// applied.
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    decode_rgb_bytes(&read_bytes(path)?, path)
}

fn unreadable(origin: &Path, e: impl std::fmt::Display) -> Error {
    Error::invalid(origin, format!("not a readable JPEG/PNG image: {e}"))
}

/// A decoder for `bytes`, the format guessed from the content.
fn decoder_of<'a>(bytes: &'a [u8], origin: &Path) -> Result<impl ImageDecoder + 'a> {
    image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| unreadable(origin, e))?
        .into_decoder()
        .map_err(|e| unreadable(origin, e))
}

/// Whether `bytes` start like a JPEG file (SOI and the next marker).
fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xFF, 0xD8, 0xFF])
}

/// A JPEG decoded by libjpeg-turbo's code (mozjpeg) to RGB, as cv2 decodes it: accurate integer
/// IDCT, fancy upsampling; a truncated file gives what libjpeg recovers, as in cv2.
fn decode_jpeg(bytes: &[u8], origin: &Path) -> Result<RgbImage> {
    // libjpeg's fatal errors unwind out of the C code (mozjpeg's error manager, no panic hook).
    let decoded = std::panic::catch_unwind(|| -> std::io::Result<(usize, usize, Vec<u8>)> {
        let d = mozjpeg::Decompress::new_mem(bytes)?;
        let (w, h) = d.size();
        let mut rgb = d.rgb()?;
        let rows: Vec<[u8; 3]> = rgb.read_scanlines()?;
        rgb.finish()?;
        Ok((w, h, rows.concat()))
    });
    let (w, h, data) = match decoded {
        Ok(Ok(v)) => v,
        Ok(Err(e)) => return Err(unreadable(origin, e)),
        Err(payload) => {
            let msg = payload
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "libjpeg error".into());
            return Err(unreadable(origin, msg));
        }
    };
    RgbImage::from_raw(w as u32, h as u32, data)
        .ok_or_else(|| unreadable(origin, format!("libjpeg gave too few pixels for {w}x{h}")))
}

/// [`read_rgb`] on bytes already in memory; `origin` names them in errors.
pub fn decode_rgb_bytes(bytes: &[u8], origin: &Path) -> Result<RgbImage> {
    let mut decoder = decoder_of(bytes, origin);
    // A broken orientation tag is ignored, as cv2 does.
    let orientation = match &mut decoder {
        Ok(d) => d.orientation().unwrap_or(Orientation::NoTransforms),
        Err(_) => Orientation::NoTransforms,
    };
    let mut img = if is_jpeg(bytes) {
        image::DynamicImage::ImageRgb8(decode_jpeg(bytes, origin)?)
    } else {
        image::DynamicImage::from_decoder(decoder?).map_err(|e| unreadable(origin, e))?
    };
    img.apply_orientation(orientation);
    Ok(img.into_rgb8())
}

/// `(width, height)` of an image file as [`read_rgb`] returns it (orientation applied), from its
/// header only.
pub fn dimensions(path: &Path) -> Result<(u32, u32)> {
    let bytes = read_bytes(path)?;
    let mut decoder = decoder_of(&bytes, path)?;
    let (w, h) = decoder.dimensions();
    let turned = matches!(
        decoder.orientation().unwrap_or(Orientation::NoTransforms),
        Orientation::Rotate90
            | Orientation::Rotate270
            | Orientation::Rotate90FlipH
            | Orientation::Rotate270FlipH
    );
    Ok(if turned { (h, w) } else { (w, h) })
}

enum Encoding {
    Jpeg,
    Png,
}

fn encoding_of(path: &Path) -> Result<Encoding> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("jpg" | "jpeg") => Ok(Encoding::Jpeg),
        Some("png") => Ok(Encoding::Png),
        _ => Err(Error::invalid(
            path,
            "unknown image extension: use .jpg, .jpeg or .png",
        )),
    }
}

/// JPEG quality of [`write_rgb`] and [`write_gray`].
const JPEG_QUALITY: u8 = 95;

fn write_image(
    path: &Path,
    raw: &[u8],
    width: u32,
    height: u32,
    color: image::ExtendedColorType,
    quality: u8,
) -> Result<()> {
    let encoding = encoding_of(path)?;
    atomic_write(path, |w| {
        let result = match encoding {
            Encoding::Jpeg => image::codecs::jpeg::JpegEncoder::new_with_quality(w, quality)
                .write_image(raw, width, height, color),
            Encoding::Png => {
                image::codecs::png::PngEncoder::new(w).write_image(raw, width, height, color)
            }
        };
        result.map_err(std::io::Error::other)
    })
}

/// Writes an RGB image; JPEG (quality 95) or PNG by the extension of `path`.
pub fn write_rgb(path: &Path, img: &RgbImage) -> Result<()> {
    write_rgb_with_quality(path, img, JPEG_QUALITY)
}

/// [`write_rgb`] with the JPEG quality (1-100) given; PNG ignores it.
pub fn write_rgb_with_quality(path: &Path, img: &RgbImage, quality: u8) -> Result<()> {
    write_image(
        path,
        img.as_raw(),
        img.width(),
        img.height(),
        image::ExtendedColorType::Rgb8,
        quality,
    )
}

/// Writes a grey image; JPEG (quality 95) or PNG by the extension of `path`.
pub fn write_gray(path: &Path, img: &GrayImage) -> Result<()> {
    write_image(
        path,
        img.as_raw(),
        img.width(),
        img.height(),
        image::ExtendedColorType::L8,
        JPEG_QUALITY,
    )
}

/// The pixels of an 8-bit grey image as an `[H, W]` view.
pub fn luma_view(img: &GrayImage) -> ArrayView2<'_, u8> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    ArrayView2::from_shape((h, w), &img.as_raw()[..w * h]).expect("an image holds w * h bytes")
}

/// The pixels of an RGB image as an `[H, W, 3]` view.
pub fn rgb_view(img: &RgbImage) -> ArrayView3<'_, u8> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    ArrayView3::from_shape((h, w, 3), &img.as_raw()[..w * h * 3])
        .expect("an image holds w * h * 3 bytes")
}

/// RGB image to the network's input: float32 `[3, H, W]` on the CPU, BGR, ImageNet-normalised.
pub fn rgb_to_network(img: &RgbImage) -> Tensor {
    let rgb = rgb_view(img);
    let (h, w, _) = rgb.dim();
    let bgr = Array3::from_shape_fn((3, h, w), |(c, y, x)| {
        // Output channel c is BGR: B = RGB channel 2.
        let v = rgb[[y, x, 2 - c]] as f32 / 255.0;
        (v - MEAN_BGR[c]) / (STD_BGR[c] + 1e-8)
    });
    Tensor::from_slice(bgr.as_slice().expect("standard layout")).view([3, h as i64, w as i64])
}

/// The inverse of [`rgb_to_network`]: `[3, H, W]` BGR normalised (any float kind, any device) to
/// RGB u8, rounded and clamped to 0-255 (the official inverse casts without clamping).
pub fn network_to_rgb(t: &Tensor) -> Result<RgbImage> {
    let size = t.size();
    let [3, h, w] = size[..] else {
        return Err(Error::Msg(format!(
            "network_to_rgb expects a [3, H, W] tensor, got {size:?}"
        )));
    };
    let v: Vec<f32> = Vec::try_from(
        t.f_to_device(tch::Device::Cpu)?
            .f_to_kind(Kind::Float)?
            .f_contiguous()?
            .f_view([-1])?,
    )?;
    let (h, w) = (h as usize, w as usize);
    let bgr = ArrayView3::from_shape((3, h, w), &v[..]).expect("3 * h * w values");
    let mut img = RgbImage::new(w as u32, h as u32);
    let rgb = ArrayViewMut3::from_shape((h, w, 3), &mut img).expect("w * h * 3 bytes");
    Zip::indexed(rgb).for_each(|(y, x, k), px| {
        // RGB channel k is BGR channel 2 - k.
        let c = 2 - k;
        let v = (bgr[[c, y, x]] * (STD_BGR[c] + 1e-8) + MEAN_BGR[c]) * 255.0;
        *px = v.round().clamp(0.0, 255.0) as u8;
    });
    Ok(img)
}
