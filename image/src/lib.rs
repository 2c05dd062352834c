//! Pixel formats: how a camera image's bytes encode its pixels — rows, planes and strides
//! ([`PixelFormat`]) and the colour matrix of NV12 ([`color`]).
//!
//! One definition for the two sides that read images: the shared-memory contract
//! (`semshare-proto`, which validates what a sensor sent and re-exports this crate's items) and
//! the engine (`semshare-service`'s `engine/`, which reads the pixels in place and knows
//! nothing of the wire). No dependencies.

pub mod color;

/// How a camera image's bytes encode its pixels. The codes are V4L2 FourCCs (four ASCII bytes
/// read as a little-endian `u32`), so a V4L2 driver can pass its format through.
///
/// Every format stores [`PixelFormat::stored_rows`] rows, each `row_stride` bytes apart, of
/// which the first [`PixelFormat::min_row_stride`] bytes are pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum PixelFormat {
    /// `RGB3` (`0x3342_4752`): interleaved 8-bit R, G, B; `height` rows of `row_stride` bytes,
    /// pixel `(x, y)` channel `c` at `y·row_stride + 3·x + c`.
    Rgb8 = u32::from_le_bytes(*b"RGB3"),
    /// `BGR3` (`0x3352_4742`): as [`PixelFormat::Rgb8`] with the channels in B, G, R order.
    Bgr8 = u32::from_le_bytes(*b"BGR3"),
    /// `NV12` (`0x3231_564E`): 8-bit Y plane of `height` rows of `row_stride` bytes
    /// (`Y(x, y)` at `y·row_stride + x`), followed directly by the interleaved U (Cb), V (Cr)
    /// plane of `height/2` rows of the same stride (U of the 2×2 block holding `(x, y)` at
    /// `(height + y/2)·row_stride + 2·(x/2)`, V right after it). Width and height are even.
    Nv12 = u32::from_le_bytes(*b"NV12"),
}

impl PixelFormat {
    /// Every format, in [`PixelFormat::index`] order.
    pub const ALL: [PixelFormat; 3] = [PixelFormat::Rgb8, PixelFormat::Bgr8, PixelFormat::Nv12];

    /// The FourCC code.
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// The format with FourCC code `code`, if any.
    pub const fn from_code(code: u32) -> Option<PixelFormat> {
        match code {
            c if c == PixelFormat::Rgb8 as u32 => Some(PixelFormat::Rgb8),
            c if c == PixelFormat::Bgr8 as u32 => Some(PixelFormat::Bgr8),
            c if c == PixelFormat::Nv12 as u32 => Some(PixelFormat::Nv12),
            _ => None,
        }
    }

    /// The position in [`PixelFormat::ALL`] (0, 1, 2).
    pub const fn index(self) -> usize {
        match self {
            PixelFormat::Rgb8 => 0,
            PixelFormat::Bgr8 => 1,
            PixelFormat::Nv12 => 2,
        }
    }

    /// The FourCC as text (`RGB3`, `BGR3`, `NV12`).
    pub const fn name(self) -> &'static str {
        match self {
            PixelFormat::Rgb8 => "RGB3",
            PixelFormat::Bgr8 => "BGR3",
            PixelFormat::Nv12 => "NV12",
        }
    }

    /// The fewest bytes a row of `width` pixels needs (the smallest valid row stride).
    pub const fn min_row_stride(self, width: u32) -> u64 {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3 * width as u64,
            PixelFormat::Nv12 => width as u64,
        }
    }

    /// Rows of `row_stride` bytes an image of `height` pixel rows occupies (NV12 adds `height/2`
    /// chroma rows).
    pub const fn stored_rows(self, height: u32) -> u64 {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => height as u64,
            PixelFormat::Nv12 => height as u64 + height as u64 / 2,
        }
    }

    /// Whether the format needs even dimensions (NV12: one chroma sample per 2×2 pixels).
    pub const fn needs_even_dimensions(self) -> bool {
        matches!(self, PixelFormat::Nv12)
    }
}

impl core::fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_fourccs_and_round_trip() {
        for format in PixelFormat::ALL {
            assert_eq!(PixelFormat::from_code(format.code()), Some(format));
            assert_eq!(format.code().to_le_bytes(), *format.name().as_bytes());
            assert_eq!(PixelFormat::ALL[format.index()], format);
        }
        assert_eq!(PixelFormat::from_code(0), None);
    }

    #[test]
    fn rows_and_planes() {
        assert_eq!(PixelFormat::Rgb8.min_row_stride(5), 15);
        assert_eq!(PixelFormat::Nv12.min_row_stride(6), 6);
        assert_eq!(PixelFormat::Bgr8.stored_rows(4), 4);
        assert_eq!(PixelFormat::Nv12.stored_rows(4), 6);
        assert!(PixelFormat::Nv12.needs_even_dimensions());
        assert!(!PixelFormat::Rgb8.needs_even_dimensions());
    }
}
