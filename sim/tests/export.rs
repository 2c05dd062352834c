//! `export` writes every file of the layout, readable, consistent with a direct render.

use semshare_sim::export::frame_views;
use semshare_sim::formats::{read_flo, read_pfm, read_png};
use semshare_sim::{ExportSettings, Rig, Scene, export, render_pair, scene_seed};

#[test]
fn export_writes_the_layout_and_a_manifest() {
    let dir = std::env::temp_dir().join(format!("semshare-sim-export-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let settings = ExportSettings {
        pairs: 3,
        seed: 9,
        size120: (64, 40),
        size60: (48, 30),
        frames_per_scene: 2,
        rig: Rig::authors(),
        out: dir.clone(),
        colour_labels: true,
    };
    let mut progress = Vec::new();
    let manifest = export(&settings, |done, total| progress.push((done, total))).unwrap();
    assert_eq!(progress, vec![(1, 3), (2, 3), (3, 3)]);

    for stem in ["0000", "0001", "0002"] {
        for (camera, (w, h)) in [("120", (64, 40)), ("60", (48, 30))] {
            let rgb = read_png(&dir.join(format!("{stem}_{camera}.png"))).unwrap();
            assert_eq!((rgb.width, rgb.height, rgb.channels), (w, h, 3));
            let labels = read_png(&dir.join(format!("{stem}_{camera}_labels.png"))).unwrap();
            assert_eq!((labels.width, labels.height, labels.channels), (w, h, 1));
            assert!(labels.data.iter().all(|&l| l <= 5));
            let colour = read_png(&dir.join(format!("{stem}_{camera}_labels_color.png"))).unwrap();
            assert_eq!(colour.channels, 3);
            let occlusion = read_png(&dir.join(format!("{stem}_{camera}_occlusion.png"))).unwrap();
            assert!(occlusion.data.iter().all(|&v| v <= 2));
            let (dw, dh, depth) =
                read_pfm(&dir.join(format!("{stem}_{camera}_depth.pfm"))).unwrap();
            assert_eq!((dw, dh), (w, h));
            assert!(depth.iter().all(|&d| d > 0.0));
        }
        let (w, h, flow) = read_flo(&dir.join(format!("{stem}_flow_60_to_120.flo"))).unwrap();
        assert_eq!((w, h, flow.len()), (48, 30, 48 * 30));
        let (w, h, _) = read_flo(&dir.join(format!("{stem}_map_120_to_60.flo"))).unwrap();
        assert_eq!((w, h), (64, 40));
    }

    // Sample 1 is frame 1 of scene 0: the files equal a direct render of it.
    let seed = scene_seed(9, 0);
    let scene = Scene::generate(seed, 2.0 / 30.0);
    let (_, views) = frame_views(&scene, &settings.rig, 1, (64, 40), (48, 30));
    let pair = render_pair(
        &scene.world_at(1.0 / 30.0),
        &views,
        semshare_sim::random::mix64(seed ^ 1),
    );
    let (_, _, flow) = read_flo(&dir.join("0001_flow_60_to_120.flo")).unwrap();
    assert_eq!(flow, pair.flow_60_to_120);
    assert_eq!(
        read_png(&dir.join("0001_60_labels.png")).unwrap().data,
        pair.cam60.labels
    );
    assert_eq!(
        read_png(&dir.join("0001_120.png")).unwrap().data,
        pair.cam120.rgb
    );

    let text = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(json["format"], "semshare-sim.v1");
    let samples = json["samples"].as_array().unwrap();
    assert_eq!(samples.len(), 3);
    assert_eq!(samples[1]["frame"], 1);
    assert!((samples[1]["timestamp_s"].as_f64().unwrap() - 1.0 / 30.0).abs() < 1e-12);
    assert_eq!(samples[2]["scene"], 1);
    assert_eq!(json["intrinsics"]["cam60"]["width"], 48);
    assert_eq!(manifest.samples.len(), 3);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn zero_pairs_or_sizes_are_refused() {
    let settings = ExportSettings {
        pairs: 0,
        seed: 1,
        size120: (8, 8),
        size60: (8, 8),
        frames_per_scene: 1,
        rig: Rig::authors(),
        out: std::env::temp_dir().join("semshare-sim-never-written"),
        colour_labels: false,
    };
    assert!(matches!(
        export(&settings, |_, _| {}),
        Err(semshare_sim::SimExportError::Settings(_))
    ));
    let settings = ExportSettings {
        pairs: 1,
        size60: (0, 8),
        ..settings
    };
    assert!(matches!(
        export(&settings, |_, _| {}),
        Err(semshare_sim::SimExportError::Settings(_))
    ));
}
