//! The rig's camera model: one definition of each rule, for the daemon (`semshare-service`)
//! and the simulator (`semshare-sim`), which must agree on every one of them.
//!
//! Conventions:
//! - camera frames are OpenCV's (x right, y down, z forward);
//! - pixel centres are at integer coordinates: an image of width `W` spans `[-0.5, W - 0.5]`;
//!   intrinsics measured at one size move to another by `fx' = fx·W'/W`,
//!   `cx' = (cx + 0.5)·W'/W − 0.5` (likewise for y), so the image edges map onto each other;
//! - `euler_xyz_rad = (x, y, z)` gives `R(120←60) = Rz(z)·Ry(y)·Rx(x)`, whose columns are
//!   CAM-60's axes in CAM-120 coordinates;
//! - stage I is `H(120→60) = K60 · R(60←120) · K120⁻¹ = K60 · R(120←60)ᵀ · K120⁻¹`: exact for
//!   a pure rotation or points at infinity; the parallax of the translation between the
//!   cameras is what the optical flow corrects.

use nalgebra::{Matrix3, Rotation3, Vector3};

/// A pinhole camera's intrinsics in pixels, at the image size they were measured at.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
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

/// `R(120←60) = Rz(z) · Ry(y) · Rx(x)` of `euler_xyz_rad = [x, y, z]`: CAM-60 directions to
/// CAM-120 directions.
pub fn rotation_60_in_120(euler_xyz_rad: [f64; 3]) -> Rotation3<f64> {
    let [x, y, z] = euler_xyz_rad;
    Rotation3::from_axis_angle(&Vector3::z_axis(), z)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), y)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), x)
}

/// Stage I, `H(120→60) = K60 · R(120←60)ᵀ · K120⁻¹`, for CAM-120 and CAM-60 intrinsics at the
/// image sizes it maps between; `None` if `K120` is singular.
pub fn stage_one_matrix(
    cam120: &Intrinsics,
    cam60: &Intrinsics,
    euler_xyz_rad: [f64; 3],
) -> Option<Matrix3<f64>> {
    let k120_inverse = cam120.matrix().try_inverse()?;
    Some(cam60.matrix() * rotation_60_in_120(euler_xyz_rad).inverse().matrix() * k120_inverse)
}

/// The authors' calibration (`shared/REFERENCE.md`), both cameras measured on 1920×1208
/// images, and CAM-60's orientation in CAM-120's frame. They publish no translation; 6 cm
/// along x (`TRANSLATION_M`) is this project's assumption, which only the simulator
/// uses.
pub mod authors {
    use super::Intrinsics;

    /// CAM-120 (wide).
    pub const CAM120: Intrinsics = Intrinsics {
        fx: 967.1104,
        fy: 964.5299,
        cx: 967.1469,
        cy: 629.2708,
        width: 1920,
        height: 1208,
    };
    /// CAM-60 (narrow).
    pub const CAM60: Intrinsics = Intrinsics {
        fx: 1796.6985,
        fy: 1793.8564,
        cx: 982.1333,
        cy: 696.3526,
        width: 1920,
        height: 1208,
    };
    /// CAM-60's orientation, `R(120←60) = Rz·Ry·Rx`, radians.
    pub const EULER_XYZ_RAD: [f64; 3] = [-0.01, 0.01, 0.005];
    /// CAM-60's optical centre in CAM-120's frame, metres (assumed).
    pub const TRANSLATION_M: [f64; 3] = [0.06, 0.0, 0.0];
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rescaling_maps_the_image_edges_onto_each_other() {
        let k = authors::CAM60.rescaled(960, 604);
        // The left edge -0.5 maps to -0.5 and the right edge W - 0.5 to W' - 0.5.
        let to_new = |x: f64| (x - authors::CAM60.cx) / authors::CAM60.fx * k.fx + k.cx;
        assert!((to_new(-0.5) + 0.5).abs() < 1e-9);
        assert!((to_new(1919.5) - 959.5).abs() < 1e-9);
        assert_eq!(k.rescaled(1920, 1208), authors::CAM60);
    }

    #[test]
    fn the_rotation_is_rz_ry_rx_and_stage_one_is_the_identity_without_rotation() {
        let r = rotation_60_in_120([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        let x = r * Vector3::x();
        assert!(
            (x - Vector3::y()).norm() < 1e-12,
            "Rz(90°) turns x into y: {x}"
        );
        let h = stage_one_matrix(&authors::CAM120, &authors::CAM120, [0.0; 3]).unwrap();
        assert!((h - Matrix3::identity()).norm() < 1e-12);
    }

    #[test]
    fn authors_fields_of_view_are_the_camera_names() {
        assert!((authors::CAM120.horizontal_fov_deg() - 89.6).abs() < 1.0);
        assert!((authors::CAM60.horizontal_fov_deg() - 56.2).abs() < 1.0);
    }
}
