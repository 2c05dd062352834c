//! Middlebury `.flo` optical flow files: the magic `202021.25` (f32), width and height (i32),
//! then `height` rows of `width` interleaved `(u, v)` f32 values, all little-endian.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// The tag every `.flo` file starts with.
pub const FLO_MAGIC: f32 = 202021.25;

/// Why a `.flo` file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum FloError {
    /// The file could not be opened, created, read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file does not start with the `.flo` magic.
    #[error("{path}: not a .flo file (magic {found})")]
    Magic {
        /// The file.
        path: PathBuf,
        /// The first four bytes as f32.
        found: f32,
    },
    /// The header's size is negative, zero, or does not match the data.
    #[error("{path}: bad size {width}×{height}")]
    Size {
        /// The file.
        path: PathBuf,
        /// Width from the header (or the caller).
        width: i64,
        /// Height from the header (or the caller).
        height: i64,
    },
}

/// A flow field read from a `.flo` file.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowField {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `height · width` pixels of `(u, v)`, row-major.
    pub uv: Vec<f32>,
}

/// Writes `uv` (`height · width` pixels of `(u, v)`) as a `.flo` file.
pub fn write_flo(
    path: impl AsRef<Path>,
    uv: &[f32],
    width: usize,
    height: usize,
) -> Result<(), FloError> {
    let path = path.as_ref();
    let size_error = || FloError::Size {
        path: path.to_path_buf(),
        width: width as i64,
        height: height as i64,
    };
    let (w, h) = (
        i32::try_from(width).map_err(|_| size_error())?,
        i32::try_from(height).map_err(|_| size_error())?,
    );
    if width == 0 || height == 0 || uv.len() != width * height * 2 {
        return Err(size_error());
    }
    let io = |source| FloError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut out = BufWriter::new(File::create(path).map_err(io)?);
    out.write_all(&FLO_MAGIC.to_le_bytes()).map_err(io)?;
    out.write_all(&w.to_le_bytes()).map_err(io)?;
    out.write_all(&h.to_le_bytes()).map_err(io)?;
    for v in uv {
        out.write_all(&v.to_le_bytes()).map_err(io)?;
    }
    out.flush().map_err(io)
}

/// Reads a `.flo` file.
pub fn read_flo(path: impl AsRef<Path>) -> Result<FlowField, FloError> {
    let path = path.as_ref();
    let io = |source| FloError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut bytes = Vec::new();
    BufReader::new(File::open(path).map_err(io)?)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    let word = |i: usize| -> Option<[u8; 4]> { bytes.get(4 * i..4 * i + 4)?.try_into().ok() };
    let magic = word(0).map(f32::from_le_bytes).unwrap_or(f32::NAN);
    if magic != FLO_MAGIC {
        return Err(FloError::Magic {
            path: path.to_path_buf(),
            found: magic,
        });
    }
    let width = i64::from(word(1).map(i32::from_le_bytes).unwrap_or(-1));
    let height = i64::from(word(2).map(i32::from_le_bytes).unwrap_or(-1));
    let expected = (width > 0 && height > 0).then(|| 12 + 8 * width as usize * height as usize);
    if expected != Some(bytes.len()) {
        return Err(FloError::Size {
            path: path.to_path_buf(),
            width,
            height,
        });
    }
    let uv = bytes[12..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().expect("4-byte chunks")))
        .collect();
    Ok(FlowField {
        width: width as usize,
        height: height as usize,
        uv,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("semshare-flo-{name}-{}.flo", std::process::id()))
    }

    #[test]
    fn round_trips_and_has_the_middlebury_layout() {
        let path = temp("round-trip");
        let uv = [1.5, -2.0, 0.25, 3.0, -0.5, 7.0];
        write_flo(&path, &uv, 3, 1).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(bytes.len(), 12 + 24);
        assert_eq!(&bytes[..4], b"PIEH", "202021.25 as f32 LE spells PIEH");
        assert_eq!(i32::from_le_bytes(bytes[4..8].try_into().unwrap()), 3);
        assert_eq!(i32::from_le_bytes(bytes[8..12].try_into().unwrap()), 1);
        let field = read_flo(&path).unwrap();
        assert_eq!((field.width, field.height), (3, 1));
        assert_eq!(field.uv, uv);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn rejects_bad_files_and_sizes() {
        let path = temp("bad");
        assert!(matches!(
            write_flo(&path, &[0.0; 3], 1, 2),
            Err(FloError::Size { .. })
        ));
        std::fs::write(&path, b"not a flow file").unwrap();
        assert!(matches!(read_flo(&path), Err(FloError::Magic { .. })));
        let mut truncated = FLO_MAGIC.to_le_bytes().to_vec();
        truncated.extend(2i32.to_le_bytes());
        truncated.extend(2i32.to_le_bytes());
        truncated.extend([0u8; 8]);
        std::fs::write(&path, &truncated).unwrap();
        assert!(matches!(read_flo(&path), Err(FloError::Size { .. })));
        std::fs::remove_file(&path).unwrap();
    }
}
