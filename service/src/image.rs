//! PNG files for the offline tools: reading camera images, writing label maps and overlays.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};

use semshare_proto::MAX_IMAGE_DIMENSION;

use crate::engine::{ImageViewError, Rgb8Image};

/// Colour of each class index (background, road, person, car, barrier, cycle), as in the
/// authors' code; classes beyond the table cycle through it.
pub const PALETTE: [[u8; 3]; 6] = [
    [0, 0, 0],
    [128, 64, 128],
    [220, 20, 60],
    [0, 0, 142],
    [153, 153, 153],
    [119, 11, 32],
];

/// Why a PNG could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum PngError {
    /// The file could not be opened or created.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file is not a decodable PNG.
    #[error("{path}: not a readable PNG: {source}")]
    Decode {
        /// The file.
        path: PathBuf,
        /// What the decoder reported.
        source: png::DecodingError,
    },
    /// The PNG is valid but not of the colour type and depth the reader takes.
    #[error("{path}: {color:?} at {depth:?}-bit is not supported; expected {expected}")]
    Unsupported {
        /// The file.
        path: PathBuf,
        /// The PNG's colour type.
        color: png::ColorType,
        /// The PNG's bit depth.
        depth: png::BitDepth,
        /// What the reader takes.
        expected: &'static str,
    },
    /// The PNG does not have the size of the image it belongs to.
    #[error("{path}: {width}×{height}, but its image is {expected_width}×{expected_height}")]
    WrongSize {
        /// The file.
        path: PathBuf,
        /// Columns in the PNG.
        width: u32,
        /// Rows in the PNG.
        height: u32,
        /// Columns expected.
        expected_width: usize,
        /// Rows expected.
        expected_height: usize,
    },
    /// The PNG is wider or taller than any camera image the engine takes.
    #[error("{path}: {width}×{height} exceeds the largest image side, {MAX_IMAGE_DIMENSION}")]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// Columns in the PNG header.
        width: u32,
        /// Rows in the PNG header.
        height: u32,
    },
    /// Encoding failed.
    #[error("{path}: cannot write PNG: {source}")]
    Encode {
        /// The file.
        path: PathBuf,
        /// What the encoder reported.
        source: png::EncodingError,
    },
}

/// An owned, tightly packed 8-bit RGB image.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `height · width · 3` bytes, row-major, RGB interleaved.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// A borrowed view for the engine.
    pub fn view(&self) -> Result<Rgb8Image<'_>, ImageViewError> {
        Rgb8Image::packed(&self.data, self.width, self.height)
    }
}

/// Reads an 8-bit RGB or RGBA PNG (alpha is dropped); any other format is an error naming it.
pub fn read_rgb_png(path: impl AsRef<Path>) -> Result<RgbImage, PngError> {
    let path = path.as_ref();
    decode_rgb_png(open_png(path)?, path)
}

/// `path` opened for one of the decoders.
fn open_png(path: &Path) -> Result<BufReader<File>, PngError> {
    File::open(path)
        .map(BufReader::new)
        .map_err(|source| PngError::Io {
            path: path.to_path_buf(),
            source,
        })
}

/// [`read_rgb_png`] of PNG bytes from any reader; `path` is only used in messages. Images
/// wider or taller than [`MAX_IMAGE_DIMENSION`] are refused before anything is allocated.
pub fn decode_rgb_png(
    input: impl std::io::BufRead + std::io::Seek,
    path: &Path,
) -> Result<RgbImage, PngError> {
    let decode_err = |source| PngError::Decode {
        path: path.to_path_buf(),
        source,
    };
    let mut reader = png::Decoder::new(input).read_info().map_err(decode_err)?;
    let (color, depth, width, height) = {
        let info = reader.info();
        (info.color_type, info.bit_depth, info.width, info.height)
    };
    if width > MAX_IMAGE_DIMENSION || height > MAX_IMAGE_DIMENSION {
        return Err(PngError::TooLarge {
            path: path.to_path_buf(),
            width,
            height,
        });
    }
    let channels = match (color, depth) {
        (png::ColorType::Rgb, png::BitDepth::Eight) => 3,
        (png::ColorType::Rgba, png::BitDepth::Eight) => 4,
        _ => {
            return Err(PngError::Unsupported {
                path: path.to_path_buf(),
                color,
                depth,
                expected: "8-bit RGB or RGBA",
            });
        }
    };
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| PngError::Unsupported {
            path: path.to_path_buf(),
            color,
            depth,
            expected: "8-bit RGB or RGBA",
        })?;
    let mut buf = vec![0u8; size];
    let frame = reader.next_frame(&mut buf).map_err(decode_err)?;
    let (width, height) = (frame.width as usize, frame.height as usize);
    let mut data = Vec::with_capacity(width * height * 3);
    for row in buf.chunks_exact(frame.line_size).take(height) {
        for px in row[..width * channels].chunks_exact(channels) {
            data.extend_from_slice(&px[..3]);
        }
    }
    Ok(RgbImage {
        width,
        height,
        data,
    })
}

/// Reads an 8-bit gray PNG of `width × height` pixels (a label map, an occlusion mask), row
/// after row; another type or size is an error naming it, found before the pixels are read.
pub fn read_gray_png(
    path: impl AsRef<Path>,
    width: usize,
    height: usize,
) -> Result<Vec<u8>, PngError> {
    let path = path.as_ref();
    decode_gray_png(open_png(path)?, path, width, height)
}

/// [`read_gray_png`] of PNG bytes from any reader; `path` is only used in messages.
pub fn decode_gray_png(
    input: impl std::io::BufRead + std::io::Seek,
    path: &Path,
    width: usize,
    height: usize,
) -> Result<Vec<u8>, PngError> {
    let decode_err = |source| PngError::Decode {
        path: path.to_path_buf(),
        source,
    };
    let mut decoder = png::Decoder::new(input);
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder.read_info().map_err(decode_err)?;
    let info = reader.info();
    let (color, depth) = (info.color_type, info.bit_depth);
    if color != png::ColorType::Grayscale || depth != png::BitDepth::Eight {
        return Err(PngError::Unsupported {
            path: path.to_path_buf(),
            color,
            depth,
            expected: "8-bit gray",
        });
    }
    if (info.width as usize, info.height as usize) != (width, height) {
        return Err(PngError::WrongSize {
            path: path.to_path_buf(),
            width: info.width,
            height: info.height,
            expected_width: width,
            expected_height: height,
        });
    }
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| PngError::TooLarge {
            path: path.to_path_buf(),
            width: info.width,
            height: info.height,
        })?;
    let mut buf = vec![0u8; size];
    let frame = reader.next_frame(&mut buf).map_err(decode_err)?;
    let mut out = Vec::with_capacity(width * height);
    for row in buf.chunks_exact(frame.line_size).take(height) {
        out.extend_from_slice(&row[..width]);
    }
    Ok(out)
}

fn write_png(
    path: &Path,
    width: usize,
    height: usize,
    color: png::ColorType,
    data: &[u8],
) -> Result<(), PngError> {
    let file = File::create(path).map_err(|source| PngError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let encode_err = |source| PngError::Encode {
        path: path.to_path_buf(),
        source,
    };
    let mut encoder = png::Encoder::new(BufWriter::new(file), width as u32, height as u32);
    encoder.set_color(color);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(encode_err)?;
    writer.write_image_data(data).map_err(encode_err)?;
    writer.finish().map_err(encode_err)
}

/// Writes an 8-bit grayscale PNG whose values are class indices.
pub fn write_label_png(
    path: impl AsRef<Path>,
    labels: &[u8],
    width: usize,
    height: usize,
) -> Result<(), PngError> {
    assert_eq!(
        labels.len(),
        width * height,
        "label map does not fit {width}×{height}"
    );
    write_png(
        path.as_ref(),
        width,
        height,
        png::ColorType::Grayscale,
        labels,
    )
}

/// Blends the class colours over the image, half and half, and writes an RGB PNG.
pub fn write_overlay_png(
    path: impl AsRef<Path>,
    image: &RgbImage,
    labels: &[u8],
) -> Result<(), PngError> {
    let overlay = overlay(image, labels);
    write_png(
        path.as_ref(),
        image.width,
        image.height,
        png::ColorType::Rgb,
        &overlay,
    )
}

/// The image with each pixel blended half and half with its class colour.
pub fn overlay(image: &RgbImage, labels: &[u8]) -> Vec<u8> {
    assert_eq!(
        labels.len(),
        image.width * image.height,
        "label map does not fit the image"
    );
    image
        .data
        .chunks_exact(3)
        .zip(labels)
        .flat_map(|(px, &label)| {
            let colour = PALETTE[label as usize % PALETTE.len()];
            [0, 1, 2].map(|c| ((px[c] as u16 + colour[c] as u16) / 2) as u8)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgba_png_round_trips_to_rgb_and_gray_is_rejected() {
        let dir = std::env::temp_dir().join(format!("semshare-png-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let rgba: Vec<u8> = (0..2 * 3 * 4).map(|i| i as u8 * 10).collect();
        let path = dir.join("rgba.png");
        write_png(&path, 3, 2, png::ColorType::Rgba, &rgba).unwrap();
        let img = read_rgb_png(&path).unwrap();
        assert_eq!((img.width, img.height), (3, 2));
        let expected: Vec<u8> = rgba.chunks(4).flat_map(|p| p[..3].to_vec()).collect();
        assert_eq!(img.data, expected);

        let gray = dir.join("labels.png");
        write_label_png(&gray, &[0, 1, 2, 3, 4, 5], 3, 2).unwrap();
        let err = read_rgb_png(&gray).unwrap_err().to_string();
        assert!(
            err.contains("Grayscale") && err.contains("labels.png"),
            "{err}"
        );

        let missing = read_rgb_png(dir.join("missing.png"))
            .unwrap_err()
            .to_string();
        assert!(missing.contains("missing.png"), "{missing}");
        std::fs::write(dir.join("junk.png"), b"not a png").unwrap();
        assert!(matches!(
            read_rgb_png(dir.join("junk.png")),
            Err(PngError::Decode { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn gray_png_reads_back_its_labels_and_refuses_other_types_and_sizes() {
        let dir = std::env::temp_dir().join(format!("semshare-gray-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let gray = dir.join("labels.png");
        write_label_png(&gray, &[0, 1, 2, 3, 4, 5], 3, 2).unwrap();
        assert_eq!(read_gray_png(&gray, 3, 2).unwrap(), vec![0, 1, 2, 3, 4, 5]);
        let wrong = read_gray_png(&gray, 2, 3).unwrap_err().to_string();
        assert!(wrong.contains("3×2, but its image is 2×3"), "{wrong}");
        let rgb = dir.join("rgb.png");
        write_png(&rgb, 3, 2, png::ColorType::Rgb, &[7; 18]).unwrap();
        let err = read_gray_png(&rgb, 3, 2).unwrap_err().to_string();
        assert!(
            err.contains("Rgb") && err.contains("expected 8-bit gray"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn overlay_blends_half_and_half() {
        let image = RgbImage {
            width: 2,
            height: 1,
            data: vec![255, 255, 255, 0, 0, 0],
        };
        assert_eq!(overlay(&image, &[0, 1]), vec![127, 127, 127, 64, 32, 64]);
    }
}
