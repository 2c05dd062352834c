//! The loosely coupled dual model (stage I sharing, each FFM type) against the PyTorch reference
//! `train/semshare_train/dual.py`, on the fixtures of `train/semshare_train/dual_fixtures.py`.
//!
//! The dual-model file is assembled here from committed weights exactly as the fixture script
//! assembles its PyTorch model: `seg.` = `fixtures/lraspp/weights.safetensors`, `ffm60.` /
//! `ffm120.` = `fixtures/fusion/weights_<type>.safetensors`.
//!
//! Tolerances: logits max |Δ| ≤ 1e-3 (the segmentation network's own parity bound); labels
//! identical except where PyTorch's top-two margin is within twice the largest logit error.

use std::path::PathBuf;

use safetensors::{Dtype, SafeTensors};
use semshare_service::engine::Isa;
use semshare_service::engine::weights::WeightFile;
use semshare_service::image::{RgbImage, read_rgb_png};
use semshare_service::model::dual::{DualMode, DualModel, DualWorkspace, FlowKind};
use semshare_service::model::fusion::FfmKind;
use semshare_service::model::rig::RigGeometry;

const MAX_ABS: f32 = 1e-3;

use crate::dual_support::fixtures;

/// A dual-model file: every tensor of `parts` under its prefix, plus `metadata`.
fn assemble(parts: &[(&str, PathBuf, &str)], metadata: &[(&str, &str)]) -> Vec<u8> {
    crate::dual_support::serialize(&crate::dual_support::tensors(parts, |_| {}), metadata)
}

fn dual_file(kind: FfmKind, metadata: &[(&str, &str)]) -> WeightFile {
    let fusion = fixtures().join(format!("fusion/weights_{kind}.safetensors"));
    let bytes = assemble(
        &[
            ("seg.", fixtures().join("lraspp/weights.safetensors"), ""),
            ("ffm60.", fusion.clone(), "ffm60."),
            ("ffm120.", fusion, "ffm120."),
        ],
        metadata,
    );
    WeightFile::from_bytes(format!("dual_loosely_{kind}.safetensors"), bytes).unwrap()
}

/// The fixture pair (CAM-120, CAM-60) and their sizes `(width, height)`.
fn fixture_pair() -> (RgbImage, RgbImage, (u32, u32), (u32, u32)) {
    let (cam120, cam60) = (
        read_rgb_png(fixtures().join("dual/cam120.png")).unwrap(),
        read_rgb_png(fixtures().join("dual/cam60.png")).unwrap(),
    );
    let size120 = (cam120.width as u32, cam120.height as u32);
    let size60 = (cam60.width as u32, cam60.height as u32);
    (cam120, cam60, size120, size60)
}

fn loosely_metadata(kind: FfmKind) -> Vec<(&'static str, &'static str)> {
    vec![
        ("semshare.mode", "loosely"),
        ("semshare.flow", "none"),
        ("semshare.classes", "6"),
        ("semshare.ffm60", kind.name()),
        ("semshare.ffm120", kind.name()),
    ]
}

fn read(bytes: &[u8], name: &str) -> Vec<f32> {
    let tensors = SafeTensors::deserialize(bytes).unwrap();
    let view = tensors
        .tensor(name)
        .unwrap_or_else(|_| panic!("fixture lacks `{name}`"));
    match view.dtype() {
        Dtype::F32 => view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect(),
        Dtype::U8 => view.data().iter().map(|&b| f32::from(b)).collect(),
        other => panic!("`{name}`: {other:?}"),
    }
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn loosely_coupled_with_stage_one_sharing_matches_pytorch_for_every_ffm() {
    let (cam120, cam60, size120, size60) = fixture_pair();
    for kind in FfmKind::ALL {
        let file = dual_file(kind, &loosely_metadata(kind));
        let model = DualModel::from_file(&file).unwrap();
        assert_eq!(model.mode(), DualMode::Loosely);
        assert_eq!(model.ffm_kinds(), Some((kind, kind)));
        let expected = std::fs::read(
            fixtures().join(format!("dual/expected_loosely_stage1_{kind}.safetensors")),
        )
        .unwrap();
        for isa in Isa::all_supported() {
            let mut ws = model
                .workspace(&RigGeometry::AUTHORS, size120, size60)
                .unwrap();
            model.forward(isa, cam120.view().unwrap(), cam60.view().unwrap(), &mut ws);
            check_outputs(
                kind.name(),
                &model,
                isa,
                &ws,
                &expected,
                &fused_outputs(&ws),
                Slack::STAGE_ONE,
            );
        }
    }
}

#[test]
fn a_baseline_file_runs_the_segmentation_network_on_each_camera() {
    let (cam120, cam60, size120, size60) = fixture_pair();
    let seg_only = [("seg.", fixtures().join("lraspp/weights.safetensors"), "")];
    let meta = [("semshare.mode", "baseline"), ("semshare.classes", "6")];
    let file = WeightFile::from_bytes("baseline.safetensors", assemble(&seg_only, &meta)).unwrap();
    let model = DualModel::from_file(&file).unwrap();
    assert_eq!(model.mode(), DualMode::Baseline);
    assert_eq!(model.ffm_kinds(), None);
    let isa = Isa::best();
    let mut ws = model
        .workspace(&RigGeometry::AUTHORS, size120, size60)
        .unwrap();
    model.forward(isa, cam120.view().unwrap(), cam60.view().unwrap(), &mut ws);
    assert!(ws.join.shared60().is_none() && ws.join.overlap120().is_none());
    // The same network alone, on each image: the same logits. Not compared bit for bit: in one
    // CI run (tests in parallel on a loaded machine) they differed by 3e-7 while they were equal
    // in every local run, so the engine is not bitwise reproducible between passes yet (see the
    // issue note); 1e-5 is far below anything a label could notice and far above that noise.
    for (image, ours) in [(&cam120, ws.logits120().0), (&cam60, ws.logits60().0)] {
        let mut alone = model.seg().workspace(image.height, image.width);
        model
            .seg()
            .forward(isa, image.view().unwrap(), &mut alone)
            .unwrap();
        let err = max_abs(alone.logits().0, ours);
        assert!(
            err <= 1e-5,
            "baseline logits differ from the network alone by {err}"
        );
    }

    // A baseline file may not carry fusion modules it would not use.
    let fusion = fixtures().join("fusion/weights_basic.safetensors");
    let extra = [
        ("seg.", fixtures().join("lraspp/weights.safetensors"), ""),
        ("ffm60.", fusion, "ffm60."),
    ];
    let file =
        WeightFile::from_bytes("baseline_extra.safetensors", assemble(&extra, &meta)).unwrap();
    let err = DualModel::from_file(&file).unwrap_err().to_string();
    assert!(err.contains("ffm60."), "{err}");
}

#[test]
fn a_dual_file_with_wrong_metadata_or_tensors_is_refused_naming_the_key() {
    let kind = FfmKind::Residual;
    let mut meta = loosely_metadata(kind);
    meta.retain(|(k, _)| *k != "semshare.flow");
    let err = DualModel::from_file(&dual_file(kind, &meta))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("`semshare.flow`") && err.contains("missing"),
        "{err}"
    );

    let mut meta = loosely_metadata(kind);
    meta[0] = ("semshare.mode", "sideways");
    let err = DualModel::from_file(&dual_file(kind, &meta))
        .unwrap_err()
        .to_string();
    assert!(err.contains("`semshare.mode`"), "{err}");

    // The metadata says bottleneck; the tensors are a residual module's.
    let mut meta = loosely_metadata(kind);
    meta[3] = ("semshare.ffm60", "bottleneck");
    let err = DualModel::from_file(&dual_file(kind, &meta))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("ffm60.reshape.weight") || err.contains("ffm60.expand.0.weight"),
        "{err}"
    );
}

/// A dual-model file from the fixtures: `seg.`, the residual fusion modules, and `extra`.
fn coupled_file(
    name: &str,
    extra: &[(&str, PathBuf, &str)],
    metadata: &[(&str, &str)],
) -> WeightFile {
    let fusion = fixtures().join("fusion/weights_residual.safetensors");
    let mut parts = vec![
        ("seg.", fixtures().join("lraspp/weights.safetensors"), ""),
        ("ffm60.", fusion.clone(), "ffm60."),
        ("ffm120.", fusion, "ffm120."),
    ];
    parts.extend(extra.iter().cloned());
    WeightFile::from_bytes(name, assemble(&parts, metadata)).unwrap()
}

/// How far a pass may stray from the fixture besides each output's own tolerance.
#[derive(Clone, Copy)]
struct Slack {
    /// Overlap pixels that may differ, per 1000.
    overlap_per_mille: usize,
    /// A differing label is allowed where PyTorch's top-two margin is within this many times
    /// the largest logit error.
    margin_factor: f32,
}

impl Slack {
    /// Stage I alone: the overlap is exact geometry.
    const STAGE_ONE: Slack = Slack {
        overlap_per_mille: 0,
        margin_factor: 2.0,
    };
    /// With a flow, a pixel right on the border of the other image may flip: 0.5 %.
    const WITH_FLOW: Slack = Slack {
        overlap_per_mille: 5,
        margin_factor: 4.0,
    };
}

/// Compares the overlap, every named output (NHWC f32) of the last pass and both label maps
/// with the fixture.
/// The outputs every loosely coupled parity test compares: the segmentation network's CAM-120
/// logits, both shared maps and both fused logit maps, each within [`MAX_ABS`].
fn fused_outputs(ws: &DualWorkspace) -> [(&'static str, &[f32], f32); 5] {
    [
        ("seg_logits120", ws.seg_logits120().0, MAX_ABS),
        ("shared60", ws.join.shared60().unwrap(), MAX_ABS),
        ("logits60", ws.logits60().0, MAX_ABS),
        ("shared120", ws.join.shared120().unwrap(), MAX_ABS),
        ("logits120", ws.logits120().0, MAX_ABS),
    ]
}

fn check_outputs(
    label: &str,
    model: &DualModel,
    isa: Isa,
    ws: &DualWorkspace,
    expected: &[u8],
    ours: &[(&str, &[f32], f32)],
    slack: Slack,
) {
    let overlap: Vec<f32> = ws
        .join
        .overlap120()
        .unwrap()
        .iter()
        .map(|&v| f32::from(u8::from(v)))
        .collect();
    let theirs = read(expected, "overlap120");
    let overlap_diff = overlap.iter().zip(&theirs).filter(|(a, b)| a != b).count();
    assert!(
        overlap_diff * 1000 <= slack.overlap_per_mille * overlap.len(),
        "{label} {isa:?}: {overlap_diff} overlap pixels differ"
    );
    let mut worst = 0.0f32;
    for &(name, values, tolerance) in ours {
        let err = max_abs(values, &read(expected, name));
        assert!(
            err <= tolerance,
            "{label} {isa:?}: {name} max |Δ| = {err} > {tolerance}"
        );
        eprintln!("{label} {isa:?}: {name} max |Δ| = {err:.2e}");
        worst = worst.max(err);
    }
    let (w120, h120) = (ws.size120().0 as usize, ws.size120().1 as usize);
    let (w60, h60) = (ws.size60().0 as usize, ws.size60().1 as usize);
    let mut labels120 = vec![0u8; w120 * h120];
    let mut labels60 = vec![0u8; w60 * h60];
    model.write_labels(isa, &ws.join, &mut labels120, w120, &mut labels60, w60);
    for (cam, ours) in [("120", &labels120), ("60", &labels60)] {
        let theirs = read(expected, &format!("labels{cam}"));
        let margin = read(expected, &format!("margin{cam}"));
        let mut differing = 0;
        for k in 0..ours.len() {
            if f32::from(ours[k]) != theirs[k] {
                assert!(
                    margin[k] <= slack.margin_factor * worst.max(1e-6),
                    "{label} {isa:?}: CAM-{cam} pixel {k} is {} but PyTorch says {} with margin {}",
                    ours[k],
                    theirs[k],
                    margin[k]
                );
                differing += 1;
            }
        }
        assert!(
            differing * 1000 <= ours.len(),
            "{label}: {differing} CAM-{cam} labels differ"
        );
    }
}

#[test]
fn loosely_coupled_with_a_pwc_net_matches_pytorch() {
    let (cam120, cam60, size120, size60) = fixture_pair();
    let flow = [(
        "flow.",
        fixtures().join("pwcnet/lite_weights.safetensors"),
        "",
    )];
    let meta = [
        ("semshare.mode", "loosely"),
        ("semshare.flow", "pwc"),
        ("semshare.flow_scale", "0.4"),
        ("semshare.classes", "6"),
        ("semshare.ffm60", "residual"),
        ("semshare.ffm120", "residual"),
    ];
    let model =
        DualModel::from_file(&coupled_file("loosely_pwc.safetensors", &flow, &meta)).unwrap();
    assert_eq!(model.flow(), FlowKind::Pwc);
    let expected =
        std::fs::read(fixtures().join("dual/expected_loosely_pwc_residual.safetensors")).unwrap();
    for isa in Isa::all_supported() {
        let mut ws = model
            .workspace(&RigGeometry::AUTHORS, size120, size60)
            .unwrap();
        model.forward(isa, cam120.view().unwrap(), cam60.view().unwrap(), &mut ws);
        let stage_one = ws.cam60.stage_one_images().unwrap();
        assert_eq!(
            stage_one.grid,
            (64, 128),
            "0.4 × 126×200, rounded up to multiples of 64"
        );
        let flow = ws.flow().unwrap();
        assert_eq!((flow.height, flow.width), (16, 32));
        check_outputs(
            "loosely+pwc",
            &model,
            isa,
            &ws,
            &expected,
            &[
                [
                    ("net60", stage_one.cam60, 1e-6),
                    ("warped120", stage_one.warped120, 1e-5),
                    ("flow", flow.data, 1e-4),
                ]
                .as_slice(),
                &fused_outputs(&ws),
            ]
            .concat(),
            Slack::WITH_FLOW,
        );
    }
}

#[test]
fn tightly_coupled_matches_pytorch() {
    let (cam120, cam60, size120, size60) = fixture_pair();
    let tight = fixtures().join("dual/tightly_weights.safetensors");
    let extra = [
        ("light.", tight.clone(), "light."),
        ("flow.", tight, "flow."),
    ];
    let meta = [
        ("semshare.mode", "tightly"),
        ("semshare.flow", "tight"),
        ("semshare.classes", "6"),
        ("semshare.ffm60", "residual"),
        ("semshare.ffm120", "residual"),
    ];
    let model = DualModel::from_file(&coupled_file("tightly.safetensors", &extra, &meta)).unwrap();
    assert_eq!(
        (model.mode(), model.flow()),
        (DualMode::Tightly, FlowKind::Tight)
    );
    let expected =
        std::fs::read(fixtures().join("dual/expected_tightly_residual.safetensors")).unwrap();
    for isa in Isa::all_supported() {
        let mut ws = model
            .workspace(&RigGeometry::AUTHORS, size120, size60)
            .unwrap();
        model.forward(isa, cam120.view().unwrap(), cam60.view().unwrap(), &mut ws);
        let tight = ws.join.tight().unwrap();
        let flow = ws.flow().unwrap();
        assert_eq!((flow.height, flow.width), (32, 50), "CAM-60's 1/4 grid");
        check_outputs(
            "tightly",
            &model,
            isa,
            &ws,
            &expected,
            &[
                ("warped120_2", tight.warped120(2).0, MAX_ABS),
                ("warped120_3", tight.warped120(3).0, MAX_ABS),
                ("warped120_4", tight.warped120(4).0, MAX_ABS),
                ("flow", flow.data, 1e-3),
                ("seg_logits120", ws.seg_logits120().0, MAX_ABS),
                ("logits60", ws.logits60().0, MAX_ABS),
                ("logits120", ws.logits120().0, MAX_ABS),
            ],
            Slack::WITH_FLOW,
        );
    }
}

#[test]
fn coupled_files_with_the_wrong_flow_are_refused_naming_the_key() {
    let tight = fixtures().join("dual/tightly_weights.safetensors");
    let extra = [
        ("light.", tight.clone(), "light."),
        ("flow.", tight, "flow."),
    ];
    // Tightly coupled tensors, loosely coupled metadata.
    let meta = [
        ("semshare.mode", "loosely"),
        ("semshare.flow", "tight"),
        ("semshare.classes", "6"),
        ("semshare.ffm60", "residual"),
        ("semshare.ffm120", "residual"),
    ];
    let err = DualModel::from_file(&coupled_file("mixed.safetensors", &extra, &meta))
        .unwrap_err()
        .to_string();
    assert!(err.contains("`semshare.flow`"), "{err}");
    // `pwc` without a PWC-Net under `flow.`.
    let meta = [
        ("semshare.mode", "loosely"),
        ("semshare.flow", "pwc"),
        ("semshare.classes", "6"),
        ("semshare.ffm60", "residual"),
        ("semshare.ffm120", "residual"),
    ];
    let err = DualModel::from_file(&coupled_file("nopwc.safetensors", &[], &meta))
        .unwrap_err()
        .to_string();
    assert!(err.contains("flow.conv1a.0.weight"), "{err}");
    let flow = [(
        "flow.",
        fixtures().join("pwcnet/lite_weights.safetensors"),
        "",
    )];
    let meta = [
        ("semshare.mode", "loosely"),
        ("semshare.flow", "pwc"),
        ("semshare.flow_scale", "1.5"),
        ("semshare.classes", "6"),
        ("semshare.ffm60", "residual"),
        ("semshare.ffm120", "residual"),
    ];
    let err = DualModel::from_file(&coupled_file("scale.safetensors", &flow, &meta))
        .unwrap_err()
        .to_string();
    assert!(err.contains("`semshare.flow_scale`"), "{err}");
}

#[test]
fn logit_offsets_shift_each_cameras_final_logits_and_a_misshaped_one_is_refused() {
    let (cam120, cam60, size120, size60) = fixture_pair();
    let kind = FfmKind::Residual;
    let fusion = fixtures().join(format!("fusion/weights_{kind}.safetensors"));
    let parts = [
        ("seg.", fixtures().join("lraspp/weights.safetensors"), ""),
        ("ffm60.", fusion.clone(), "ffm60."),
        ("ffm120.", fusion, "ffm120."),
    ];
    let bias60 = [0.0f32, -0.5, 1.25, 0.0, 2.5, 1.0];
    let bias120 = [0.0f32, 0.25, -1.0, 0.5, 0.0, 3.0];
    let with = |extra: &[(&str, &[f32])]| {
        let mut tensors = crate::dual_support::tensors(&parts, |_| {});
        for (name, values) in extra {
            let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            tensors.push((name.to_string(), Dtype::F32, vec![values.len()], bytes));
        }
        let bytes = crate::dual_support::serialize(&tensors, &loosely_metadata(kind));
        WeightFile::from_bytes("dual_offsets.safetensors", bytes).unwrap()
    };
    let run = |file: &WeightFile| {
        let model = DualModel::from_file(file).unwrap();
        let mut ws = model
            .workspace(&RigGeometry::AUTHORS, size120, size60)
            .unwrap();
        let isa = Isa::best();
        model.forward(isa, cam120.view().unwrap(), cam60.view().unwrap(), &mut ws);
        let (l60, s60) = ws.logits60();
        let (l120, s120) = ws.logits120();
        assert_eq!((s60.c, s120.c), (6, 6));
        (
            model.logit_bias().map(|b| b.map(<[f32]>::to_vec)),
            l60.to_vec(),
            l120.to_vec(),
        )
    };
    let (none, plain60, plain120) = run(&with(&[]));
    assert_eq!(none, [None, None]);
    let (read, biased60, biased120) = run(&with(&[
        ("logit_bias60", &bias60),
        ("logit_bias120", &bias120),
    ]));
    assert_eq!(read, [Some(bias60.to_vec()), Some(bias120.to_vec())]);
    // Everything before the offsets is the same computation, so the difference is the offset
    // (up to the last bit of the additions and the engine's pass-to-pass noise, see above).
    for (plain, biased, bias) in [
        (&plain60, &biased60, &bias60),
        (&plain120, &biased120, &bias120),
    ] {
        for (k, (p, b)) in plain.iter().zip(biased.iter()).enumerate() {
            let want = p + bias[k % 6];
            assert!(
                (b - want).abs() <= 1e-5 * (1.0 + want.abs()),
                "logit {k}: {b} against {p} + {}",
                bias[k % 6]
            );
        }
    }
    // One camera's offsets alone leave the other's logits as they were.
    let (_, only60, only120) = run(&with(&[("logit_bias60", &bias60)]));
    assert!(max_abs(&only120, &plain120) <= 1e-5);
    assert!(max_abs(&only60, &biased60) <= 1e-5);

    let err = DualModel::from_file(&with(&[("logit_bias60", &bias60[..5])]))
        .unwrap_err()
        .to_string();
    assert!(err.contains("logit_bias60"), "{err}");
    let err = DualModel::from_file(&with(&[(
        "logit_bias60",
        &[0.0, 1.0, f32::NAN, 0.0, 0.0, 0.0],
    )]))
    .unwrap_err()
    .to_string();
    assert!(err.contains("logit_bias60"), "{err}");
}
