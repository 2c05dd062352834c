//! The semantics sharing module's maps between the two views, and the bilinear warp that moves
//! any NHWC feature map along them.
//!
//! # Directions and signs (the one definition the whole code base uses)
//! - `H = H(120→60)` maps CAM-120 pixels to CAM-60 pixels ([`StageOneHomography`]), in
//!   full-resolution pixel coordinates of each camera (pixel centres at integers).
//! - Stage I warps the CAM-120 image into CAM-60's view: `warped120(p) = cam120(H⁻¹ p)`.
//! - Stage II's flow `f` goes **from CAM-60 to the homography-warped CAM-120 image**:
//!   `cam60(p) ≈ warped120(p + f(p))`, in CAM-60 full-resolution pixels. So a CAM-60 pixel `p`
//!   samples CAM-120 at `m(p) = H⁻¹(p + f(p))` ([`map_60_to_120`]). This is PWC-Net's own
//!   convention with the CAM-60 image first and the warped CAM-120 image second.
//! - The reverse map (a CAM-120 pixel `q` → CAM-60) inverts `m`: it solves `p + f(p) = H q` by
//!   the fixed-point iteration `p₀ = H q`, `pₖ₊₁ = H q − f(pₖ)` ([`map_120_to_60`]). The
//!   iteration converges where the flow is a contraction (`|∂f/∂p| < 1`, true of the smooth,
//!   small parallax flow between two rigidly mounted cameras); its error after `k` steps is at
//!   most `Lᵏ · |f|` for a flow of Lipschitz constant `L`. [`Correspondence::residual`] reports
//!   `|p + f(p) − H q|` per pixel so the error is measured, not assumed.
//! - A flow field is stored on its own grid (PWC-Net's working resolution): value `(u, v)` at
//!   grid pixel `(i, j)` is in that grid's pixels and belongs to the CAM-60 point whose centre is
//!   at full-resolution `((i + 0.5)·W/w − 0.5, (j + 0.5)·H/h − 0.5)`. Between grid pixels it is
//!   interpolated bilinearly with the coordinates clamped to the grid (border padding), and
//!   scaled by `W/w`, `H/h` into full-resolution pixels.
//!
//! # Sampling
//! [`warp_features`] samples a feature map bilinearly at a [`Correspondence`]'s coordinates, with
//! coordinates clamped to the map (PyTorch's `grid_sample(padding_mode="border",
//! align_corners=False)`), and writes zeros where the correspondence is invalid: a pixel whose
//! point lies outside the other camera's image, or behind it. The caller decides what an invalid
//! pixel means (CAM-120 keeps its own result outside the overlap).

use crate::engine::CameraImage;
use crate::engine::tensor::Shape;
use crate::model::rig::{Homography, StageOneHomography};

/// A dense 2-channel flow field on its own grid (see the module doc for units and placement).
#[derive(Clone, Copy, Debug)]
pub struct FlowField<'a> {
    /// NHWC `(h, w, 2)`: `u` then `v` per pixel.
    pub data: &'a [f32],
    /// The grid's height.
    pub height: usize,
    /// The grid's width.
    pub width: usize,
}

impl FlowField<'_> {
    /// The flow at CAM-60 full-resolution point `(x, y)` of an image `full = (W, H)`, in
    /// full-resolution pixels.
    fn at(&self, x: f64, y: f64, full: (u32, u32)) -> (f64, f64) {
        let sx = self.width as f64 / f64::from(full.0);
        let sy = self.height as f64 / f64::from(full.1);
        let gx = ((x + 0.5) * sx - 0.5).clamp(0.0, (self.width - 1) as f64);
        let gy = ((y + 0.5) * sy - 0.5).clamp(0.0, (self.height - 1) as f64);
        let (x0, y0) = (gx.floor() as usize, gy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (ax, ay) = (gx - x0 as f64, gy - y0 as f64);
        let get =
            |xx: usize, yy: usize, c: usize| f64::from(self.data[(yy * self.width + xx) * 2 + c]);
        let lerp = |c: usize| {
            let top = get(x0, y0, c) * (1.0 - ax) + get(x1, y0, c) * ax;
            let bottom = get(x0, y1, c) * (1.0 - ax) + get(x1, y1, c) * ax;
            top * (1.0 - ay) + bottom * ay
        };
        (lerp(0) / sx, lerp(1) / sy)
    }

    /// The flow at every pixel of the CAM-60 image of size `full = (W, H)`, in full-resolution
    /// pixels (`H × W × (u, v)` into `out`): what a `.flo` file of the estimated flow holds.
    ///
    /// # Panics
    /// If `out` does not hold `2·W·H` values or the field is malformed.
    pub fn to_full_resolution(&self, full: (u32, u32), out: &mut [f32]) {
        self.check();
        let (w, h) = (full.0 as usize, full.1 as usize);
        assert_eq!(
            out.len(),
            2 * w * h,
            "a {w}×{h} flow needs {} values",
            2 * w * h
        );
        for y in 0..h {
            for x in 0..w {
                let (u, v) = self.at(x as f64, y as f64, full);
                out[2 * (y * w + x)] = u as f32;
                out[2 * (y * w + x) + 1] = v as f32;
            }
        }
    }

    fn check(&self) {
        assert!(
            self.width > 0 && self.height > 0 && self.data.len() == self.width * self.height * 2,
            "flow field of {}×{} needs {} values, has {}",
            self.width,
            self.height,
            self.width * self.height * 2,
            self.data.len()
        );
    }
}

/// For every pixel of a target grid: where it samples a source grid, and whether that is valid.
#[derive(Clone, Debug, PartialEq)]
pub struct Correspondence {
    /// The target grid's height.
    pub height: usize,
    /// The target grid's width.
    pub width: usize,
    /// `(x, y)` per target pixel, in source-grid pixel coordinates.
    pub coords: Vec<[f32; 2]>,
    /// Whether each target pixel's point lies inside the source image (and in front of it).
    pub valid: Vec<bool>,
    /// For [`map_120_to_60`]: `|p + f(p) − H q|` per pixel in CAM-60 full-resolution pixels
    /// (0 for invalid pixels); empty for [`map_60_to_120`], which is exact.
    pub residual: Vec<f32>,
}

impl Correspondence {
    /// A map for a `height × width` target grid; fill it with [`map_60_to_120`] or
    /// [`map_120_to_60`]. Planned once per resolution: the maps themselves do not allocate.
    pub fn new(height: usize, width: usize) -> Correspondence {
        Correspondence {
            height,
            width,
            coords: vec![[0.0; 2]; height * width],
            valid: vec![false; height * width],
            residual: vec![0.0; height * width],
        }
    }

    /// The fraction of valid target pixels.
    pub fn valid_fraction(&self) -> f64 {
        self.valid.iter().filter(|v| **v).count() as f64 / self.valid.len().max(1) as f64
    }

    /// The largest residual over valid pixels (see [`Correspondence::residual`]).
    pub fn max_residual(&self) -> f32 {
        self.residual.iter().copied().fold(0.0, f32::max)
    }
}

/// Full-resolution coordinate of grid pixel `i` on a grid of `n` over an image of `full`.
fn grid_to_full(i: usize, n: usize, full: u32) -> f64 {
    (i as f64 + 0.5) * f64::from(full) / n as f64 - 0.5
}

/// Grid coordinate of full-resolution coordinate `x` on a grid of `n` over an image of `full`.
fn full_to_grid(x: f64, n: usize, full: u32) -> f64 {
    (x + 0.5) * n as f64 / f64::from(full) - 0.5
}

fn inside(x: f64, y: f64, (w, h): (u32, u32)) -> bool {
    (-0.5..=f64::from(w) - 0.5).contains(&x) && (-0.5..=f64::from(h) - 0.5).contains(&y)
}

/// Stage I for a flow network: samples a camera image onto a `grid = (h, w)` grid over CAM-60
/// (full-resolution size `size60 = (W, H)`, grid pixel centres at `(j + 0.5)·W/w − 0.5`), at
/// each point itself (`through = None`, the CAM-60 image) or at `through.apply(point)` (the
/// CAM-120 image through `H⁻¹`, i.e. CAM-120 warped into CAM-60's view). Bilinear, with the
/// coordinates clamped to the image (border padding), RGB in `[0, 1]` NHWC into `out`; computed
/// in f64 from the 8-bit values. A point behind the camera (cannot happen on a validated rig)
/// gets zeros.
///
/// # Panics
/// If `out` does not hold `h · w · 3` values or the grid is empty.
pub fn sample_onto_grid(
    image: &CameraImage<'_>,
    through: Option<&Homography>,
    size60: (u32, u32),
    grid: (usize, usize),
    out: &mut [f32],
) {
    let (h, w) = grid;
    assert!(h > 0 && w > 0, "empty grid {h}×{w}");
    assert_eq!(
        out.len(),
        h * w * 3,
        "a {h}×{w} RGB grid needs {} values",
        h * w * 3
    );
    let (iw, ih) = (image.width(), image.height());
    let max_x = (iw - 1) as f64;
    let max_y = (ih - 1) as f64;
    let unit = |v: f32| f64::from(v / 255.0);
    for i in 0..h {
        let y = grid_to_full(i, h, size60.1);
        for j in 0..w {
            let x = grid_to_full(j, w, size60.0);
            let px = &mut out[(i * w + j) * 3..][..3];
            let Some((sx, sy)) = through.map_or(Some((x, y)), |hm| hm.apply(x, y)) else {
                px.fill(0.0);
                continue;
            };
            let gx = sx.clamp(0.0, max_x);
            let gy = sy.clamp(0.0, max_y);
            let (x0, y0) = (gx.floor() as usize, gy.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(iw - 1), (y0 + 1).min(ih - 1));
            let (ax, ay) = (gx - x0 as f64, gy - y0 as f64);
            let (p00, p01) = (image.rgb(x0, y0), image.rgb(x1, y0));
            let (p10, p11) = (image.rgb(x0, y1), image.rgb(x1, y1));
            for c in 0..3 {
                let top = unit(p00[c]) * (1.0 - ax) + unit(p01[c]) * ax;
                let bottom = unit(p10[c]) * (1.0 - ax) + unit(p11[c]) * ax;
                px[c] = (top * (1.0 - ay) + bottom * ay) as f32;
            }
        }
    }
}

/// Fills `out` (a grid over CAM-60) with `m(p) = H⁻¹(p + f(p))` in the coordinates of a
/// `grid120 = (h, w)` grid over CAM-120. Without a flow this is stage I alone.
pub fn map_60_to_120(
    stage_one: &StageOneHomography,
    flow: Option<FlowField<'_>>,
    grid120: (usize, usize),
    out: &mut Correspondence,
) {
    if let Some(flow) = &flow {
        flow.check();
    }
    let (w60, h60) = stage_one.size60;
    let size120 = stage_one.size120;
    for j in 0..out.height {
        let y = grid_to_full(j, out.height, h60);
        for i in 0..out.width {
            let x = grid_to_full(i, out.width, w60);
            let (u, v) = flow.map_or((0.0, 0.0), |f| f.at(x, y, (w60, h60)));
            let k = j * out.width + i;
            out.residual[k] = 0.0;
            match stage_one.inverse.apply(x + u, y + v) {
                Some((qx, qy)) => {
                    out.coords[k] = [
                        full_to_grid(qx, grid120.1, size120.0) as f32,
                        full_to_grid(qy, grid120.0, size120.1) as f32,
                    ];
                    out.valid[k] = inside(qx, qy, size120);
                }
                None => {
                    out.coords[k] = [0.0; 2];
                    out.valid[k] = false;
                }
            }
        }
    }
}

/// Fixed-point steps [`map_120_to_60`] takes.
pub const INVERSE_ITERATIONS: usize = 6;

/// Fills `out` (a grid over CAM-120) with the inverse of [`map_60_to_120`]'s map, in the
/// coordinates of a `grid60 = (h, w)` grid over CAM-60, by [`INVERSE_ITERATIONS`] fixed-point
/// steps (see the module doc); `out.residual` gets each pixel's remaining error.
pub fn map_120_to_60(
    stage_one: &StageOneHomography,
    flow: Option<FlowField<'_>>,
    grid60: (usize, usize),
    out: &mut Correspondence,
) {
    if let Some(flow) = &flow {
        flow.check();
    }
    let size60 = stage_one.size60;
    let (w120, h120) = stage_one.size120;
    for j in 0..out.height {
        let y = grid_to_full(j, out.height, h120);
        for i in 0..out.width {
            let x = grid_to_full(i, out.width, w120);
            let k = j * out.width + i;
            let Some((tx, ty)) = stage_one.forward.apply(x, y) else {
                out.coords[k] = [0.0; 2];
                out.valid[k] = false;
                out.residual[k] = 0.0;
                continue;
            };
            let (mut px, mut py) = (tx, ty);
            let mut residual = 0.0;
            if let Some(f) = &flow {
                for _ in 0..INVERSE_ITERATIONS {
                    let (u, v) = f.at(px, py, size60);
                    (px, py) = (tx - u, ty - v);
                }
                let (u, v) = f.at(px, py, size60);
                residual = (px + u - tx).hypot(py + v - ty);
            }
            out.coords[k] = [
                full_to_grid(px, grid60.1, size60.0) as f32,
                full_to_grid(py, grid60.0, size60.1) as f32,
            ];
            out.valid[k] = inside(px, py, size60);
            out.residual[k] = if out.valid[k] { residual as f32 } else { 0.0 };
        }
    }
}

/// Samples the NHWC map `source` (of `source_shape`) at `map`'s coordinates into `out`
/// (`map.height × map.width × source_shape.c`): bilinear, coordinates clamped to the source,
/// zeros where the map is invalid.
pub fn warp_features(source: &[f32], source_shape: Shape, map: &Correspondence, out: &mut [f32]) {
    let c = source_shape.c;
    assert_eq!(
        source.len(),
        source_shape.len(),
        "warp_features: source size"
    );
    assert_eq!(
        out.len(),
        map.height * map.width * c,
        "warp_features: output is not {}×{}×{c}",
        map.height,
        map.width
    );
    assert!(
        source_shape.h > 0 && source_shape.w > 0,
        "warp_features: empty source"
    );
    let (sw, sh) = (source_shape.w, source_shape.h);
    for (k, pixel) in out
        .chunks_exact_mut(c.max(1))
        .enumerate()
        .take(map.valid.len())
    {
        if !map.valid[k] {
            pixel.fill(0.0);
            continue;
        }
        let [x, y] = map.coords[k];
        let x = x.clamp(0.0, (sw - 1) as f32);
        let y = y.clamp(0.0, (sh - 1) as f32);
        let (x0, y0) = (x as usize, y as usize);
        let (x1, y1) = ((x0 + 1).min(sw - 1), (y0 + 1).min(sh - 1));
        let (ax, ay) = (x - x0 as f32, y - y0 as f32);
        let w00 = (1.0 - ax) * (1.0 - ay);
        let w01 = ax * (1.0 - ay);
        let w10 = (1.0 - ax) * ay;
        let w11 = ax * ay;
        let row = |yy: usize, xx: usize| &source[(yy * sw + xx) * c..][..c];
        let (s00, s01, s10, s11) = (row(y0, x0), row(y0, x1), row(y1, x0), row(y1, x1));
        for ch in 0..c {
            pixel[ch] = w00 * s00[ch] + w01 * s01[ch] + w10 * s10[ch] + w11 * s11[ch];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::rig::RigGeometry;

    fn stage_one(size120: (u32, u32), size60: (u32, u32)) -> StageOneHomography {
        RigGeometry::AUTHORS
            .homography_120_to_60(size120, size60)
            .unwrap()
    }

    /// A smooth flow of at most `amp` pixels of its own grid.
    fn smooth_flow(h: usize, w: usize, amp: f32) -> Vec<f32> {
        let mut data = vec![0.0; h * w * 2];
        for y in 0..h {
            for x in 0..w {
                let (fx, fy) = (x as f32 / w as f32, y as f32 / h as f32);
                data[(y * w + x) * 2] = amp * (3.0 * fx + 1.0 * fy).sin();
                data[(y * w + x) * 2 + 1] = 0.5 * amp * (2.0 * fy - fx).cos();
            }
        }
        data
    }

    #[test]
    fn without_flow_the_map_is_the_inverse_homography() {
        let s1 = stage_one((960, 604), (960, 604));
        let mut map = Correspondence::new(76, 120);
        map_60_to_120(&s1, None, (76, 120), &mut map);
        // Grid pixel (i, j) at 1/8 is full-resolution ((i + .5)·8 − .5, …).
        for (i, j) in [(0usize, 0usize), (60, 38), (119, 75)] {
            let (x, y) = (
                (i as f64 + 0.5) * 8.0 - 0.5,
                (j as f64 + 0.5) * 604.0 / 76.0 - 0.5,
            );
            let (qx, qy) = s1.inverse.apply(x, y).unwrap();
            let [gx, gy] = map.coords[j * 120 + i];
            assert!((f64::from(gx) - ((qx + 0.5) / 8.0 - 0.5)).abs() < 1e-4);
            assert!((f64::from(gy) - ((qy + 0.5) * 76.0 / 604.0 - 0.5)).abs() < 1e-4);
        }
        assert_eq!(map.valid_fraction(), 1.0, "CAM-120 sees all of CAM-60");
        // CAM-60 covers only the middle of CAM-120: most CAM-120 pixels have no partner.
        let mut back = Correspondence::new(76, 120);
        map_120_to_60(&s1, None, (76, 120), &mut back);
        let overlap = back.valid_fraction();
        assert!(overlap > 0.2 && overlap < 0.45, "overlap {overlap}");
    }

    #[test]
    fn the_reverse_map_inverts_the_forward_map() {
        let s1 = stage_one((480, 302), (480, 302));
        let flow = smooth_flow(30, 48, 0.6);
        let flow = FlowField {
            data: &flow,
            height: 30,
            width: 48,
        };
        let grid = (302, 480);
        let mut back = Correspondence::new(grid.0, grid.1);
        map_120_to_60(&s1, Some(flow), grid, &mut back);
        assert!(
            back.max_residual() < 1e-3,
            "residual {}",
            back.max_residual()
        );
        // Round trip: q → p (reverse), then p → m(p) should give q again.
        let mut checked = 0;
        for j in (0..grid.0).step_by(7) {
            for i in (0..grid.1).step_by(5) {
                let k = j * grid.1 + i;
                if !back.valid[k] {
                    continue;
                }
                let [px, py] = back.coords[k];
                let (px, py) = (f64::from(px), f64::from(py)); // full resolution = grid here
                let (u, v) = flow.at(px, py, (480, 302));
                let (qx, qy) = s1.inverse.apply(px + u, py + v).unwrap();
                assert!((qx - i as f64).abs() < 2e-3 && (qy - j as f64).abs() < 2e-3);
                checked += 1;
            }
        }
        assert!(checked > 500, "only {checked} overlap pixels checked");
    }

    #[test]
    fn warping_samples_bilinearly_clamps_and_zeroes_invalid_pixels() {
        let shape = Shape::new(3, 4, 2);
        let source: Vec<f32> = (0..shape.len()).map(|v| v as f32).collect();
        let mut map = Correspondence::new(1, 4);
        map.coords = vec![[1.5, 0.5], [-3.0, 9.0], [3.0, 2.0], [0.0, 0.0]];
        map.valid = vec![true, true, true, false];
        let mut out = vec![f32::NAN; 8];
        warp_features(&source, shape, &map, &mut out);
        // (1.5, 0.5): mean of pixels (1,0), (2,0), (1,1), (2,1) → channel 0: (2+4+10+12)/4 = 7.
        assert_eq!(&out[0..2], &[7.0, 8.0]);
        // (-3, 9) clamps to (0, 2): pixel index 8 → 16, 17.
        assert_eq!(&out[2..4], &[16.0, 17.0]);
        // The last pixel exactly.
        assert_eq!(&out[4..6], &[22.0, 23.0]);
        assert_eq!(&out[6..8], &[0.0, 0.0]);
    }

    #[test]
    fn flow_units_follow_the_grid() {
        // A constant flow of (2, -1) grid pixels on a half-resolution grid is (4, -2) full-res px.
        let data: Vec<f32> = [2.0f32, -1.0].repeat(10 * 12);
        let flow = FlowField {
            data: &data,
            height: 10,
            width: 12,
        };
        let (u, v) = flow.at(7.3, 3.9, (24, 20));
        assert!((u - 4.0).abs() < 1e-12 && (v + 2.0).abs() < 1e-12);
    }
}
