//! Frame sources for `publish` and `bench`: PNG pair folders and a generated moving pattern;
//! PNG writing for overlays.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use semshare_client::proto::PixelFormat;
pub use semshare_client::proto::color::rgb_to_ycbcr;

/// `WIDTHxHEIGHT`, e.g. `960x604`.
pub fn parse_size(text: &str) -> Result<(u32, u32), String> {
    let (width, height) = text
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{text:?} is not WIDTHxHEIGHT"))?;
    let parse = |value: &str| {
        value
            .parse::<u32>()
            .ok()
            .filter(|&v| (1..=8192).contains(&v))
            .ok_or_else(|| format!("{value:?} in {text:?} is not a size between 1 and 8192"))
    };
    Ok((parse(width)?, parse(height)?))
}

/// A decoded 8-bit RGB image, rows packed.
#[derive(Clone, Debug)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u8>,
}

/// Reads an 8-bit RGB or RGBA PNG (alpha dropped); anything else is an error naming the file.
pub fn read_rgb_png(path: &Path) -> Result<RgbImage> {
    let file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder
        .read_info()
        .with_context(|| format!("{} is not a readable PNG", path.display()))?;
    let (color, depth) = reader.output_color_type();
    if depth != png::BitDepth::Eight || !matches!(color, png::ColorType::Rgb | png::ColorType::Rgba)
    {
        bail!(
            "{} is a {depth:?}-bit {color:?} PNG; only 8-bit RGB or RGBA PNGs are supported",
            path.display()
        );
    }
    let size = reader
        .output_buffer_size()
        .with_context(|| format!("{} is too large", path.display()))?;
    let mut buffer = vec![0; size];
    let info = reader
        .next_frame(&mut buffer)
        .with_context(|| format!("cannot decode {}", path.display()))?;
    let channels = if color == png::ColorType::Rgba { 4 } else { 3 };
    let (width, height) = (info.width, info.height);
    let mut pixels = Vec::with_capacity(width as usize * height as usize * 3);
    for row in buffer.chunks_exact(info.line_size).take(height as usize) {
        for pixel in row[..width as usize * channels].chunks_exact(channels) {
            pixels.extend_from_slice(&pixel[..3]);
        }
    }
    Ok(RgbImage {
        width,
        height,
        pixels,
    })
}

/// Writes packed 8-bit RGB `pixels` as a PNG.
pub fn write_rgb_png(path: &Path, width: u32, height: u32, pixels: &[u8]) -> Result<()> {
    let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(pixels)?;
    writer.finish()?;
    Ok(())
}

/// The `NNNN_120.png` / `NNNN_60.png` pairs of `dir`, in name order; every file checked.
pub fn load_pair_folder(dir: &Path) -> Result<Vec<[RgbImage; 2]>> {
    ensure!(dir.is_dir(), "{} is not a directory", dir.display());
    let mut stems: Vec<String> = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))? {
        let name = entry?.file_name().to_string_lossy().into_owned();
        if let Some(stem) = name.strip_suffix("_120.png") {
            stems.push(stem.to_owned());
        }
    }
    stems.sort();
    ensure!(
        !stems.is_empty(),
        "{} holds no NNNN_120.png / NNNN_60.png pairs",
        dir.display()
    );
    let mut pairs = Vec::with_capacity(stems.len());
    for stem in &stems {
        let path = |suffix: &str| -> PathBuf { dir.join(format!("{stem}_{suffix}.png")) };
        ensure!(
            path("60").is_file(),
            "{} has no partner {}",
            path("120").display(),
            path("60").display()
        );
        let pair = [read_rgb_png(&path("120"))?, read_rgb_png(&path("60"))?];
        if let Some(first) = pairs.first() {
            let first: &[RgbImage; 2] = first;
            for (camera, (image, reference)) in pair.iter().zip(first).enumerate() {
                ensure!(
                    (image.width, image.height) == (reference.width, reference.height),
                    "{} is {}x{}, the first pair's is {}x{}",
                    path(["120", "60"][camera]).display(),
                    image.width,
                    image.height,
                    reference.width,
                    reference.height
                );
            }
        }
        pairs.push(pair);
    }
    Ok(pairs)
}

/// R, G, B of pixel `(x, y)` of the test pattern at frame `frame`: diagonal colour bands
/// moving right, with a bright square crossing the image.
pub fn pattern_rgb(width: u32, height: u32, frame: u64, x: usize, y: usize) -> [u8; 3] {
    let shift = (frame * 4) as usize;
    let square = (height as usize / 4).max(1);
    let square_x = (frame as usize * 7) % (width as usize).max(1);
    let square_y = height as usize / 2 - square / 2;
    if (square_x..square_x + square).contains(&x) && (square_y..square_y + square).contains(&y) {
        return [255; 3];
    }
    let band = (x + y + (width as usize) * 4 - shift % ((width as usize) * 4)) / 16;
    [
        (band * 40) as u8,
        (band * 90 + y) as u8,
        (band * 150 + x) as u8,
    ]
}

/// Packed 8-bit RGB `rgb` of `width × height` as the packed bytes of `format`: RGB8 as is,
/// BGR8 with R and B swapped, NV12 through [`rgb_to_ycbcr`] (BT.601 limited range) with each
/// 2×2 block's Cb, Cr taken from its top-left pixel, where the daemon reads them.
///
/// # Panics
/// If `rgb` is not `3·width·height` bytes, or for NV12 if a size is odd.
pub fn encode_packed(rgb: &[u8], width: u32, height: u32, format: PixelFormat) -> Vec<u8> {
    let (width, height) = (width as usize, height as usize);
    assert_eq!(rgb.len(), 3 * width * height, "not a packed RGB image");
    match format {
        PixelFormat::Rgb8 => rgb.to_vec(),
        PixelFormat::Bgr8 => rgb
            .chunks_exact(3)
            .flat_map(|px| [px[2], px[1], px[0]])
            .collect(),
        PixelFormat::Nv12 => {
            assert!(
                width.is_multiple_of(2) && height.is_multiple_of(2),
                "NV12 needs even sizes, not {width}x{height}"
            );
            let pixel = |x: usize, y: usize| {
                let i = 3 * (y * width + x);
                [rgb[i], rgb[i + 1], rgb[i + 2]]
            };
            let mut out = Vec::with_capacity(width * height * 3 / 2);
            out.extend(
                rgb.chunks_exact(3)
                    .map(|px| rgb_to_ycbcr([px[0], px[1], px[2]])[0]),
            );
            for y in (0..height).step_by(2) {
                for x in (0..width).step_by(2) {
                    let [_, cb, cr] = rgb_to_ycbcr(pixel(x, y));
                    out.extend([cb, cr]);
                }
            }
            out
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use semshare_client::proto::color::ycbcr_to_rgb;

    #[test]
    fn bgr8_swaps_red_and_blue() {
        let rgb = [1, 2, 3, 4, 5, 6];
        assert_eq!(
            encode_packed(&rgb, 2, 1, PixelFormat::Bgr8),
            [3, 2, 1, 6, 5, 4]
        );
        assert_eq!(encode_packed(&rgb, 1, 2, PixelFormat::Rgb8), rgb);
    }

    #[test]
    fn nv12_has_a_y_plane_then_one_chroma_pair_per_block() {
        // 4×2: a red 2×2 block, then a block whose top-left pixel is blue.
        let red = [255, 0, 0];
        let blue = [0, 0, 255];
        let grey = [128, 128, 128];
        let rows = [[red, red, blue, grey], [red, red, grey, grey]];
        let rgb: Vec<u8> = rows.iter().flatten().flatten().copied().collect();
        let nv12 = encode_packed(&rgb, 4, 2, PixelFormat::Nv12);
        assert_eq!(nv12.len(), 4 * 2 + 4);
        let luma: Vec<u8> = rows
            .iter()
            .flatten()
            .map(|&px| rgb_to_ycbcr(px)[0])
            .collect();
        assert_eq!(&nv12[..8], &luma[..]);
        assert_eq!(&nv12[8..10], &rgb_to_ycbcr(red)[1..]);
        assert_eq!(&nv12[10..12], &rgb_to_ycbcr(blue)[1..]);
        // Decoding the red block gives red back within 8-bit rounding.
        let decoded = ycbcr_to_rgb(nv12[4], nv12[8], nv12[9]);
        for (value, expected) in decoded.iter().zip([255.0, 0.0, 0.0]) {
            assert!((value - expected).abs() < 1.5, "{decoded:?}");
        }
    }
}
