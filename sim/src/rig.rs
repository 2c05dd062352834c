//! The rig description the simulator renders: two pinhole cameras and how CAM-60 sits in
//! CAM-120's frame. The camera model, its conventions and the authors' calibration are
//! `semshare-geometry`'s, the daemon's own.

use nalgebra::{Matrix3, Vector3};
use semshare_geometry::{authors, rotation_60_in_120, stage_one_matrix};
use serde::{Deserialize, Serialize};

pub use semshare_geometry::Intrinsics;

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
            cam120: authors::CAM120,
            cam60: authors::CAM60,
            euler_xyz_rad: authors::EULER_XYZ_RAD,
            translation_m: authors::TRANSLATION_M,
        }
    }

    /// `R(120←60)`: CAM-60 directions to CAM-120 directions.
    pub fn rotation_120_from_60(&self) -> Matrix3<f64> {
        rotation_60_in_120(self.euler_xyz_rad).into_inner()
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
        stage_one_matrix(&k120, &k60, self.euler_xyz_rad)
            .expect("a pinhole K with positive focal lengths is invertible")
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
