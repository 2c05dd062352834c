//! Rig geometry: each camera's pinhole intrinsics, the rotation between the two cameras, and
//! stage I of the semantics sharing module, the homography `H(120→60) = K60 · R · K120⁻¹`.
//!
//! The camera model and its conventions (OpenCV frames, pixel centres at integers and the
//! rescaling of intrinsics, the Euler composition `R(120←60) = Rz·Ry·Rx`, stage I's
//! `H(120→60) = K60 · R(60←120) · K120⁻¹`) are `semshare-geometry`'s, which the simulator
//! renders with too. This module checks a configured rig and plans stage I for given image
//! sizes, with errors that name the config key.

use nalgebra::{Matrix3, Rotation3, Vector3};
use semshare_geometry::{authors, rotation_60_in_120, stage_one_matrix};

pub use semshare_geometry::Intrinsics;

/// The rig's two cameras and how they sit relative to each other.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigGeometry {
    /// CAM-120's intrinsics.
    pub cam120: Intrinsics,
    /// CAM-60's intrinsics.
    pub cam60: Intrinsics,
    /// CAM-60's orientation in CAM-120's frame as Euler angles `(x, y, z)`, radians,
    /// `R(120←60) = Rz · Ry · Rx`.
    pub euler_xyz_rad: [f64; 3],
    /// CAM-60's optical centre in CAM-120's frame, metres. Not used by the homography.
    pub translation_m: [f64; 3],
}

/// The rig's geometry is unusable. `field` is the config key relative to `rig.` (e.g.
/// `cam60.intrinsics.fx`), so the config layer can name the full key.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct RigGeometryError {
    /// The offending field, relative to the rig table.
    pub field: String,
    /// What is wrong with it.
    pub reason: String,
}

impl RigGeometryError {
    fn new(field: String, reason: String) -> RigGeometryError {
        RigGeometryError { field, reason }
    }
}

/// How many CAM-60 pixels per axis [`RigGeometry::validate`] samples to measure the overlap.
const OVERLAP_SAMPLES_PER_AXIS: u32 = 32;

impl RigGeometry {
    /// The authors' calibration (`shared/REFERENCE.md`): both cameras measured on 1920×1208
    /// images. The authors publish no translation; 6 cm along x is our assumption, used only by
    /// the simulator.
    pub const AUTHORS: RigGeometry = RigGeometry {
        cam120: authors::CAM120,
        cam60: authors::CAM60,
        euler_xyz_rad: authors::EULER_XYZ_RAD,
        translation_m: authors::TRANSLATION_M,
    };

    /// `R(120←60) = Rz · Ry · Rx` of the Euler angles.
    pub fn rotation_60_in_120(&self) -> Rotation3<f64> {
        rotation_60_in_120(self.euler_xyz_rad)
    }

    /// `R(60←120)`: turns a direction in CAM-120 coordinates into CAM-60 coordinates.
    pub fn rotation_120_to_60(&self) -> Rotation3<f64> {
        self.rotation_60_in_120().inverse()
    }

    /// Checks every number, that `H` is invertible at the intrinsics' own sizes, and that
    /// CAM-60's view overlaps CAM-120's image. Returns the fraction of CAM-60's image that
    /// CAM-120 sees.
    pub fn validate(&self) -> Result<f64, RigGeometryError> {
        check_intrinsics(&self.cam120, "cam120.intrinsics")?;
        check_intrinsics(&self.cam60, "cam60.intrinsics")?;
        for (i, value) in self.euler_xyz_rad.iter().enumerate() {
            if !value.is_finite() {
                return Err(RigGeometryError::new(
                    "extrinsics.euler_xyz_rad".into(),
                    format!("component {i} is {value}, not a finite number"),
                ));
            }
        }
        for (i, value) in self.translation_m.iter().enumerate() {
            if !value.is_finite() {
                return Err(RigGeometryError::new(
                    "extrinsics.translation_m".into(),
                    format!("component {i} is {value}, not a finite number"),
                ));
            }
        }
        let h = self.homography_120_to_60(
            (self.cam120.width, self.cam120.height),
            (self.cam60.width, self.cam60.height),
        )?;
        let overlap = h.overlap_fraction();
        if overlap == 0.0 {
            return Err(RigGeometryError::new(
                "extrinsics.euler_xyz_rad".into(),
                format!(
                    "CAM-60's view does not overlap CAM-120's image (none of \
                     {OVERLAP_SAMPLES_PER_AXIS}×{OVERLAP_SAMPLES_PER_AXIS} sampled CAM-60 pixels \
                     lands in it)"
                ),
            ));
        }
        Ok(overlap)
    }

    /// Stage I, `H(120→60) = K60 · R(60←120) · K120⁻¹`, for CAM-120 images of `size120` and
    /// CAM-60 images of `size60` (each `(width, height)`; the intrinsics are rescaled to them).
    pub fn homography_120_to_60(
        &self,
        size120: (u32, u32),
        size60: (u32, u32),
    ) -> Result<StageOneHomography, RigGeometryError> {
        for (field, (width, height)) in [("cam120", size120), ("cam60", size60)] {
            if width == 0 || height == 0 {
                return Err(RigGeometryError::new(
                    format!("{field}.width"),
                    format!("an image size of {width}×{height} is empty"),
                ));
            }
        }
        let k120 = self.cam120.rescaled(size120.0, size120.1);
        let k60 = self.cam60.rescaled(size60.0, size60.1);
        let forward = stage_one_matrix(&k120, &k60, self.euler_xyz_rad).ok_or_else(|| {
            RigGeometryError::new(
                "cam120.intrinsics".into(),
                "the calibration matrix is singular".into(),
            )
        })?;
        let inverse = forward
            .try_inverse()
            .filter(|m| m.iter().all(|v| v.is_finite()));
        match inverse {
            Some(inverse) if forward.iter().all(|v| v.is_finite()) => Ok(StageOneHomography {
                forward: Homography(forward),
                inverse: Homography(inverse),
                size120,
                size60,
            }),
            _ => Err(RigGeometryError::new(
                "extrinsics".into(),
                "the homography K60·R·K120⁻¹ is singular or not finite".into(),
            )),
        }
    }
}

/// A plane projective map of pixel coordinates (homogeneous, column vectors).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Homography(pub Matrix3<f64>);

impl Homography {
    /// Maps pixel `(x, y)`. `None` when the point maps to infinity or behind the target camera
    /// (homogeneous `w ≤ 0`; for `K·R·K⁻¹` that is a ray the target camera cannot see).
    pub fn apply(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let p = self.0 * Vector3::new(x, y, 1.0);
        (p.z > 0.0 && p.z.is_finite()).then(|| (p.x / p.z, p.y / p.z))
    }

    /// The matrix as f32 rows, for the warping kernels.
    pub fn to_f32_rows(&self) -> [[f32; 3]; 3] {
        let m = &self.0;
        std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)] as f32))
    }
}

/// Stage I for one pair of working resolutions: the map CAM-120 → CAM-60 and its inverse.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageOneHomography {
    /// `H(120→60)`: CAM-120 pixel → CAM-60 pixel.
    pub forward: Homography,
    /// `H⁻¹`: CAM-60 pixel → CAM-120 pixel; what warping CAM-120 into CAM-60's view samples with.
    pub inverse: Homography,
    /// CAM-120 image size `(width, height)` the maps are for.
    pub size120: (u32, u32),
    /// CAM-60 image size `(width, height)` the maps are for.
    pub size60: (u32, u32),
}

impl StageOneHomography {
    /// The fraction of a grid of CAM-60 pixels whose ray lands inside CAM-120's image.
    pub fn overlap_fraction(&self) -> f64 {
        let (w60, h60) = self.size60;
        let (w120, h120) = self.size120;
        let n = OVERLAP_SAMPLES_PER_AXIS;
        let mut inside = 0u32;
        for j in 0..n {
            for i in 0..n {
                let x = (f64::from(i) + 0.5) / f64::from(n) * f64::from(w60) - 0.5;
                let y = (f64::from(j) + 0.5) / f64::from(n) * f64::from(h60) - 0.5;
                if let Some((u, v)) = self.inverse.apply(x, y)
                    && (-0.5..=f64::from(w120) - 0.5).contains(&u)
                    && (-0.5..=f64::from(h120) - 0.5).contains(&v)
                {
                    inside += 1;
                }
            }
        }
        f64::from(inside) / f64::from(n * n)
    }
}

/// Checks that `intrinsics` (the config table `field`) are finite with positive focal lengths
/// and a non-empty image size.
fn check_intrinsics(intrinsics: &Intrinsics, field: &str) -> Result<(), RigGeometryError> {
    if intrinsics.width == 0 || intrinsics.height == 0 {
        return Err(RigGeometryError::new(
            format!("{field}.width"),
            format!(
                "the intrinsics' image size {}×{} is empty",
                intrinsics.width, intrinsics.height
            ),
        ));
    }
    for (name, value) in [
        ("fx", intrinsics.fx),
        ("fy", intrinsics.fy),
        ("cx", intrinsics.cx),
        ("cy", intrinsics.cy),
    ] {
        if !value.is_finite() {
            return Err(RigGeometryError::new(
                format!("{field}.{name}"),
                format!("{value} is not a finite number"),
            ));
        }
    }
    for (name, value) in [("fx", intrinsics.fx), ("fy", intrinsics.fy)] {
        if value <= 0.0 {
            return Err(RigGeometryError::new(
                format!("{field}.{name}"),
                format!("a focal length must be positive, not {value}"),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn project(k: &Intrinsics, point: Vector3<f64>) -> (f64, f64) {
        let p = k.matrix() * point;
        (p.x / p.z, p.y / p.z)
    }

    #[test]
    fn a_point_seen_by_both_cameras_lands_where_h_says() {
        let rig = RigGeometry::AUTHORS;
        for (size120, size60) in [
            ((1920, 1208), (1920, 1208)),
            ((960, 604), (960, 604)),
            ((768, 486), (384, 242)),
        ] {
            let h = rig.homography_120_to_60(size120, size60).unwrap();
            let k120 = rig.cam120.rescaled(size120.0, size120.1);
            let k60 = rig.cam60.rescaled(size60.0, size60.1);
            let r = rig.rotation_120_to_60();
            for point in [
                Vector3::new(0.0, 0.0, 10.0),
                Vector3::new(-3.0, 1.2, 25.0),
                Vector3::new(4.5, -2.0, 60.0),
                Vector3::new(0.3, 0.8, 2.0),
            ] {
                // A pure rotation: the same point, expressed in each camera's frame.
                let (u120, v120) = project(&k120, point);
                let (u60, v60) = project(&k60, r * point);
                let (hu, hv) = h.forward.apply(u120, v120).unwrap();
                assert!(
                    (hu - u60).abs() < 1e-6 && (hv - v60).abs() < 1e-6,
                    "{size120:?}→{size60:?}: H says ({hu}, {hv}), the cameras ({u60}, {v60})"
                );
                let (bu, bv) = h.inverse.apply(u60, v60).unwrap();
                assert!((bu - u120).abs() < 1e-6 && (bv - v120).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn rescaling_round_trips_and_keeps_the_image_edges() {
        let k = RigGeometry::AUTHORS.cam60;
        let back = k.rescaled(768, 486).rescaled(1920, 1208);
        for (a, b) in [
            (k.fx, back.fx),
            (k.fy, back.fy),
            (k.cx, back.cx),
            (k.cy, back.cy),
        ] {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
        // The left image edge (x = -0.5) and right edge (x = w - 0.5) stay the image edges.
        let half = k.rescaled(960, 604);
        let edge = |k: &Intrinsics, x: f64| (x - k.cx) / k.fx;
        assert!((edge(&k, -0.5) - edge(&half, -0.5)).abs() < 1e-12);
        assert!((edge(&k, 1919.5) - edge(&half, 959.5)).abs() < 1e-12);
    }

    #[test]
    fn homographies_at_two_resolutions_agree_on_the_same_rays() {
        let rig = RigGeometry::AUTHORS;
        let full = rig
            .homography_120_to_60((1920, 1208), (1920, 1208))
            .unwrap();
        let small = rig.homography_120_to_60((768, 483), (768, 483)).unwrap();
        let s = 768.0 / 1920.0;
        let t = 483.0 / 1208.0;
        for (x, y) in [(100.0, 200.0), (960.0, 604.0), (1500.0, 900.0)] {
            let (u, v) = full.forward.apply(x, y).unwrap();
            let (us, vs) = small
                .forward
                .apply((x + 0.5) * s - 0.5, (y + 0.5) * t - 0.5)
                .unwrap();
            assert!((us - ((u + 0.5) * s - 0.5)).abs() < 1e-6);
            assert!((vs - ((v + 0.5) * t - 0.5)).abs() < 1e-6);
        }
    }

    #[test]
    fn the_authors_rig_matches_their_formula_and_fields_of_view() {
        let rig = RigGeometry::AUTHORS;
        // Their H = K60 · Rᵀ · K120⁻¹ with R = Rz·Ry·Rx, at the calibration size.
        let (x, y, z) = (-0.01f64, 0.01f64, 0.005f64);
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, x.cos(), -x.sin(), 0.0, x.sin(), x.cos());
        let ry = Matrix3::new(y.cos(), 0.0, y.sin(), 0.0, 1.0, 0.0, -y.sin(), 0.0, y.cos());
        let rz = Matrix3::new(z.cos(), -z.sin(), 0.0, z.sin(), z.cos(), 0.0, 0.0, 0.0, 1.0);
        let r = rz * ry * rx;
        let theirs =
            rig.cam60.matrix() * r.transpose() * rig.cam120.matrix().try_inverse().unwrap();
        let ours = rig
            .homography_120_to_60((1920, 1208), (1920, 1208))
            .unwrap()
            .forward
            .0;
        assert!((theirs - ours).abs().max() < 1e-9, "{theirs} vs {ours}");
        // CAM-120 is ~90° horizontally over the full sensor width, CAM-60 ~56°: the narrow
        // camera sits inside the wide one.
        assert!((rig.cam120.horizontal_fov_deg() - 89.6).abs() < 1.0);
        assert!((rig.cam60.horizontal_fov_deg() - 56.2).abs() < 1.0);
        let overlap = rig.validate().unwrap();
        assert!(overlap > 0.99, "overlap {overlap}");
    }

    #[test]
    fn invalid_rigs_name_the_field() {
        let base = RigGeometry::AUTHORS;
        let mut rig = base;
        rig.cam60.fx = 0.0;
        assert_eq!(rig.validate().unwrap_err().field, "cam60.intrinsics.fx");
        let mut rig = base;
        rig.cam120.cy = f64::NAN;
        assert_eq!(rig.validate().unwrap_err().field, "cam120.intrinsics.cy");
        let mut rig = base;
        rig.cam120.width = 0;
        assert_eq!(rig.validate().unwrap_err().field, "cam120.intrinsics.width");
        let mut rig = base;
        rig.euler_xyz_rad[1] = f64::INFINITY;
        assert_eq!(
            rig.validate().unwrap_err().field,
            "extrinsics.euler_xyz_rad"
        );
        let mut rig = base;
        rig.translation_m[2] = f64::NAN;
        assert_eq!(
            rig.validate().unwrap_err().field,
            "extrinsics.translation_m"
        );
        // CAM-60 turned to look backwards sees nothing of CAM-120.
        let mut rig = base;
        rig.euler_xyz_rad = [0.0, std::f64::consts::PI, 0.0];
        let err = rig.validate().unwrap_err();
        assert_eq!(err.field, "extrinsics.euler_xyz_rad");
        assert!(err.reason.contains("does not overlap"), "{err}");
        // Turned 90° sideways: also no overlap.
        let mut rig = base;
        rig.euler_xyz_rad = [0.0, std::f64::consts::FRAC_PI_2, 0.0];
        assert!(rig.validate().is_err());
        assert!(
            base.homography_120_to_60((0, 10), (10, 10))
                .unwrap_err()
                .field
                .starts_with("cam120")
        );
    }
}
