//! Decoding of RGB images (PNG or JPEG) and depth maps (16-bit PNG in depth units, or `.npy`
//! float32/float64 in metres). Depth 0, negative or non-finite means missing.

use image::{DynamicImage, ImageReader};
use std::path::Path;

/// A decoded RGB8 image (row-major, 3 bytes a pixel).
#[derive(Clone, Debug)]
pub struct Rgb8 {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// RGB bytes, `width · height · 3`, row-major.
    pub data: Vec<u8>,
}

/// A metric depth map (row-major metres; `0.0` marks a missing pixel).
#[derive(Clone, Debug)]
pub struct DepthMap {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Depth (z) per pixel, metres, row-major; `0.0` = missing.
    pub depth_m: Vec<f32>,
}

pub use crate::fsio::open_regular;

fn image_reader(path: &Path) -> Result<ImageReader<std::io::BufReader<std::fs::File>>, String> {
    let file = open_regular(path)?;
    Ok(ImageReader::new(std::io::BufReader::new(file)))
}

/// A decoded image as RGB8 (grey or alpha channels are converted).
fn to_rgb8(img: DynamicImage) -> Rgb8 {
    let rgb = img.to_rgb8();
    Rgb8 {
        width: rgb.width(),
        height: rgb.height(),
        data: rgb.into_raw(),
    }
}

/// Decodes a PNG or JPEG into RGB8 (grey or alpha channels are converted).
pub fn read_rgb(path: &Path) -> Result<Rgb8, String> {
    let img = image_reader(path)
        .map_err(|e| format!("image: {e}"))?
        .with_guessed_format()
        .map_err(|e| format!("cannot read image ({e})"))?
        .decode()
        .map_err(|e| format!("cannot decode image ({e})"))?;
    Ok(to_rgb8(img))
}

/// [`read_rgb`] for an image that must be at most `max_width`×`max_height` (its camera's
/// size): a larger one is refused from its header, before any pixel is decoded or allocated
/// (a small file can claim a huge image).
pub fn read_rgb_at_most(path: &Path, max_width: u32, max_height: u32) -> Result<Rgb8, String> {
    let reader = image_reader(path)
        .map_err(|e| format!("image: {e}"))?
        .with_guessed_format()
        .map_err(|e| format!("cannot read image ({e})"))?;
    decode_at_most(reader, max_width, max_height)
}

/// Decodes PNG or JPEG bytes into RGB8 (grey or alpha channels are converted).
pub fn decode_rgb(bytes: &[u8]) -> Result<Rgb8, String> {
    let img = ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot read image ({e})"))?
        .decode()
        .map_err(|e| format!("cannot decode image ({e})"))?;
    Ok(to_rgb8(img))
}

/// [`decode_rgb`] for an image that must be at most `max_width`×`max_height` (e.g. an image
/// feature inside a LeRobot parquet, against its feature's shape): the header's size is
/// checked before any pixel is decoded or allocated.
pub fn decode_rgb_at_most(bytes: &[u8], max_width: u32, max_height: u32) -> Result<Rgb8, String> {
    let reader = ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot read image ({e})"))?;
    decode_at_most(reader, max_width, max_height)
}

/// Reads the header of `reader`'s image, refuses it when larger than `max_width`×`max_height`
/// (W×H, as every size viewbank names), and decodes it otherwise.
fn decode_at_most<R: std::io::BufRead + std::io::Seek>(
    reader: ImageReader<R>,
    max_width: u32,
    max_height: u32,
) -> Result<Rgb8, String> {
    let mut decoder = reader
        .into_decoder()
        .map_err(|e| format!("cannot read image ({e})"))?;
    let (w, h) = image::ImageDecoder::dimensions(&decoder);
    if w > max_width || h > max_height {
        return Err(format!(
            "image is {w}x{h}, larger than its camera's {max_width}x{max_height} (refused before decoding)"
        ));
    }
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(max_width);
    limits.max_image_height = Some(max_height);
    image::ImageDecoder::set_limits(&mut decoder, limits)
        .map_err(|e| format!("cannot read image ({e})"))?;
    let img =
        DynamicImage::from_decoder(decoder).map_err(|e| format!("cannot decode image ({e})"))?;
    Ok(to_rgb8(img))
}

/// Reads a depth map of at most `max_width`×`max_height` (its camera's size): `.npy`
/// (float32/float64 metres; the header is checked before the data is read) or a 16-bit
/// grayscale PNG scaled by `depth_scale` metres per unit (refused from its header when
/// larger). Invalid values become 0.
pub fn read_depth(
    path: &Path,
    depth_scale: f64,
    max_width: u32,
    max_height: u32,
) -> Result<DepthMap, String> {
    let is_npy = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    let mut map = if is_npy {
        let mut f = open_regular(path).map_err(|e| format!("depth: {e}"))?;
        let len = f
            .metadata()
            .map_err(|e| format!("cannot stat depth ({e})"))?
            .len();
        let mut r = std::io::BufReader::new(&mut f);
        let a =
            crate::npy::read_f32_2d_bounded(&mut r, len, max_height as usize, max_width as usize)
                .map_err(|e| format!("bad depth .npy: {e}"))?;
        DepthMap {
            width: a.cols as u32,
            height: a.rows as u32,
            depth_m: a.data,
        }
    } else {
        let mut reader = image_reader(path)
            .map_err(|e| format!("depth: {e}"))?
            .with_guessed_format()
            .map_err(|e| format!("cannot read depth ({e})"))?;
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(max_width);
        limits.max_image_height = Some(max_height);
        reader.limits(limits);
        let img = reader.decode().map_err(|e| match e {
            image::ImageError::Limits(_) => {
                let dims = image_reader(path)
                    .ok()
                    .and_then(|r| r.with_guessed_format().ok())
                    .and_then(|r| r.into_dimensions().ok())
                    .map(|(w, h)| format!(" {w}x{h},"))
                    .unwrap_or_default();
                format!(
                    "depth image is{dims} larger than its camera's {max_width}x{max_height} (refused before decoding)"
                )
            }
            e => format!("cannot decode depth ({e})"),
        })?;
        let DynamicImage::ImageLuma16(luma) = img else {
            return Err(format!(
                "depth PNG must be 16-bit grayscale (depth units), found {:?}",
                img.color()
            ));
        };
        DepthMap {
            width: luma.width(),
            height: luma.height(),
            depth_m: luma
                .as_raw()
                .iter()
                .map(|&d| (f64::from(d) * depth_scale) as f32)
                .collect(),
        }
    };
    for d in &mut map.depth_m {
        if !(d.is_finite() && *d > 0.0) {
            *d = 0.0;
        }
    }
    Ok(map)
}

/// Decodes a 16-bit grey PNG (e.g. a depth image inside a LeRobot parquet) of at most
/// `max_width`×`max_height` (refused from its header when larger) into metres, `depth_scale`
/// metres per unit. Invalid values become 0.
pub fn decode_depth_png(
    bytes: &[u8],
    depth_scale: f64,
    max_width: u32,
    max_height: u32,
) -> Result<DepthMap, String> {
    let reader = ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot read depth ({e})"))?;
    let mut decoder = reader
        .into_decoder()
        .map_err(|e| format!("cannot read depth ({e})"))?;
    let (w, h) = image::ImageDecoder::dimensions(&decoder);
    if w > max_width || h > max_height {
        return Err(format!(
            "depth image is {w}x{h}, larger than its camera's {max_width}x{max_height} (refused before decoding)"
        ));
    }
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(max_width);
    limits.max_image_height = Some(max_height);
    image::ImageDecoder::set_limits(&mut decoder, limits)
        .map_err(|e| format!("cannot read depth ({e})"))?;
    let img =
        DynamicImage::from_decoder(decoder).map_err(|e| format!("cannot decode depth ({e})"))?;
    let DynamicImage::ImageLuma16(luma) = img else {
        return Err(format!(
            "depth image must be a 16-bit grey PNG or lerobot's one-channel TIFF, found {:?}",
            img.color()
        ));
    };
    Ok(DepthMap {
        width: luma.width(),
        height: luma.height(),
        depth_m: luma
            .as_raw()
            .iter()
            .map(|&d| (f64::from(d) * depth_scale) as f32)
            .map(|d| if d.is_finite() && d > 0.0 { d } else { 0.0 })
            .collect(),
    })
}

/// Resizes RGB8 to `width×height` with a triangle (bilinear) filter.
pub fn resize_rgb(img: &Rgb8, width: u32, height: u32) -> Rgb8 {
    if img.width == width && img.height == height {
        return img.clone();
    }
    let buf = image::RgbImage::from_raw(img.width, img.height, img.data.clone())
        .unwrap_or_else(|| image::RgbImage::new(img.width, img.height));
    let out = image::imageops::resize(&buf, width, height, image::imageops::FilterType::Triangle);
    Rgb8 {
        width,
        height,
        data: out.into_raw(),
    }
}
