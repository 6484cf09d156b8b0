//! A few validation frames as pictures for TensorBoard, made by rank 0 at every epoch's end:
//! the frame, its disparity in magma (as `test_simple.py` colours it), the teacher's
//! multiview mask (white kept) and the offsets (x above y, red-blue), each a PNG.

use std::io::Cursor;

use eval::colormap::{magma, red_blue};
use image::{GrayImage, ImageBuffer, ImageFormat, PixelWithColorType, RgbImage};
use model::validation::ValidationMaps;
use proto::Picture;

/// The frames shown: the first of the validation split (rank 0's first batch).
pub const SHOWN: usize = 4;

/// Every picture of `maps`, `n` frames of `height x width`.
pub fn pictures(maps: &ValidationMaps, n: usize, height: usize, width: usize) -> Vec<Picture> {
    let plane = height * width;
    let mut pictures = Vec::new();
    for i in 0..n {
        let tag = |what: &str| format!("val/{i}/{what}");
        let frame = &maps.images[i * 3 * plane..(i + 1) * 3 * plane];
        pictures.push(png(tag("image"), &rgb(frame, height, width)));
        let disp = &maps.disparities[i * plane..(i + 1) * plane];
        pictures.push(png(tag("disparity"), &magma(disp, height, width)));
        if let Some(mask) = &maps.mask {
            let kept = mask[i * plane..(i + 1) * plane].iter();
            let pixels = kept.map(|&m| (m.clamp(0.0, 1.0) * 255.0) as u8).collect();
            let gray =
                GrayImage::from_raw(width as u32, height as u32, pixels).expect("a byte a pixel");
            pictures.push(png(tag("mask"), &gray));
        }
        if let Some(offsets) = &maps.offsets {
            let xy = &offsets[i * 2 * plane..(i + 1) * 2 * plane];
            pictures.push(png(tag("offsets"), &red_blue(xy, 2 * height, width)));
        }
    }
    pictures
}

/// A planar `[3, h, w]` frame in [0, 1] as an RGB picture.
fn rgb(planar: &[f32], height: usize, width: usize) -> RgbImage {
    let plane = height * width;
    let byte = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    let pixels = (0..plane)
        .flat_map(|p| [0, 1, 2].map(|c| byte(planar[c * plane + p])))
        .collect();
    RgbImage::from_raw(width as u32, height as u32, pixels).expect("3 bytes a pixel")
}

/// A picture as a PNG under `tag`.
fn png<P>(tag: String, picture: &ImageBuffer<P, Vec<u8>>) -> Picture
where
    P: PixelWithColorType<Subpixel = u8>,
{
    let mut bytes = Cursor::new(Vec::new());
    picture
        .write_to(&mut bytes, ImageFormat::Png)
        .expect("a PNG encodes into memory");
    Picture {
        tag,
        height: picture.height(),
        width: picture.width(),
        png: bytes.into_inner().into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each frame gets its picture, disparity, mask and offsets, decodable PNGs of the sizes
    /// the maps have (the offsets' two planes stacked).
    #[test]
    fn every_map_of_every_frame_is_a_png_of_its_size() {
        let (n, h, w) = (2, 4, 6);
        let maps = ValidationMaps {
            images: (0..n * 3 * h * w).map(|i| (i % 7) as f32 / 7.0).collect(),
            disparities: (0..n * h * w).map(|i| i as f32).collect(),
            mask: Some((0..n * h * w).map(|i| (i % 2) as f32).collect()),
            offsets: Some((0..n * 2 * h * w).map(|i| i as f32 - 40.0).collect()),
        };
        let pictures = pictures(&maps, n, h, w);
        let tags: Vec<&str> = pictures.iter().map(|p| p.tag.as_str()).collect();
        assert_eq!(
            tags,
            [
                "val/0/image",
                "val/0/disparity",
                "val/0/mask",
                "val/0/offsets",
                "val/1/image",
                "val/1/disparity",
                "val/1/mask",
                "val/1/offsets"
            ]
        );
        for picture in &pictures {
            let decoded =
                image::load_from_memory_with_format(&picture.png, ImageFormat::Png).unwrap();
            assert_eq!(
                (decoded.width(), decoded.height()),
                (picture.width, picture.height)
            );
        }
        assert_eq!(pictures[3].height as usize, 2 * h);
        let frame = image::load_from_memory(&pictures[0].png).unwrap().to_rgb8();
        assert_eq!(
            frame.get_pixel(0, 0).0,
            [0, 109, 219],
            "values 0, 3/7 and 6/7"
        );
    }
}
