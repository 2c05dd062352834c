//! The colour matrix of [`PixelFormat::Nv12`](crate::PixelFormat::Nv12) images: ITU-R BT.601,
//! limited ("video") range — Y in 16..=235, Cb and Cr in 16..=240 — as V4L2's
//! `V4L2_YCBCR_ENC_601` with `V4L2_QUANTIZATION_LIM_RANGE`.
//!
//! Decoding (what the daemon computes, in `f32`, in this order):
//! ```text
//! l = 1.1643835 · (Y − 16)
//! R = l + 1.5960268 · (Cr − 128)
//! G = l − 0.3917623 · (Cb − 128) − 0.81296766 · (Cr − 128)
//! B = l + 2.0172322 · (Cb − 128)
//! ```
//! each clamped to `[0, 255]` and kept as `f32` (not rounded to a byte). The coefficients are
//! the `f32` nearest to the exact fractions of Kr = 0.299, Kb = 0.114 (see the constants).

/// Luma bits of the matrix: Kr = 0.299, Kb = 0.114, Kg = 1 − Kr − Kb.
const KR: f64 = 0.299;
const KB: f64 = 0.114;
const KG: f64 = 1.0 - KR - KB;
/// Limited-range chroma (224 codes) to full range.
const CHROMA_SCALE: f64 = 255.0 / 224.0;

/// `255/219` (limited-range luma to full range): `1.1643835` as `f32`.
pub const Y_SCALE: f32 = (255.0 / 219.0) as f32;
/// `2(1 − Kr) · 255/224` = `1.402 · 255/224`, Cr's weight in R: `1.5960268`.
pub const CR_TO_R: f32 = (2.0 * (1.0 - KR) * CHROMA_SCALE) as f32;
/// `2(1 − Kb) Kb / Kg · 255/224`, Cb's (negative) weight in G: `0.3917623`.
pub const CB_TO_G: f32 = (2.0 * (1.0 - KB) * KB / KG * CHROMA_SCALE) as f32;
/// `2(1 − Kr) Kr / Kg · 255/224`, Cr's (negative) weight in G: `0.81296766`.
pub const CR_TO_G: f32 = (2.0 * (1.0 - KR) * KR / KG * CHROMA_SCALE) as f32;
/// `2(1 − Kb) · 255/224` = `1.772 · 255/224`, Cb's weight in B: `2.0172322`.
pub const CB_TO_B: f32 = (2.0 * (1.0 - KB) * CHROMA_SCALE) as f32;

/// R, G, B in `[0, 255]` of one BT.601 limited-range Y, Cb, Cr sample (the module's formula).
#[inline(always)]
pub fn ycbcr_to_rgb(y: u8, cb: u8, cr: u8) -> [f32; 3] {
    let l = Y_SCALE * (f32::from(y) - 16.0);
    let cb = f32::from(cb) - 128.0;
    let cr = f32::from(cr) - 128.0;
    [
        (l + CR_TO_R * cr).clamp(0.0, 255.0),
        (l - CB_TO_G * cb - CR_TO_G * cr).clamp(0.0, 255.0),
        (l + CB_TO_B * cb).clamp(0.0, 255.0),
    ]
}

/// The BT.601 limited-range Y, Cb, Cr bytes of an 8-bit R, G, B pixel, rounded to nearest:
/// `Y' = (0.299 R + 0.587 G + 0.114 B) / 255`, `Y = 16 + 219 Y'`,
/// `Cb = 128 + 224 (B/255 − Y') / 1.772`, `Cr = 128 + 224 (R/255 − Y') / 1.402`; the inverse
/// of [`ycbcr_to_rgb`] up to rounding.
pub fn rgb_to_ycbcr([r, g, b]: [u8; 3]) -> [u8; 3] {
    let (r, g, b) = (
        f64::from(r) / 255.0,
        f64::from(g) / 255.0,
        f64::from(b) / 255.0,
    );
    let luma = 0.299 * r + 0.587 * g + 0.114 * b;
    let byte = |value: f64, max: f64| value.round().clamp(16.0, max) as u8;
    [
        byte(16.0 + 219.0 * luma, 235.0),
        byte(128.0 + 224.0 * (b - luma) / 1.772, 240.0),
        byte(128.0 + 224.0 * (r - luma) / 1.402, 240.0),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assert_rgb_near(found: [f32; 3], expected: [f32; 3], tolerance: f32) {
        for c in 0..3 {
            assert!(
                (found[c] - expected[c]).abs() <= tolerance,
                "{found:?} is not within {tolerance} of {expected:?}"
            );
        }
    }

    #[test]
    fn coefficients_are_the_documented_values() {
        let printed = [Y_SCALE, CR_TO_R, CB_TO_G, CR_TO_G, CB_TO_B].map(|c| c.to_string());
        assert_eq!(
            printed,
            [
                "1.1643835",
                "1.5960268",
                "0.3917623",
                "0.81296766",
                "2.0172322"
            ]
        );
    }

    #[test]
    fn range_ends_and_primaries_decode_to_rgb() {
        assert_eq!(ycbcr_to_rgb(16, 128, 128), [0.0; 3]);
        assert_rgb_near(ycbcr_to_rgb(235, 128, 128), [255.0; 3], 1e-3);
        // Below black and above white clamp.
        assert_eq!(ycbcr_to_rgb(0, 128, 128), [0.0; 3]);
        assert_eq!(ycbcr_to_rgb(255, 128, 128), [255.0; 3]);
        // The BT.601 limited-range codes of the primaries.
        assert_rgb_near(ycbcr_to_rgb(81, 90, 240), [255.0, 0.0, 0.0], 1.5);
        assert_rgb_near(ycbcr_to_rgb(145, 54, 34), [0.0, 255.0, 0.0], 1.5);
        assert_rgb_near(ycbcr_to_rgb(41, 240, 110), [0.0, 0.0, 255.0], 1.5);
    }

    #[test]
    fn encoding_then_decoding_returns_every_grey_and_nearly_every_colour() {
        for v in 0..=255u8 {
            let [y, cb, cr] = rgb_to_ycbcr([v; 3]);
            assert_eq!((cb, cr), (128, 128));
            assert_rgb_near(ycbcr_to_rgb(y, cb, cr), [f32::from(v); 3], 0.6);
        }
        // 8-bit limited range has fewer codes than full range: a round trip is off by at most
        // about two levels per channel.
        for r in (0..=255u8).step_by(15) {
            for g in (0..=255u8).step_by(15) {
                for b in (0..=255u8).step_by(15) {
                    let [y, cb, cr] = rgb_to_ycbcr([r, g, b]);
                    let rgb = [r, g, b].map(f32::from);
                    assert_rgb_near(ycbcr_to_rgb(y, cb, cr), rgb, 2.5);
                }
            }
        }
    }
}
