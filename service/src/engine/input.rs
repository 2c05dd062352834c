//! Borrowed camera images, the engine's input.

/// An interleaved 8-bit RGB image borrowed in place (e.g. a view into a shared-memory sample):
/// pixel `(x, y)` channel `c` is at `data[y * row_stride + 3 * x + c]`.
#[derive(Clone, Copy, Debug)]
pub struct Rgb8Image<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
    row_stride: usize,
}

/// A borrowed image's dimensions do not fit its bytes.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ImageViewError {
    /// Width or height is zero.
    #[error("image is empty ({width}×{height})")]
    Empty {
        /// Columns.
        width: usize,
        /// Rows.
        height: usize,
    },
    /// The row stride is shorter than a row of pixels.
    #[error("row stride {row_stride} B is less than 3·width = {min} B")]
    StrideTooSmall {
        /// Bytes between rows.
        row_stride: usize,
        /// Bytes a row needs.
        min: usize,
    },
    /// The buffer ends before the last row.
    #[error(
        "image of {width}×{height} with row stride {row_stride} B needs {needed} B, buffer has {len} B"
    )]
    BufferTooShort {
        /// Columns.
        width: usize,
        /// Rows.
        height: usize,
        /// Bytes between rows.
        row_stride: usize,
        /// Bytes needed.
        needed: usize,
        /// Bytes present.
        len: usize,
    },
}

impl<'a> Rgb8Image<'a> {
    /// Wraps `data` after checking that `height` rows of `width` pixels, `row_stride` bytes
    /// apart, fit in it.
    pub fn new(
        data: &'a [u8],
        width: usize,
        height: usize,
        row_stride: usize,
    ) -> Result<Rgb8Image<'a>, ImageViewError> {
        if width == 0 || height == 0 {
            return Err(ImageViewError::Empty { width, height });
        }
        let min = width
            .checked_mul(3)
            .ok_or(ImageViewError::Empty { width, height })?;
        if row_stride < min {
            return Err(ImageViewError::StrideTooSmall { row_stride, min });
        }
        let needed = (height - 1)
            .checked_mul(row_stride)
            .and_then(|v| v.checked_add(min));
        match needed {
            Some(needed) if needed <= data.len() => Ok(Rgb8Image {
                data,
                width,
                height,
                row_stride,
            }),
            _ => Err(ImageViewError::BufferTooShort {
                width,
                height,
                row_stride,
                needed: needed.unwrap_or(usize::MAX),
                len: data.len(),
            }),
        }
    }

    /// A tightly packed image (`row_stride = 3 · width`).
    pub fn packed(
        data: &'a [u8],
        width: usize,
        height: usize,
    ) -> Result<Rgb8Image<'a>, ImageViewError> {
        Rgb8Image::new(data, width, height, width.saturating_mul(3))
    }

    /// The bytes, starting at the first pixel.
    pub fn data(&self) -> &'a [u8] {
        self.data
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Rows.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Bytes between the starts of consecutive rows.
    pub fn row_stride(&self) -> usize {
        self.row_stride
    }

    /// The three bytes of pixel `(x, y)`.
    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let i = y * self.row_stride + 3 * x;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validates_dimensions_against_the_buffer() {
        let data = [0u8; 3 * 4 * 2 + 2];
        assert!(Rgb8Image::packed(&data, 4, 2).is_ok());
        assert!(Rgb8Image::new(&data, 4, 2, 13).is_ok());
        assert_eq!(
            Rgb8Image::new(&data, 4, 2, 11).unwrap_err(),
            ImageViewError::StrideTooSmall {
                row_stride: 11,
                min: 12
            }
        );
        assert!(matches!(
            Rgb8Image::new(&data, 4, 3, 12),
            Err(ImageViewError::BufferTooShort {
                needed: 36,
                len: 26,
                ..
            })
        ));
        assert!(matches!(
            Rgb8Image::packed(&data, 0, 2),
            Err(ImageViewError::Empty { .. })
        ));
        assert!(matches!(
            Rgb8Image::new(&data, usize::MAX, 1, usize::MAX),
            Err(ImageViewError::Empty { .. })
        ));
    }
}
