//! File formats of an export: 8-bit PNG (RGB and gray), Middlebury `.flo` and little-endian PFM.
//!
//! - `.flo`: the float `202021.25` (bytes `PIEH`), width `i32`, height `i32`, then rows top to
//!   bottom of interleaved `(u, v)` `f32`, all little-endian. Components above 1e9 mean unknown.
//! - `.pfm`: the text header `Pf\n<width> <height>\n-1.0\n` (the negative scale marks
//!   little-endian), then one `f32` per pixel with rows **bottom to top**, as the format
//!   defines (OpenCV, imageio and numpy readers all follow it).

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// The `.flo` magic number.
pub const FLO_MAGIC: f32 = 202_021.25;

/// A file of an export could not be written or read back.
#[derive(Debug, thiserror::Error)]
pub enum SimFileError {
    /// Creating, writing or reading the file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The PNG encoder or decoder failed.
    #[error("{path}: {reason}")]
    Png {
        /// The file.
        path: PathBuf,
        /// The codec's message.
        reason: String,
    },
    /// The file is not in the format its extension says, or its size is inconsistent.
    #[error("{path}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SimFileError + '_ {
    move |source| SimFileError::Io {
        path: path.to_owned(),
        source,
    }
}

fn png_error(path: &Path) -> impl FnOnce(png::EncodingError) -> SimFileError + '_ {
    move |error| SimFileError::Png {
        path: path.to_owned(),
        reason: error.to_string(),
    }
}

fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Result<(), SimFileError> {
    let file = File::create(path).map_err(io(path))?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), width, height);
    encoder.set_color(color);
    encoder.set_depth(depth);
    encoder.set_compression(png::Compression::Fast);
    let mut writer = encoder.write_header().map_err(png_error(path))?;
    writer.write_image_data(data).map_err(png_error(path))?;
    writer.finish().map_err(png_error(path))
}

/// Writes packed 8-bit RGB.
pub fn write_rgb_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), SimFileError> {
    write_png(
        path,
        width,
        height,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        rgb,
    )
}

/// Writes 8-bit gray (label maps hold class indices).
pub fn write_gray_png(
    path: &Path,
    width: u32,
    height: u32,
    gray: &[u8],
) -> Result<(), SimFileError> {
    write_png(
        path,
        width,
        height,
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        gray,
    )
}

/// An 8-bit PNG read back: its channels (1 gray, 3 RGB) and packed bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct PngImage {
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
    /// Channels per pixel.
    pub channels: usize,
    /// Packed bytes, rows top to bottom.
    pub data: Vec<u8>,
}

/// Reads an 8-bit gray or RGB PNG.
pub fn read_png(path: &Path) -> Result<PngImage, SimFileError> {
    let file = File::open(path).map_err(io(path))?;
    let decoder = png::Decoder::new(BufReader::new(file));
    let decode = |error: png::DecodingError| SimFileError::Png {
        path: path.to_owned(),
        reason: error.to_string(),
    };
    let mut reader = decoder.read_info().map_err(decode)?;
    let mut data = vec![0; reader.output_buffer_size().unwrap_or(0)];
    let info = reader.next_frame(&mut data).map_err(decode)?;
    let channels = match (info.color_type, info.bit_depth) {
        (png::ColorType::Grayscale, png::BitDepth::Eight) => 1,
        (png::ColorType::Rgb, png::BitDepth::Eight) => 3,
        other => {
            return Err(SimFileError::Format {
                path: path.to_owned(),
                reason: format!("{other:?} is not 8-bit gray or RGB"),
            });
        }
    };
    data.truncate(info.buffer_size());
    Ok(PngImage {
        width: info.width,
        height: info.height,
        channels,
        data,
    })
}

/// Writes a Middlebury `.flo` file.
pub fn write_flo(
    path: &Path,
    width: u32,
    height: u32,
    flow: &[[f32; 2]],
) -> Result<(), SimFileError> {
    assert_eq!(flow.len(), width as usize * height as usize, "flow size");
    let mut bytes = Vec::with_capacity(12 + flow.len() * 8);
    bytes.extend_from_slice(&FLO_MAGIC.to_le_bytes());
    bytes.extend_from_slice(&(width as i32).to_le_bytes());
    bytes.extend_from_slice(&(height as i32).to_le_bytes());
    for [u, v] in flow {
        bytes.extend_from_slice(&u.to_le_bytes());
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, bytes).map_err(io(path))
}

fn read_all(path: &Path) -> Result<Vec<u8>, SimFileError> {
    let mut bytes = Vec::new();
    File::open(path)
        .and_then(|mut file| file.read_to_end(&mut bytes))
        .map_err(io(path))?;
    Ok(bytes)
}

fn format_error(path: &Path, reason: impl Into<String>) -> SimFileError {
    SimFileError::Format {
        path: path.to_owned(),
        reason: reason.into(),
    }
}

fn f32_at(bytes: &[u8], offset: usize) -> f32 {
    f32::from_le_bytes(bytes[offset..offset + 4].try_into().expect("4 bytes"))
}

/// Reads a Middlebury `.flo` file: width, height and the `(u, v)` rows.
pub fn read_flo(path: &Path) -> Result<(u32, u32, Vec<[f32; 2]>), SimFileError> {
    let bytes = read_all(path)?;
    if bytes.len() < 12 || f32_at(&bytes, 0) != FLO_MAGIC {
        return Err(format_error(path, "no .flo magic 202021.25"));
    }
    let width = i32::from_le_bytes(bytes[4..8].try_into().expect("4 bytes"));
    let height = i32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    let (Ok(width), Ok(height)) = (u32::try_from(width), u32::try_from(height)) else {
        return Err(format_error(
            path,
            format!("negative size {width}x{height}"),
        ));
    };
    let n = width as usize * height as usize;
    if bytes.len() != 12 + 8 * n {
        return Err(format_error(
            path,
            format!("{} bytes for a {width}x{height} flow", bytes.len()),
        ));
    }
    let flow = (0..n)
        .map(|i| [f32_at(&bytes, 12 + 8 * i), f32_at(&bytes, 16 + 8 * i)])
        .collect();
    Ok((width, height, flow))
}

/// Writes a little-endian PFM of one channel, `values` given rows top to bottom.
pub fn write_pfm(path: &Path, width: u32, height: u32, values: &[f32]) -> Result<(), SimFileError> {
    assert_eq!(values.len(), width as usize * height as usize, "depth size");
    let file = File::create(path).map_err(io(path))?;
    let mut out = BufWriter::new(file);
    let mut write = || -> std::io::Result<()> {
        write!(out, "Pf\n{width} {height}\n-1.0\n")?;
        for row in values.chunks_exact(width as usize).rev() {
            for value in row {
                out.write_all(&value.to_le_bytes())?;
            }
        }
        out.flush()
    };
    write().map_err(io(path))
}

/// Reads a one-channel little-endian PFM: width, height and values rows top to bottom.
pub fn read_pfm(path: &Path) -> Result<(u32, u32, Vec<f32>), SimFileError> {
    let bytes = read_all(path)?;
    let mut fields = Vec::new();
    let mut start = 0;
    // Three header lines: "Pf", "W H", scale.
    for (i, &byte) in bytes.iter().enumerate() {
        if byte == b'\n' {
            fields.push(String::from_utf8_lossy(&bytes[start..i]).into_owned());
            start = i + 1;
            if fields.len() == 3 {
                break;
            }
        }
    }
    let malformed = || format_error(path, "not a one-channel little-endian PFM");
    if fields.len() != 3 || fields[0] != "Pf" || !fields[2].starts_with('-') {
        return Err(malformed());
    }
    let size: Vec<u32> = fields[1]
        .split_whitespace()
        .map(|v| v.parse().map_err(|_| malformed()))
        .collect::<Result<_, _>>()?;
    let [width, height] = size[..] else {
        return Err(malformed());
    };
    let n = width as usize * height as usize;
    if bytes.len() != start + 4 * n {
        return Err(format_error(
            path,
            format!("{} bytes for {width}x{height}", bytes.len()),
        ));
    }
    let mut values = Vec::with_capacity(n);
    for row in (0..height as usize).rev() {
        for col in 0..width as usize {
            values.push(f32_at(&bytes, start + 4 * (row * width as usize + col)));
        }
    }
    Ok((width, height, values))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flo_and_pfm_round_trip() {
        let dir = std::env::temp_dir().join(format!("semshare-sim-formats-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let flow: Vec<[f32; 2]> = (0..6).map(|i| [i as f32, -(i as f32) * 0.5]).collect();
        let path = dir.join("a.flo");
        write_flo(&path, 3, 2, &flow).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..4], b"PIEH");
        assert_eq!(read_flo(&path).unwrap(), (3, 2, flow));

        let depth = vec![1.0, 2.0, 3.0, 4.0, f32::INFINITY, 6.0];
        let path = dir.join("a.pfm");
        write_pfm(&path, 3, 2, &depth).unwrap();
        let (w, h, back) = read_pfm(&path).unwrap();
        assert_eq!((w, h), (3, 2));
        assert_eq!(back, depth);
        // Bottom row first on disk.
        let bytes = std::fs::read(&path).unwrap();
        let header = b"Pf\n3 2\n-1.0\n".len();
        assert_eq!(f32_at(&bytes, header), 4.0);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
