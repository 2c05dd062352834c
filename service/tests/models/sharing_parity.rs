//! The sharing module's geometry and warps against an independent PyTorch implementation
//! (`train/semshare_train/sharing.py`, numpy homography + `grid_sample`), on the fixtures of
//! `train/semshare_train/sharing_fixtures.py`.
//!
//! Tolerances: the homography to 1e-9 relative (both f64); map coordinates to 1e-3 grid pixels
//! (f64 maths on both sides, stored as f32); validity identical except for pixels within 1e-3
//! px of an image edge; warped features to 1e-4 (f32 bilinear weights).

use std::path::Path;

use safetensors::{Dtype, SafeTensors};
use semshare_service::engine::Shape;
use semshare_service::model::rig::{RigGeometry, StageOneHomography};
use semshare_service::model::sharing::{
    Correspondence, FlowField, map_60_to_120, map_120_to_60, warp_features,
};

const SIZE120: (u32, u32) = (240, 152);
const SIZE60: (u32, u32) = (200, 126);
const GRID120: (usize, usize) = (19, 30);
const GRID60: (usize, usize) = (16, 25);

struct Fixture {
    bytes: Vec<u8>,
}

impl Fixture {
    fn load() -> Fixture {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sharing/maps.safetensors");
        Fixture {
            bytes: std::fs::read(&path)
                .unwrap_or_else(|err| panic!("cannot read {}: {err}", path.display())),
        }
    }

    fn tensor(&self, name: &str) -> (Vec<f64>, Vec<usize>) {
        let tensors = SafeTensors::deserialize(&self.bytes).unwrap();
        let view = tensors
            .tensor(name)
            .unwrap_or_else(|_| panic!("fixture lacks `{name}`"));
        let data = view.data();
        let values = match view.dtype() {
            Dtype::F64 => data
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
                .collect(),
            Dtype::F32 => data
                .chunks_exact(4)
                .map(|b| f64::from(f32::from_le_bytes(b.try_into().unwrap())))
                .collect(),
            Dtype::U8 => data.iter().map(|&b| f64::from(b)).collect(),
            other => panic!("`{name}` has dtype {other:?}"),
        };
        (values, view.shape().to_vec())
    }

    fn f32s(&self, name: &str) -> Vec<f32> {
        self.tensor(name).0.into_iter().map(|v| v as f32).collect()
    }
}

fn stage_one() -> StageOneHomography {
    RigGeometry::AUTHORS
        .homography_120_to_60(SIZE120, SIZE60)
        .unwrap()
}

#[test]
fn the_homography_equals_the_numpy_one() {
    let fixture = Fixture::load();
    let (expected, shape) = fixture.tensor("homography");
    assert_eq!(shape, [3, 3]);
    let h = stage_one().forward.0;
    for r in 0..3 {
        for c in 0..3 {
            let (ours, theirs) = (h[(r, c)], expected[r * 3 + c]);
            assert!(
                (ours - theirs).abs() <= 1e-9 * theirs.abs().max(1.0),
                "H[{r}][{c}] = {ours}, numpy says {theirs}"
            );
        }
    }
}

/// Distance of a map's point from the edge of the image it lands in, in that grid's pixels.
fn edge_distance(coords: [f32; 2], grid: (usize, usize)) -> f32 {
    let [x, y] = coords;
    let dx = (x + 0.5).min(grid.1 as f32 - 0.5 - x);
    let dy = (y + 0.5).min(grid.0 as f32 - 0.5 - y);
    dx.min(dy).abs()
}

/// Compares a map with the fixture's `{tag}.coords_{direction}` / `{tag}.valid_{direction}`.
fn compare_maps(
    ours: &Correspondence,
    fixture: &Fixture,
    tag: &str,
    direction: &str,
    source_grid: (usize, usize),
) {
    let name = format!("{tag}.{direction}");
    let coords = fixture.f32s(&format!("{tag}.coords_{direction}"));
    let valid = fixture.f32s(&format!("{tag}.valid_{direction}"));
    assert_eq!(valid.len(), ours.valid.len(), "{name}: grid size");
    let mut differing = 0;
    for k in 0..ours.valid.len() {
        let theirs = valid[k] != 0.0;
        if theirs != ours.valid[k] {
            assert!(
                edge_distance(ours.coords[k], source_grid) < 1e-3,
                "{name}: pixel {k} valid = {}, PyTorch says {theirs}, at {:?}",
                ours.valid[k],
                ours.coords[k]
            );
            differing += 1;
            continue;
        }
        if theirs {
            for axis in 0..2 {
                let (a, b) = (ours.coords[k][axis], coords[2 * k + axis]);
                assert!(
                    (a - b).abs() < 1e-3,
                    "{name}: pixel {k} axis {axis}: {a} vs PyTorch {b}"
                );
            }
        }
    }
    assert!(differing <= 2, "{name}: {differing} validity flags differ");
}

fn check_warp(ours: &[f32], fixture: &Fixture, name: &str) {
    let theirs = fixture.f32s(name);
    assert_eq!(ours.len(), theirs.len(), "{name}: size");
    let worst = ours
        .iter()
        .zip(&theirs)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "{name}: max |Δ| = {worst}");
}

fn run(tag: &str, flow: Option<FlowField<'_>>, fixture: &Fixture) {
    let s1 = stage_one();
    let features120 = fixture.f32s("features120");
    let features60 = fixture.f32s("features60");

    let mut forward = Correspondence::new(GRID60.0, GRID60.1);
    map_60_to_120(&s1, flow, GRID120, &mut forward);
    compare_maps(&forward, fixture, tag, "60_to_120", GRID120);
    let mut warped = vec![0.0; GRID60.0 * GRID60.1 * 6];
    warp_features(
        &features120,
        Shape::new(GRID120.0, GRID120.1, 6),
        &forward,
        &mut warped,
    );
    check_warp(&warped, fixture, &format!("{tag}.warped_120_in_60"));

    let mut backward = Correspondence::new(GRID120.0, GRID120.1);
    map_120_to_60(&s1, flow, GRID60, &mut backward);
    compare_maps(&backward, fixture, tag, "120_to_60", GRID60);
    let mut warped = vec![0.0; GRID120.0 * GRID120.1 * 6];
    warp_features(
        &features60,
        Shape::new(GRID60.0, GRID60.1, 6),
        &backward,
        &mut warped,
    );
    check_warp(&warped, fixture, &format!("{tag}.warped_60_in_120"));
    let overlap = backward.valid_fraction();
    assert!(overlap > 0.2 && overlap < 0.5, "{tag}: overlap {overlap}");
}

#[test]
fn stage_one_maps_and_warps_equal_pytorch() {
    run("stage1", None, &Fixture::load());
}

#[test]
fn homography_plus_flow_maps_and_warps_equal_pytorch() {
    let fixture = Fixture::load();
    let (flow, shape) = fixture.tensor("flow");
    let flow: Vec<f32> = flow.into_iter().map(|v| v as f32).collect();
    let field = FlowField {
        data: &flow,
        height: shape[0],
        width: shape[1],
    };
    run("flow", Some(field), &fixture);
}
