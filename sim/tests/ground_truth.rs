//! The simulator's ground truth checked against independent computations: flow from the depth
//! maps and the rig, parallax from the translation, labels of known placements, the CAM-60 /
//! CAM-120 pixel ratio, occlusion by depth test, determinism and the export's files.

use nalgebra::{Matrix3, Vector3};
use semshare_sim::geometry::{Shape, V3};
use semshare_sim::objects::{CarStyle, PersonStyle, Placement, car, person};
use semshare_sim::render::{OCCLUDED, OUTSIDE, UNKNOWN_FLOW, VISIBLE};
use semshare_sim::rig::apply_homography;
use semshare_sim::world::{Lighting, Material, Road, Surface, World, WorldBuilder};
use semshare_sim::{Class, EgoPose, PairRender, Rig, RigViews, Scene, render_pair};

const SIZE: (u32, u32) = (192, 121);

fn ego() -> EgoPose {
    EgoPose {
        position: [0.0, -1.75, 0.0],
        heading_rad: 0.0,
        speed_mps: 0.0,
        pitch_rad: 0.0,
        camera_height_m: 1.5,
    }
}

fn empty_world() -> WorldBuilder {
    WorldBuilder::new(Road::straight(), Lighting::daylight(0.6, 0.5))
}

fn wall(builder: &mut WorldBuilder, distance: f32) {
    builder.push(
        Shape::cuboid(
            V3::new(distance + 0.5, 0.0, 10.0),
            V3::new(0.5, 60.0, 10.0),
            0.0,
        ),
        Surface {
            class: Class::Background,
            material: Material::Facade {
                wall: [0.5, 0.4, 0.3],
                salt: 1,
            },
            origin: V3::zeros(),
            yaw: 0.0,
        },
    );
}

fn scene_pair(seed: u64, size: (u32, u32)) -> PairRender {
    let scene = Scene::generate(seed, 1.0);
    let ego = scene.ego_at(0.0);
    let views = RigViews::mounted(&Rig::authors(), &ego, size, size);
    render_pair(&scene.world_at(0.0), &views, seed)
}

fn pixel(k: &semshare_sim::Intrinsics, p: [f64; 2]) -> Vector3<f64> {
    Vector3::new((p[0] - k.cx) / k.fx, (p[1] - k.cy) / k.fy, 1.0)
}

#[test]
fn same_seed_same_pair_other_seed_other_pair() {
    let a = scene_pair(11, (64, 40));
    let b = scene_pair(11, (64, 40));
    assert!(a == b, "a seed must render identically");
    let c = scene_pair(12, (64, 40));
    assert_ne!(a.cam120.rgb, c.cam120.rgb);
}

#[test]
fn flow_and_reverse_map_equal_reprojection_of_the_depth_maps() {
    let rig = Rig::authors();
    let scene = Scene::generate(5, 1.0);
    let views = RigViews::mounted(&rig, &scene.ego_at(0.0), SIZE, SIZE);
    let pair = render_pair(&scene.world_at(0.0), &views, 5);
    let (k120, k60) = (views.cam120.intrinsics, views.cam60.intrinsics);
    let r = rig.rotation_120_from_60();
    let t = rig.translation();
    let h = rig.homography_120_to_60(SIZE, SIZE);
    let width = SIZE.0 as usize;
    let (mut finite, mut sky) = (0, 0);
    for (i, &depth) in pair.cam60.depth.iter().enumerate() {
        let p = [(i % width) as f64, (i / width) as f64];
        let flow = pair.flow_60_to_120[i];
        // A CAM-60 ray: to CAM-120 coordinates through the rig, at the depth map's depth.
        let ray60 = pixel(&k60, p);
        let point120 = if depth.is_finite() {
            finite += 1;
            r * (ray60 * f64::from(depth)) + t
        } else {
            sky += 1;
            // At infinity the translation vanishes: H is exact and the flow is zero.
            assert!(
                flow[0].abs() < 1e-3 && flow[1].abs() < 1e-3,
                "sky flow {flow:?}"
            );
            r * ray60
        };
        let q = [
            k120.fx * point120.x / point120.z + k120.cx,
            k120.fy * point120.y / point120.z + k120.cy,
        ];
        let hq = apply_homography(&h, q).unwrap();
        let expected = [hq[0] - p[0], hq[1] - p[1]];
        for c in 0..2 {
            assert!(
                (f64::from(flow[c]) - expected[c]).abs() < 2e-3 * (1.0 + expected[c].abs()),
                "pixel {p:?}: flow {flow:?}, from depth {expected:?}"
            );
        }
    }
    assert!(
        finite > 1000 && sky > 100,
        "{finite} surface and {sky} sky pixels"
    );

    // The reverse map from CAM-120's depth.
    let mut checked = 0;
    for (i, &depth) in pair.cam120.depth.iter().enumerate() {
        if !depth.is_finite() {
            continue;
        }
        let q = [(i % width) as f64, (i / width) as f64];
        let point60 = r.transpose() * (pixel(&k120, q) * f64::from(depth) - t);
        let p = [
            k60.fx * point60.x / point60.z + k60.cx,
            k60.fy * point60.y / point60.z + k60.cy,
        ];
        let map = pair.map_120_to_60[i];
        assert!((f64::from(map[0]) - p[0]).abs() < 0.02 && (f64::from(map[1]) - p[1]).abs() < 0.02);
        checked += 1;
    }
    assert!(checked > 1000);
}

#[test]
fn parallax_of_a_wall_is_focal_length_times_baseline_over_depth() {
    // No rotation: the homography is K60·K120⁻¹ and a wall at depth Z shifts by fx60·b/Z.
    let rig = Rig {
        euler_xyz_rad: [0.0; 3],
        ..Rig::authors()
    };
    let mut builder = empty_world();
    wall(&mut builder, 4.0);
    let views = RigViews::mounted(&rig, &ego(), SIZE, SIZE);
    let pair = render_pair(&builder.build(), &views, 1);
    let fx60 = views.cam60.intrinsics.fx;
    let mut seen = 0;
    for (i, &depth) in pair.cam60.depth.iter().enumerate() {
        if (depth - 4.0).abs() > 1e-3 || pair.visibility_60_in_120[i] != VISIBLE {
            continue;
        }
        let expected = fx60 * 0.06 / 4.0;
        let flow = pair.flow_60_to_120[i];
        assert!(
            (f64::from(flow[0]) - expected).abs() < 1e-3,
            "{flow:?} vs {expected}"
        );
        assert!(flow[1].abs() < 1e-3);
        seen += 1;
    }
    assert!(seen > (SIZE.0 * SIZE.1 / 3) as usize, "{seen} wall pixels");
}

fn sedan() -> CarStyle {
    CarStyle {
        length: 4.6,
        width: 1.8,
        body_height: 0.55,
        cabin_height: 0.5,
        cabin_fraction: 0.5,
        cabin_setback: 0.2,
        wheel_radius: 0.32,
        paint: [0.6, 0.1, 0.1],
    }
}

fn walker() -> PersonStyle {
    PersonStyle {
        height: 1.75,
        build: 1.0,
        skin: [0.5, 0.35, 0.3],
        shirt: [0.2, 0.3, 0.6],
        trousers: [0.1, 0.1, 0.1],
        hair: [0.05, 0.03, 0.02],
    }
}

fn label_at(pair: &PairRender, views: &RigViews, camera: usize, point: [f64; 3]) -> u8 {
    let (view, image) = if camera == 120 {
        (&views.cam120, &pair.cam120)
    } else {
        (&views.cam60, &pair.cam60)
    };
    let p = view
        .intrinsics
        .project(&view.to_camera([point[0] as f32, point[1] as f32, point[2] as f32, 1.0]))
        .expect("in front");
    let (col, row) = (p[0].round() as usize, p[1].round() as usize);
    image.labels[row * image.width as usize + col]
}

#[test]
fn labels_of_known_placements() {
    let mut builder = empty_world();
    car(
        &mut builder,
        Placement {
            origin: V3::new(15.0, -1.75, 0.0),
            yaw: 0.0,
        },
        &sedan(),
    );
    person(
        &mut builder,
        Placement {
            origin: V3::new(12.0, 1.0, 0.0),
            yaw: 1.0,
        },
        &walker(),
        None,
    );
    let world: World = builder.build();
    let views = RigViews::mounted(&Rig::authors(), &ego(), SIZE, SIZE);
    let pair = render_pair(&world, &views, 3);
    for camera in [120, 60] {
        // The car's body, the person's torso, the road between, the sky above.
        assert_eq!(
            label_at(&pair, &views, camera, [12.7, -1.75, 0.6]),
            Class::Car as u8
        );
        assert_eq!(
            label_at(&pair, &views, camera, [12.0, 1.0, 1.15]),
            Class::Person as u8
        );
        assert_eq!(
            label_at(&pair, &views, camera, [8.0, -1.0, 0.0]),
            Class::Road as u8
        );
        assert_eq!(
            label_at(&pair, &views, camera, [50.0, 0.0, 15.0]),
            Class::Background as u8
        );
        // Beside the road: the sidewalk is background.
        assert_eq!(
            label_at(&pair, &views, camera, [10.0, -5.0, 0.15]),
            Class::Background as u8
        );
    }
    assert!(pair.cam120.labels.iter().all(|&l| l <= 5));
}

#[test]
fn cam60_covers_a_distant_person_with_more_pixels() {
    let mut builder = empty_world();
    person(
        &mut builder,
        Placement {
            origin: V3::new(40.0, -1.0, 0.0),
            yaw: 0.0,
        },
        &walker(),
        Some(0.5),
    );
    let views = RigViews::mounted(&Rig::authors(), &ego(), (480, 302), (480, 302));
    let pair = render_pair(&builder.build(), &views, 3);
    let count = |labels: &[u8]| labels.iter().filter(|&&l| l == Class::Person as u8).count();
    let (n120, n60) = (count(&pair.cam120.labels), count(&pair.cam60.labels));
    // Area grows with the focal length ratio squared, (1796.7 / 967.1)² ≈ 3.45.
    assert!(n120 > 0, "the person is visible in CAM-120");
    assert!(
        n60 as f64 > 2.5 * n120 as f64,
        "CAM-60 {n60} vs CAM-120 {n120} pixels"
    );
}

#[test]
fn occluded_pixels_fail_the_depth_test_in_the_other_camera() {
    let rig = Rig::authors();
    let mut builder = empty_world();
    wall(&mut builder, 12.0);
    // A pole 1.5 m ahead hides a strip of the wall from one camera only.
    builder.push(
        semshare_sim::geometry::cylinder_between(
            V3::new(1.5, -1.75, 0.0),
            V3::new(1.5, -1.75, 4.0),
            0.04,
        ),
        Surface {
            class: Class::Background,
            material: Material::Metal([0.5, 0.5, 0.5]),
            origin: V3::zeros(),
            yaw: 0.0,
        },
    );
    let views = RigViews::mounted(&rig, &ego(), SIZE, SIZE);
    let pair = render_pair(&builder.build(), &views, 3);
    let h_inverse: Matrix3<f64> = rig.homography_120_to_60(SIZE, SIZE).try_inverse().unwrap();
    let width = SIZE.0 as usize;
    let mut occluded = 0;
    for (i, &state) in pair.visibility_60_in_120.iter().enumerate() {
        let flow = pair.flow_60_to_120[i];
        assert!(flow[0] < UNKNOWN_FLOW);
        if state == OUTSIDE {
            continue;
        }
        let p = [
            (i % width) as f64 + f64::from(flow[0]),
            (i / width) as f64 + f64::from(flow[1]),
        ];
        let q = apply_homography(&h_inverse, p).unwrap();
        let (col, row) = (q[0].round() as usize, q[1].round() as usize);
        // The point's depth in CAM-120 against what CAM-120 sees at that pixel.
        let point = pair.cam60.points[i];
        let depth_in_120 = views.cam120.to_camera(point).z;
        // CAM-120's depths around q (q is rounded to a pixel; depth varies fast on the ground).
        let (mut lowest, mut highest) = (f64::INFINITY, 0.0f64);
        for r in row.saturating_sub(1)..=(row + 1).min(SIZE.1 as usize - 1) {
            for c in col.saturating_sub(1)..=(col + 1).min(width - 1) {
                let d = f64::from(pair.cam120.depth[r * width + c]);
                lowest = lowest.min(d);
                highest = highest.max(d);
            }
        }
        if state == OCCLUDED {
            // Something at least a metre nearer (the pole) covers q.
            assert!(
                lowest < depth_in_120 - 1.0,
                "occluded at {i}: nearest {lowest}, point {depth_in_120}"
            );
            occluded += 1;
        } else {
            assert!(
                (lowest - 0.05..=highest + 0.05).contains(&depth_in_120),
                "visible at {i}: CAM-120 sees {lowest}..{highest}, point {depth_in_120}"
            );
        }
    }
    assert!(occluded > 20, "{occluded} occluded pixels");
}

#[test]
fn the_ego_drives_at_most_30_kmh_and_frames_are_30_fps_apart() {
    for seed in 0..20 {
        let scene = Scene::generate(seed, 1.0);
        let (a, b) = (
            scene.ego_at(0.0),
            scene.ego_at(1.0 / semshare_sim::FRAME_RATE),
        );
        let step = ((b.position[0] - a.position[0]).powi(2)
            + (b.position[1] - a.position[1]).powi(2))
        .sqrt();
        assert!(a.speed_mps <= 30.0 / 3.6 + 1e-6);
        assert!(
            (step - a.speed_mps / 30.0).abs() < 0.02 * a.speed_mps / 30.0 + 1e-6,
            "{step}"
        );
    }
}

#[test]
fn a_frame_later_moving_actors_have_moved() {
    let scene = Scene::generate(21, 1.0);
    let size = (96, 60);
    let views = RigViews::mounted(&Rig::authors(), &scene.ego_at(0.0), size, size);
    let first = render_pair(&scene.world_at(0.0), &views, 1);
    let later = render_pair(&scene.world_at(0.5), &views, 1);
    // Same cameras, same noise: only the actors moved.
    assert_ne!(first.cam120.labels, later.cam120.labels);
}

#[test]
fn flow_and_reverse_map_are_inverse_where_both_cameras_see_the_point() {
    let rig = Rig::authors();
    let pair = scene_pair(8, SIZE);
    let h = rig.homography_120_to_60(SIZE, SIZE);
    let h_inverse: Matrix3<f64> = h.try_inverse().unwrap();
    let width = SIZE.0 as usize;
    let mut errors = Vec::new();
    for (i, &state) in pair.visibility_60_in_120.iter().enumerate() {
        if state != VISIBLE {
            continue;
        }
        let p = [(i % width) as f64, (i / width) as f64];
        let flow = pair.flow_60_to_120[i];
        let q = apply_homography(
            &h_inverse,
            [p[0] + f64::from(flow[0]), p[1] + f64::from(flow[1])],
        )
        .unwrap();
        let pixel = [q[0].round(), q[1].round()];
        let j = pixel[1] as usize * width + pixel[0] as usize;
        if pair.visibility_120_in_60[j] != VISIBLE {
            continue;
        }
        // That pixel's point p' solves p' + f(p') = H·pixel; the flow barely changes from p to
        // p' (up to depth edges), so p' ≈ H·pixel − f(p).
        let h_pixel = apply_homography(&h, pixel).unwrap();
        let expected = [
            h_pixel[0] - f64::from(flow[0]),
            h_pixel[1] - f64::from(flow[1]),
        ];
        let back = pair.map_120_to_60[j];
        errors.push((f64::from(back[0]) - expected[0]).hypot(f64::from(back[1]) - expected[1]));
    }
    errors.sort_by(f64::total_cmp);
    assert!(
        errors.len() > (SIZE.0 * SIZE.1 / 2) as usize,
        "{} round trips",
        errors.len()
    );
    // Rounding q to a CAM-120 pixel moves up to 0.5 px there, about 0.93 px in CAM-60.
    let median = errors[errors.len() / 2];
    let p90 = errors[errors.len() * 9 / 10];
    assert!(
        median < 0.7 && p90 < 1.2,
        "median {median}, 90th percentile {p90}"
    );
}
