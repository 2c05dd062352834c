//! The rig description the simulator renders: two pinhole cameras and how CAM-60 sits in
//! CAM-120's frame.
//!
//! The conventions are the daemon's (`service/src/model/rig.rs`), repeated here because this
//! crate does not depend on the service:
//! - camera frames are OpenCV's (x right, y down, z forward);
//! - pixel centres are at integer coordinates, an image of width `W` spans `[-0.5, W - 0.5]`;
//!   intrinsics measured at one size move to another by `fx' = fx·W'/W`,
//!   `cx' = (cx + 0.5)·W'/W − 0.5` (likewise for y);
//! - `euler_xyz_rad = (x, y, z)` gives `R(120←60) = Rz(z)·Ry(y)·Rx(x)`, whose columns are
//!   CAM-60's axes in CAM-120 coordinates; `translation_m` is CAM-60's optical centre in
//!   CAM-120's frame;
//! - stage I is `H(120→60) = K60 · R(120←60)ᵀ · K120⁻¹`.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// A pinhole camera's intrinsics in pixels, at the image size they were measured at.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Focal length along x.
    pub fx: f64,
    /// Focal length along y.
    pub fy: f64,
    /// Principal point, column.
    pub cx: f64,
    /// Principal point, row.
    pub cy: f64,
    /// Image width these values refer to.
    pub width: u32,
    /// Image height these values refer to.
    pub height: u32,
}

impl Intrinsics {
    /// The calibration matrix `K`.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.fx, 0.0, self.cx, //
            0.0, self.fy, self.cy, //
            0.0, 0.0, 1.0,
        )
    }

    /// The same camera seen at `width × height` (the image edges map onto each other).
    pub fn rescaled(&self, width: u32, height: u32) -> Intrinsics {
        let sx = f64::from(width) / f64::from(self.width);
        let sy = f64::from(height) / f64::from(self.height);
        Intrinsics {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        }
    }

    /// Horizontal field of view in degrees.
    pub fn horizontal_fov_deg(&self) -> f64 {
        ((f64::from(self.width) / 2.0 / self.fx).atan() * 2.0).to_degrees()
    }

    /// Pixel coordinates of a point in this camera's frame; `None` at or behind the camera.
    pub fn project(&self, point: &Vector3<f64>) -> Option<[f64; 2]> {
        (point.z > 0.0).then(|| {
            [
                self.fx * point.x / point.z + self.cx,
                self.fy * point.y / point.z + self.cy,
            ]
        })
    }

    /// Whether pixel coordinates lie in the image span `[-0.5, W - 0.5] × [-0.5, H - 0.5]`.
    pub fn contains(&self, pixel: [f64; 2]) -> bool {
        pixel[0] >= -0.5
            && pixel[0] <= f64::from(self.width) - 0.5
            && pixel[1] >= -0.5
            && pixel[1] <= f64::from(self.height) - 0.5
    }
}

/// The two cameras and their relative pose.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rig {
    /// CAM-120's intrinsics (at their calibration size).
    pub cam120: Intrinsics,
    /// CAM-60's intrinsics (at their calibration size).
    pub cam60: Intrinsics,
    /// CAM-60's orientation in CAM-120's frame, `R(120←60) = Rz·Ry·Rx`, radians.
    pub euler_xyz_rad: [f64; 3],
    /// CAM-60's optical centre in CAM-120's frame, metres.
    pub translation_m: [f64; 3],
}

impl Rig {
    /// The authors' calibration (`shared/REFERENCE.md`, measured on 1920×1208) with CAM-60 6 cm
    /// to the right of CAM-120 (the authors publish no translation; this is the daemon's
    /// default too).
    pub fn authors() -> Rig {
        Rig {
            cam120: Intrinsics {
                fx: 967.1104,
                fy: 964.5299,
                cx: 967.1469,
                cy: 629.2708,
                width: 1920,
                height: 1208,
            },
            cam60: Intrinsics {
                fx: 1796.6985,
                fy: 1793.8564,
                cx: 982.1333,
                cy: 696.3526,
                width: 1920,
                height: 1208,
            },
            euler_xyz_rad: [-0.01, 0.01, 0.005],
            translation_m: [0.06, 0.0, 0.0],
        }
    }

    /// `R(120←60)`: CAM-60 directions to CAM-120 directions.
    pub fn rotation_120_from_60(&self) -> Matrix3<f64> {
        let [x, y, z] = self.euler_xyz_rad;
        let (sx, cx) = x.sin_cos();
        let (sy, cy) = y.sin_cos();
        let (sz, cz) = z.sin_cos();
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, cx, -sx, 0.0, sx, cx);
        let ry = Matrix3::new(cy, 0.0, sy, 0.0, 1.0, 0.0, -sy, 0.0, cy);
        let rz = Matrix3::new(cz, -sz, 0.0, sz, cz, 0.0, 0.0, 0.0, 1.0);
        rz * ry * rx
    }

    /// CAM-60's optical centre in CAM-120's frame.
    pub fn translation(&self) -> Vector3<f64> {
        Vector3::from(self.translation_m)
    }

    /// Both cameras' intrinsics at the rendered sizes.
    pub fn intrinsics_at(&self, size120: (u32, u32), size60: (u32, u32)) -> [Intrinsics; 2] {
        [
            self.cam120.rescaled(size120.0, size120.1),
            self.cam60.rescaled(size60.0, size60.1),
        ]
    }

    /// Stage I, `H(120→60) = K60 · R(120←60)ᵀ · K120⁻¹`, in pixels of images of the given sizes.
    pub fn homography_120_to_60(&self, size120: (u32, u32), size60: (u32, u32)) -> Matrix3<f64> {
        let [k120, k60] = self.intrinsics_at(size120, size60);
        let k120_inverse = k120
            .matrix()
            .try_inverse()
            .expect("a pinhole K with positive focal lengths is invertible");
        k60.matrix() * self.rotation_120_from_60().transpose() * k120_inverse
    }
}

/// Applies a homography to pixel coordinates; `None` where the point maps to infinity.
pub fn apply_homography(h: &Matrix3<f64>, pixel: [f64; 2]) -> Option<[f64; 2]> {
    let mapped = h * Vector3::new(pixel[0], pixel[1], 1.0);
    (mapped.z.abs() > 1e-12).then(|| [mapped.x / mapped.z, mapped.y / mapped.z])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn authors_fields_of_view_are_the_camera_names() {
        let rig = Rig::authors();
        assert!((rig.cam120.horizontal_fov_deg() - 89.6).abs() < 1.0);
        assert!((rig.cam60.horizontal_fov_deg() - 56.2).abs() < 1.0);
    }

    #[test]
    fn rescaling_maps_image_edges_onto_each_other() {
        let k = Rig::authors().cam120;
        let half = k.rescaled(960, 604);
        // The left edge -0.5 maps to -0.5 and the principal point moves with the span.
        let edge_full = (-0.5 - k.cx) / k.fx;
        let edge_half = (-0.5 - half.cx) / half.fx;
        assert!((edge_full - edge_half).abs() < 1e-12);
        assert!((half.fx * 2.0 - k.fx).abs() < 1e-12);
    }

    #[test]
    fn rotation_columns_are_cam60_axes() {
        let rig = Rig {
            euler_xyz_rad: [0.0, 0.0, std::f64::consts::FRAC_PI_2],
            ..Rig::authors()
        };
        // A 90° roll about z: CAM-60's x axis is CAM-120's y axis.
        let r = rig.rotation_120_from_60();
        assert!((r.column(0) - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn homography_of_a_direction_equals_projecting_it_into_cam60() {
        let rig = Rig::authors();
        let size = (480, 302);
        let [k120, k60] = rig.intrinsics_at(size, size);
        let h = rig.homography_120_to_60(size, size);
        let direction120 = Vector3::new(0.1, -0.05, 1.0);
        let q = k120.project(&direction120).unwrap();
        let direction60 = rig.rotation_120_from_60().transpose() * direction120;
        let expected = k60.project(&direction60).unwrap();
        let mapped = apply_homography(&h, q).unwrap();
        assert!((mapped[0] - expected[0]).abs() < 1e-9);
        assert!((mapped[1] - expected[1]).abs() < 1e-9);
    }
}
