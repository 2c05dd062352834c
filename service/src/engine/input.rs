//! Borrowed camera images, the engine's input.

use semshare_image::PixelFormat;
use semshare_image::color::ycbcr_to_rgb;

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
    /// An NV12 image has an odd width or height (its chroma covers 2×2 pixels).
    #[error("NV12 image {width}×{height} needs even width and height")]
    OddNv12Dimensions {
        /// Columns.
        width: usize,
        /// Rows.
        height: usize,
    },
    /// The row stride is shorter than a row of pixels.
    #[error("row stride {row_stride} B is less than the {min} B a row needs")]
    StrideTooSmall {
        /// Bytes between rows.
        row_stride: usize,
        /// Bytes a row needs.
        min: usize,
    },
    /// The buffer ends before the last row (of the last plane, for NV12).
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
        check_fits(data.len(), PixelFormat::Rgb8, width, height, row_stride)?;
        Ok(Rgb8Image {
            data,
            width,
            height,
            row_stride,
        })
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

/// Checks that an image of `format`, `width × height` pixels with rows `row_stride` bytes
/// apart, fits in `len` bytes: [`PixelFormat::stored_rows`] rows, the last of them only as
/// long as its pixels ([`PixelFormat::min_row_stride`]), so a tightly packed buffer fits.
fn check_fits(
    len: usize,
    format: PixelFormat,
    width: usize,
    height: usize,
    row_stride: usize,
) -> Result<(), ImageViewError> {
    if width == 0 || height == 0 {
        return Err(ImageViewError::Empty { width, height });
    }
    if format.needs_even_dimensions() && !(width.is_multiple_of(2) && height.is_multiple_of(2)) {
        return Err(ImageViewError::OddNv12Dimensions { width, height });
    }
    let too_short = || ImageViewError::BufferTooShort {
        width,
        height,
        row_stride,
        needed: usize::MAX,
        len,
    };
    let (Ok(columns), Ok(rows)) = (u32::try_from(width), u32::try_from(height)) else {
        return Err(too_short());
    };
    let min = usize::try_from(format.min_row_stride(columns)).map_err(|_| too_short())?;
    if row_stride < min {
        return Err(ImageViewError::StrideTooSmall { row_stride, min });
    }
    let stored_rows = usize::try_from(format.stored_rows(rows)).map_err(|_| too_short())?;
    let needed = (stored_rows - 1)
        .checked_mul(row_stride)
        .and_then(|v| v.checked_add(min));
    match needed {
        Some(needed) if needed <= len => Ok(()),
        _ => Err(ImageViewError::BufferTooShort {
            width,
            height,
            row_stride,
            needed: needed.unwrap_or(usize::MAX),
            len,
        }),
    }
}

/// A camera image in any [`PixelFormat`], borrowed in place (e.g. a view into a shared-memory
/// sample) and checked to fit its bytes; the engine converts its pixels as it reads them, never
/// into a copy. The bytes are laid out as [`PixelFormat`] defines (rows, planes, stride); NV12's
/// colours are [`semshare_image::color`]'s: BT.601 limited range, one chroma sample per 2×2
/// block, co-sited with the block's top-left pixel (read nearest, not interpolated).
#[derive(Clone, Copy, Debug)]
pub struct CameraImage<'a> {
    format: PixelFormat,
    data: &'a [u8],
    width: usize,
    height: usize,
    row_stride: usize,
}

impl<'a> CameraImage<'a> {
    /// Wraps `data` after checking that an image of `format`, `width × height` pixels with rows
    /// `row_stride` bytes apart (every plane's) fits in it, and that NV12 dimensions are even.
    pub fn new(
        format: PixelFormat,
        data: &'a [u8],
        width: usize,
        height: usize,
        row_stride: usize,
    ) -> Result<CameraImage<'a>, ImageViewError> {
        check_fits(data.len(), format, width, height, row_stride)?;
        Ok(CameraImage {
            format,
            data,
            width,
            height,
            row_stride,
        })
    }

    /// A tightly packed image (`row_stride` = the format's bytes per row: `3 · width` or
    /// `width`).
    pub fn packed(
        format: PixelFormat,
        data: &'a [u8],
        width: usize,
        height: usize,
    ) -> Result<CameraImage<'a>, ImageViewError> {
        let row_stride = u32::try_from(width)
            .ok()
            .and_then(|width| usize::try_from(format.min_row_stride(width)).ok())
            .unwrap_or(usize::MAX);
        CameraImage::new(format, data, width, height, row_stride)
    }

    /// How the bytes encode pixels.
    pub fn format(&self) -> PixelFormat {
        self.format
    }

    /// The bytes, starting at the first pixel (the first Y sample, for NV12).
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

    /// Bytes between the starts of consecutive rows (of every plane).
    pub fn row_stride(&self) -> usize {
        self.row_stride
    }

    /// R, G, B of pixel `(x, y)` in `[0, 255]`: the bytes for RGB8 and BGR8, the colour matrix of
    /// [`semshare_image::color::ycbcr_to_rgb`] for NV12. The plain per-pixel definition the
    /// engine's converting loaders are tested against.
    ///
    /// # Panics
    /// If `(x, y)` is outside the image.
    pub fn rgb(&self, x: usize, y: usize) -> [f32; 3] {
        assert!(
            x < self.width && y < self.height,
            "pixel ({x}, {y}) is outside the image"
        );
        let stride = self.row_stride;
        match self.format {
            PixelFormat::Rgb8 => {
                let i = y * stride + 3 * x;
                [self.data[i], self.data[i + 1], self.data[i + 2]].map(f32::from)
            }
            PixelFormat::Bgr8 => {
                let i = y * stride + 3 * x;
                [self.data[i + 2], self.data[i + 1], self.data[i]].map(f32::from)
            }
            PixelFormat::Nv12 => {
                let chroma = (self.height + y / 2) * stride + 2 * (x / 2);
                ycbcr_to_rgb(
                    self.data[y * stride + x],
                    self.data[chroma],
                    self.data[chroma + 1],
                )
            }
        }
    }
}

impl<'a> From<Rgb8Image<'a>> for CameraImage<'a> {
    fn from(image: Rgb8Image<'a>) -> CameraImage<'a> {
        CameraImage {
            format: PixelFormat::Rgb8,
            data: image.data,
            width: image.width,
            height: image.height,
            row_stride: image.row_stride,
        }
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
        // Too wide for any buffer: no size arithmetic overflows on the way.
        assert!(matches!(
            Rgb8Image::new(&data, usize::MAX, 1, usize::MAX),
            Err(ImageViewError::BufferTooShort {
                needed: usize::MAX,
                ..
            })
        ));
    }

    #[test]
    fn camera_images_validate_each_format() {
        let data = [0u8; 3 * 4 * 2 + 2];
        for format in [PixelFormat::Rgb8, PixelFormat::Bgr8] {
            assert!(CameraImage::packed(format, &data, 4, 2).is_ok());
            assert!(CameraImage::new(format, &data, 4, 2, 13).is_ok());
            assert_eq!(
                CameraImage::new(format, &data, 4, 2, 11).unwrap_err(),
                ImageViewError::StrideTooSmall {
                    row_stride: 11,
                    min: 12
                }
            );
        }
        // NV12 4×4: 4 Y rows and 2 chroma rows of ≥ 4 B; the last row needs only its pixels.
        let nv12 = [0u8; 6 * 5];
        assert!(CameraImage::packed(PixelFormat::Nv12, &nv12[..24], 4, 4).is_ok());
        assert!(CameraImage::new(PixelFormat::Nv12, &nv12[..29], 4, 4, 5).is_ok());
        assert_eq!(
            CameraImage::new(PixelFormat::Nv12, &nv12[..28], 4, 4, 5).unwrap_err(),
            ImageViewError::BufferTooShort {
                width: 4,
                height: 4,
                row_stride: 5,
                needed: 29,
                len: 28
            }
        );
        assert_eq!(
            CameraImage::new(PixelFormat::Nv12, &nv12, 4, 4, 3).unwrap_err(),
            ImageViewError::StrideTooSmall {
                row_stride: 3,
                min: 4
            }
        );
        for (width, height) in [(3, 4), (4, 3)] {
            assert_eq!(
                CameraImage::packed(PixelFormat::Nv12, &nv12, width, height).unwrap_err(),
                ImageViewError::OddNv12Dimensions { width, height }
            );
        }
        assert!(matches!(
            CameraImage::packed(PixelFormat::Nv12, &nv12, 0, 2),
            Err(ImageViewError::Empty { .. })
        ));
    }

    #[test]
    fn rgb_reads_each_format_as_documented() {
        let rgb = [1u8, 2, 3, 4, 5, 6, 0, 7, 8, 9, 10, 11, 12];
        for (format, first, last) in [
            (PixelFormat::Rgb8, [1.0, 2.0, 3.0], [10.0, 11.0, 12.0]),
            (PixelFormat::Bgr8, [3.0, 2.0, 1.0], [12.0, 11.0, 10.0]),
        ] {
            let image = CameraImage::new(format, &rgb, 2, 2, 7).unwrap();
            assert_eq!(image.rgb(0, 0), first);
            assert_eq!(image.rgb(1, 1), last);
        }
        // NV12 2×2 with stride 3: Y rows [16, 235, _], [16, 235, _], chroma row [128, 128, _].
        let nv12 = [16u8, 235, 0, 16, 235, 0, 128, 128];
        let image = CameraImage::new(PixelFormat::Nv12, &nv12, 2, 2, 3).unwrap();
        assert_eq!(image.rgb(0, 1), [0.0; 3]);
        assert_eq!(image.rgb(1, 0), ycbcr_to_rgb(235, 128, 128));
        // One chroma pair per 2×2 block: a red block next to a blue one.
        let nv12 = [81u8, 81, 41, 41, 81, 81, 41, 41, 90, 240, 240, 110];
        let image = CameraImage::packed(PixelFormat::Nv12, &nv12, 4, 2).unwrap();
        for y in 0..2 {
            assert_eq!(image.rgb(1, y), ycbcr_to_rgb(81, 90, 240));
            assert_eq!(image.rgb(2, y), ycbcr_to_rgb(41, 240, 110));
        }
    }
}
