//! Decoding, resizing and encoding images.
//!
//! JPEG goes through `zune-jpeg` in strict mode, so a truncated or damaged file is an error
//! rather than a silently grey-filled image; PNG through `image`. Resizing is
//! `fast_image_resize`'s SIMD Lanczos3 convolution, the filter behind PIL's `ANTIALIAS` that
//! Monodepth2 resizes with.

use std::path::Path;

use fast_image_resize::images::{Image, ImageRef};
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
use image::RgbImage;
use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;

use super::DataError;

const JPEG_MAGIC: &[u8] = &[0xFF, 0xD8];
const PNG_MAGIC: &[u8] = b"\x89PNG";

fn decode_error(path: &Path, message: impl ToString) -> DataError {
    DataError::Decode {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// Reads and decodes a JPEG or PNG (told apart by content, not name) to 8-bit RGB.
pub fn read_rgb(path: &Path) -> Result<RgbImage, DataError> {
    let bytes = super::read_file(path)?;
    if bytes.starts_with(JPEG_MAGIC) {
        decode_jpeg(&bytes, path)
    } else if bytes.starts_with(PNG_MAGIC) {
        image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
            .map(|img| img.into_rgb8())
            .map_err(|e| decode_error(path, e))
    } else {
        Err(decode_error(path, "neither a JPEG nor a PNG file"))
    }
}

fn decode_jpeg(bytes: &[u8], path: &Path) -> Result<RgbImage, DataError> {
    let options = DecoderOptions::default()
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_strict_mode(true);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    let pixels = decoder
        .decode()
        .map_err(|e| decode_error(path, format!("{e:?}")))?;
    let info = decoder
        .info()
        .ok_or_else(|| decode_error(path, "no image header"))?;
    RgbImage::from_raw(u32::from(info.width), u32::from(info.height), pixels)
        .ok_or_else(|| decode_error(path, "decoded size does not match the header"))
}

/// Lanczos3 resize of an RGB image (antialiased when shrinking).
pub fn resize_rgb(src: &RgbImage, width: u32, height: u32) -> RgbImage {
    let src_view = ImageRef::new(src.width(), src.height(), src.as_raw(), PixelType::U8x3)
        .expect("an RgbImage buffer holds width x height x 3 bytes");
    let mut dst = Image::new(width, height, PixelType::U8x3);
    let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Lanczos3));
    Resizer::new()
        .resize(&src_view, &mut dst, &options)
        .expect("source and destination are both U8x3");
    RgbImage::from_raw(width, height, dst.into_vec()).expect("resizer output is width x height")
}

/// `v / 255` for every byte: the exact quotients `ToTensor` computes, without a division per
/// value.
const UNIT_FROM_BYTE: [f32; 256] = {
    let mut table = [0.0; 256];
    let mut i = 0;
    while i < 256 {
        table[i] = i as f32 / 255.0;
        i += 1;
    }
    table
};

/// A value a planar image holds per byte of the source: the byte itself, or the `[0, 1]` float
/// `ToTensor` makes of it.
pub trait PlanarValue: Copy {
    /// The value of `byte`.
    fn from_byte(byte: u8) -> Self;
}

impl PlanarValue for u8 {
    fn from_byte(byte: u8) -> Self {
        byte
    }
}

impl PlanarValue for f32 {
    fn from_byte(byte: u8) -> Self {
        UNIT_FROM_BYTE[usize::from(byte)]
    }
}

/// Writes the image as planar `[3, H, W]` values into `out`, which holds exactly 3 x H x W
/// of them: bytes as they are, or floats in [0, 1] as `ToTensor` produces them.
pub fn write_planar<T: PlanarValue>(img: &RgbImage, out: &mut [T]) {
    let plane = (img.width() * img.height()) as usize;
    assert_eq!(
        out.len(),
        3 * plane,
        "output is not 3 x {} x {}",
        img.height(),
        img.width()
    );
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    for (((px, r), g), b) in img.as_raw().chunks_exact(3).zip(r).zip(g).zip(b) {
        *r = T::from_byte(px[0]);
        *g = T::from_byte(px[1]);
        *b = T::from_byte(px[2]);
    }
}

/// Image file types `synth` writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum ImageFormat {
    /// Lossless, as in KITTI's raw download.
    Png,
    /// Quality 92, as Monodepth2's conversion of KITTI (`convert -quality 92`).
    #[cfg_attr(feature = "clap", value(name = "jpg"))]
    Jpeg,
}

impl ImageFormat {
    /// The file extension, without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg => "jpg",
        }
    }
}

/// Encodes `img` as `format` and writes it to `path`, creating its directory.
pub fn write_rgb(path: &Path, img: &RgbImage, format: ImageFormat) -> Result<(), DataError> {
    let mut bytes = Vec::new();
    let result = match format {
        ImageFormat::Png => img.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        ),
        ImageFormat::Jpeg => {
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 92).encode_image(img)
        }
    };
    result.map_err(|e| decode_error(path, format!("cannot encode: {e}")))?;
    super::write_file(path, &bytes)
}

/// Reads a single-channel 16-bit PNG (KITTI's depth maps) as (width, height, values).
pub fn read_u16_png(path: &Path) -> Result<(u32, u32, Vec<u16>), DataError> {
    let bytes = super::read_file(path)?;
    let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
        .map_err(|e| decode_error(path, e))?;
    let image::DynamicImage::ImageLuma16(gray) = img else {
        return Err(decode_error(
            path,
            format!("expected a 16-bit grayscale PNG, found {:?}", img.color()),
        ));
    };
    Ok((gray.width(), gray.height(), gray.into_raw()))
}

/// Writes `values` (`width * height`, row-major) as a single-channel 16-bit PNG, creating its
/// directory.
pub fn write_u16_png(
    path: &Path,
    width: u32,
    height: u32,
    values: Vec<u16>,
) -> Result<(), DataError> {
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(width, height, values)
        .expect("values hold width x height entries");
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| decode_error(path, format!("cannot encode: {e}")))?;
    super::write_file(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, 128]))
    }

    #[test]
    fn png_and_jpeg_round_trip() {
        let dir = std::env::temp_dir().join(format!("monodist-image-io-{}", std::process::id()));
        let img = gradient(24, 10);
        let png = dir.join("a.png");
        write_rgb(&png, &img, ImageFormat::Png).unwrap();
        assert_eq!(read_rgb(&png).unwrap(), img);
        let jpg = dir.join("a.jpg");
        write_rgb(&jpg, &img, ImageFormat::Jpeg).unwrap();
        let back = read_rgb(&jpg).unwrap();
        assert_eq!(back.dimensions(), (24, 10));
        let max_err = back
            .as_raw()
            .iter()
            .zip(img.as_raw())
            .map(|(a, b)| (i32::from(*a) - i32::from(*b)).abs())
            .max()
            .unwrap();
        assert!(max_err < 24, "JPEG error {max_err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn resize_keeps_constant_images_and_planar_layout() {
        let img = RgbImage::from_pixel(40, 20, image::Rgb([10, 200, 51]));
        let small = resize_rgb(&img, 16, 8);
        assert!(small.pixels().all(|p| p.0 == [10, 200, 51]));
        let mut planar = vec![0.0; 3 * 16 * 8];
        write_planar(&small, &mut planar);
        assert_eq!(planar[0], 10.0 / 255.0);
        assert_eq!(planar[16 * 8], 200.0 / 255.0);
        assert_eq!(planar[2 * 16 * 8 + 5], 51.0 / 255.0);
        let mut bytes = vec![0u8; 3 * 16 * 8];
        write_planar(&small, &mut bytes);
        assert_eq!(
            (bytes[0], bytes[16 * 8], bytes[2 * 16 * 8 + 5]),
            (10, 200, 51)
        );
    }
}
