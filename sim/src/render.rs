//! Ray casting both cameras (one ray per pixel centre) and the exact ground truth between them.
//!
//! # Ground truth (the sharing module's conventions)
//! - `flow_60_to_120[p] = H·q − p` for a CAM-60 pixel `p` whose surface point projects into
//!   CAM-120 at `q`, `H = H(120→60)` in pixels of the rendered images. So CAM-60 pixel `p`
//!   samples CAM-120 at `H⁻¹(p + f(p))`; for a point at infinity (sky) the flow is zero up to
//!   rounding, since `H` is exact for a pure rotation.
//! - `map_120_to_60[q]` is the absolute CAM-60 pixel position of CAM-120 pixel `q`'s surface
//!   point.
//! - Either is [`UNKNOWN_FLOW`] in both components where the point is at or behind the other
//!   camera's image plane.
//! - `visibility_*` says whether the point is [`VISIBLE`] in the other camera, [`OCCLUDED`]
//!   there (a ray from the other camera's centre meets another surface first) or [`OUTSIDE`] its
//!   image (or behind it). The map is given for occluded and outside points too.

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use crate::geometry::{Ray, V3};
use crate::random::{approx_normal_f32, mix64};
use crate::rig::{Intrinsics, Rig, apply_homography};
use crate::scene::EgoPose;
use crate::world::{Class, SURFACE_EPSILON, World};

/// Middlebury's marker for an unknown flow vector (any component above 1e9 is unknown).
pub const UNKNOWN_FLOW: f32 = 1e10;
/// The point is seen by the other camera.
pub const VISIBLE: u8 = 0;
/// The point is inside the other camera's image but hidden behind another surface.
pub const OCCLUDED: u8 = 1;
/// The point is outside the other camera's image, or behind it.
pub const OUTSIDE: u8 = 2;

const FAR: f32 = 1e5;
const ENCODE_STEPS: usize = 4096;

/// A camera placed in the world.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraView {
    /// Intrinsics at the rendered size.
    pub intrinsics: Intrinsics,
    /// Rotation taking camera-frame (OpenCV) directions to world directions.
    pub world_from_camera: Matrix3<f64>,
    /// Optical centre in world coordinates, metres.
    pub centre: Vector3<f64>,
}

impl CameraView {
    /// A world point (`w = 1`) or direction (`w = 0`) in this camera's frame.
    pub fn to_camera(&self, point: [f32; 4]) -> Vector3<f64> {
        let p = Vector3::new(
            f64::from(point[0]),
            f64::from(point[1]),
            f64::from(point[2]),
        );
        self.world_from_camera.transpose() * (p - self.centre * f64::from(point[3]))
    }
}

/// Both cameras of the rig, mounted on the ego vehicle, and stage I's homography.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigViews {
    /// CAM-120.
    pub cam120: CameraView,
    /// CAM-60.
    pub cam60: CameraView,
    /// `H(120→60)` in pixels of the rendered images.
    pub homography_120_to_60: Matrix3<f64>,
}

impl RigViews {
    /// The rig on the vehicle at `ego`: CAM-120 `camera_height_m` above the ground point,
    /// looking along the heading, pitched down by `pitch_rad`; CAM-60 where the rig puts it.
    pub fn mounted(rig: &Rig, ego: &EgoPose, size120: (u32, u32), size60: (u32, u32)) -> RigViews {
        let (s, c) = ego.heading_rad.sin_cos();
        let forward = Vector3::new(c, s, 0.0);
        let left = Vector3::new(-s, c, 0.0);
        let up = Vector3::z();
        // Columns: the camera's x (right), y (down), z (forward) in world coordinates.
        let level = Matrix3::from_columns(&[-left, -up, forward]);
        let (sp, cp) = ego.pitch_rad.sin_cos();
        // Pitching down turns the optical axis towards the camera's +y.
        let pitch = Matrix3::new(1.0, 0.0, 0.0, 0.0, cp, sp, 0.0, -sp, cp);
        let world_from_cam120 = level * pitch;
        let centre120 = Vector3::from(ego.position) + up * ego.camera_height_m;
        let [k120, k60] = rig.intrinsics_at(size120, size60);
        RigViews {
            cam120: CameraView {
                intrinsics: k120,
                world_from_camera: world_from_cam120,
                centre: centre120,
            },
            cam60: CameraView {
                intrinsics: k60,
                world_from_camera: world_from_cam120 * rig.rotation_120_from_60(),
                centre: centre120 + world_from_cam120 * rig.translation(),
            },
            homography_120_to_60: rig.homography_120_to_60(size120, size60),
        }
    }
}

/// One camera's rendering.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// 8-bit sRGB, rows packed, 3 bytes a pixel.
    pub rgb: Vec<u8>,
    /// Class index per pixel.
    pub labels: Vec<u8>,
    /// Depth along the optical axis (camera z), metres; `+inf` for the sky.
    pub depth: Vec<f32>,
    /// The surface point seen at each pixel, homogeneous world coordinates: `(x, y, z, 1)`, or
    /// the viewing direction `(dx, dy, dz, 0)` for the sky.
    pub points: Vec<[f32; 4]>,
}

impl CameraImage {
    /// Buffers for a `width × height` image.
    pub fn new(width: u32, height: u32) -> CameraImage {
        let n = width as usize * height as usize;
        CameraImage {
            width,
            height,
            rgb: vec![0; 3 * n],
            labels: vec![0; n],
            depth: vec![0.0; n],
            points: vec![[0.0; 4]; n],
        }
    }
}

/// Both cameras' renderings and the ground truth between them.
#[derive(Clone, Debug, PartialEq)]
pub struct PairRender {
    /// CAM-120's image, labels, depth and points.
    pub cam120: CameraImage,
    /// CAM-60's image, labels, depth and points.
    pub cam60: CameraImage,
    /// Per CAM-60 pixel: the flow to the homography-warped CAM-120 image (see the module docs).
    pub flow_60_to_120: Vec<[f32; 2]>,
    /// Per CAM-60 pixel: [`VISIBLE`], [`OCCLUDED`] or [`OUTSIDE`] in CAM-120.
    pub visibility_60_in_120: Vec<u8>,
    /// Per CAM-120 pixel: the CAM-60 pixel position of its point.
    pub map_120_to_60: Vec<[f32; 2]>,
    /// Per CAM-120 pixel: [`VISIBLE`], [`OCCLUDED`] or [`OUTSIDE`] in CAM-60.
    pub visibility_120_in_60: Vec<u8>,
}

impl PairRender {
    /// Buffers for the given sizes; [`render_pair_into`] fills them.
    pub fn new(size120: (u32, u32), size60: (u32, u32)) -> PairRender {
        let n60 = size60.0 as usize * size60.1 as usize;
        let n120 = size120.0 as usize * size120.1 as usize;
        PairRender {
            cam120: CameraImage::new(size120.0, size120.1),
            cam60: CameraImage::new(size60.0, size60.1),
            flow_60_to_120: vec![[0.0; 2]; n60],
            visibility_60_in_120: vec![0; n60],
            map_120_to_60: vec![[0.0; 2]; n120],
            visibility_120_in_60: vec![0; n120],
        }
    }
}

/// Renders both cameras of `views` in `world` and their ground truth. `noise_seed` seeds the
/// sensor noise.
pub fn render_pair(world: &World, views: &RigViews, noise_seed: u64) -> PairRender {
    let k120 = views.cam120.intrinsics;
    let k60 = views.cam60.intrinsics;
    let mut out = PairRender::new((k120.width, k120.height), (k60.width, k60.height));
    render_pair_into(world, views, noise_seed, &mut out);
    out
}

/// [`render_pair`] into buffers made by [`PairRender::new`] for the views' sizes.
///
/// # Panics
/// If the buffers' sizes are not the views'.
pub fn render_pair_into(world: &World, views: &RigViews, noise_seed: u64, out: &mut PairRender) {
    render_camera(
        world,
        &views.cam120,
        mix64(noise_seed ^ 120),
        &mut out.cam120,
    );
    render_camera(world, &views.cam60, mix64(noise_seed ^ 60), &mut out.cam60);
    let h = views.homography_120_to_60;
    correspond(
        world,
        &out.cam60,
        &views.cam120,
        &mut out.flow_60_to_120,
        &mut out.visibility_60_in_120,
        |p, q| apply_homography(&h, q).map(|hq| [(hq[0] - p[0]) as f32, (hq[1] - p[1]) as f32]),
    );
    correspond(
        world,
        &out.cam120,
        &views.cam60,
        &mut out.map_120_to_60,
        &mut out.visibility_120_in_60,
        |_, p| Some([p[0] as f32, p[1] as f32]),
    );
}

/// Renders one camera into `out` (sized for the view).
pub fn render_camera(world: &World, view: &CameraView, noise_seed: u64, out: &mut CameraImage) {
    let k = view.intrinsics;
    assert_eq!(
        (out.width, out.height),
        (k.width, k.height),
        "buffer size differs from the view's"
    );
    let width = k.width as usize;
    let rotation = view.world_from_camera.cast::<f32>();
    let centre: V3 = view.centre.cast::<f32>();
    let light = &world.lighting;
    // Gamma 1/2.2 to 8-bit steps, tabulated.
    let encode: [f32; ENCODE_STEPS + 1] =
        std::array::from_fn(|i| (i as f32 / ENCODE_STEPS as f32).powf(1.0 / 2.2) * 255.0);
    out.rgb
        .par_chunks_mut(3 * width)
        .zip(out.labels.par_chunks_mut(width))
        .zip(out.depth.par_chunks_mut(width))
        .zip(out.points.par_chunks_mut(width))
        .enumerate()
        .for_each(|(row, (((rgb, labels), depth), points))| {
            for col in 0..width {
                let camera_direction = V3::new(
                    ((col as f64 - k.cx) / k.fx) as f32,
                    ((row as f64 - k.cy) / k.fy) as f32,
                    1.0,
                );
                let length = camera_direction.norm();
                let direction = rotation * (camera_direction / length);
                let ray = Ray {
                    origin: centre,
                    direction,
                };
                let radiance = match world.trace(&ray, 0.0, FAR) {
                    Some(hit) => {
                        let p = centre + direction * hit.t;
                        let normal = if hit.normal.dot(&direction) > 0.0 {
                            -hit.normal
                        } else {
                            hit.normal
                        };
                        labels[col] = world.class(&hit) as u8;
                        depth[col] = hit.t / length;
                        points[col] = [p.x, p.y, p.z, 1.0];
                        let albedo = world.albedo(&hit, &p);
                        let sun_cosine = normal.dot(&light.sun_direction);
                        let lit = if sun_cosine > 0.0 {
                            let shadow = Ray {
                                origin: p + normal * SURFACE_EPSILON,
                                direction: light.sun_direction,
                            };
                            if world.occluded(&shadow, SURFACE_EPSILON, FAR) {
                                0.0
                            } else {
                                sun_cosine
                            }
                        } else {
                            0.0
                        };
                        let sky_view = 0.75 + 0.25 * normal.z;
                        [0, 1, 2]
                            .map(|c| albedo[c] * (light.ambient[c] * sky_view + light.sun[c] * lit))
                    }
                    None => {
                        labels[col] = Class::Background as u8;
                        depth[col] = f32::INFINITY;
                        points[col] = [direction.x, direction.y, direction.z, 0.0];
                        light.sky(&direction)
                    }
                };
                let index = (row * width + col) as u64;
                let noise = mix64(noise_seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15));
                for c in 0..3 {
                    let exposed = 1.0 - (-light.exposure * radiance[c]).exp();
                    let encoded =
                        encode[((exposed * ENCODE_STEPS as f32) as usize).min(ENCODE_STEPS)];
                    let n = approx_normal_f32(mix64(noise ^ c as u64));
                    rgb[3 * col + c] =
                        (encoded + light.noise_sigma * n).round().clamp(0.0, 255.0) as u8;
                }
            }
        });
}

/// For every pixel of `from`, where its point lands in `to` (`value(pixel, projected)`) and
/// whether `to` sees it.
fn correspond(
    world: &World,
    from: &CameraImage,
    to: &CameraView,
    map: &mut [[f32; 2]],
    visibility: &mut [u8],
    value: impl Fn([f64; 2], [f64; 2]) -> Option<[f32; 2]> + Sync,
) {
    let width = from.width as usize;
    let centre: V3 = to.centre.cast::<f32>();
    map.par_chunks_mut(width)
        .zip(visibility.par_chunks_mut(width))
        .enumerate()
        .for_each(|(row, (map, visibility))| {
            for col in 0..width {
                let point = from.points[row * width + col];
                let projected = to.intrinsics.project(&to.to_camera(point));
                let Some(q) = projected else {
                    map[col] = [UNKNOWN_FLOW; 2];
                    visibility[col] = OUTSIDE;
                    continue;
                };
                map[col] = value([col as f64, row as f64], q).unwrap_or([UNKNOWN_FLOW; 2]);
                visibility[col] = if !to.intrinsics.contains(q) {
                    OUTSIDE
                } else if seen_from(world, &centre, point) {
                    VISIBLE
                } else {
                    OCCLUDED
                };
            }
        });
}

/// Whether nothing lies between `centre` and the homogeneous point.
fn seen_from(world: &World, centre: &V3, point: [f32; 4]) -> bool {
    let target = V3::new(point[0], point[1], point[2]);
    if point[3] == 0.0 {
        let ray = Ray {
            origin: *centre,
            direction: target,
        };
        return !world.occluded(&ray, 0.0, FAR);
    }
    let offset = target - centre;
    let distance = offset.norm();
    let ray = Ray {
        origin: *centre,
        direction: offset / distance,
    };
    !world.occluded(&ray, 0.0, distance * (1.0 - 1e-3) - 1e-3)
}
