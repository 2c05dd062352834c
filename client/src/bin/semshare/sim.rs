//! `semshare sim`: export rendered samples of the synthetic rig, time the renderer, and
//! pre-render a sequence for `publish --sim`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use semshare_sim::export::frame_views;
use semshare_sim::{ExportSettings, FRAME_RATE, PairRender, Rig, Scene, render_pair_into};

use crate::images::RgbImage;
use crate::progress::StatusLine;

/// What `semshare sim export` was asked for.
#[derive(Debug)]
pub struct ExportArgs {
    pub pairs: u32,
    pub seed: u64,
    pub size: (u32, u32),
    pub size60: Option<(u32, u32)>,
    pub frames_per_scene: u32,
    pub out: PathBuf,
    pub color_labels: bool,
}

pub fn export(args: ExportArgs) -> Result<()> {
    let settings = ExportSettings {
        pairs: args.pairs,
        seed: args.seed,
        size120: args.size,
        size60: args.size60.unwrap_or(args.size),
        frames_per_scene: args.frames_per_scene,
        rig: Rig::authors(),
        out: args.out,
        colour_labels: args.color_labels,
    };
    let mut line = StatusLine::new();
    let start = Instant::now();
    semshare_sim::export(&settings, |done, total| {
        let per_pair = start.elapsed().as_secs_f64() / f64::from(done);
        let left = per_pair * f64::from(total - done);
        line.show(
            &format!(
                "{}  {done}/{total} pairs  {:.2} s/pair  {left:.0} s left",
                bar(done, total),
                per_pair
            ),
            done == total,
        );
    })
    .with_context(|| format!("cannot export to {}", settings.out.display()))?;
    line.finish();
    eprintln!(
        "wrote {} pairs and manifest.json to {} in {:.1} s",
        settings.pairs,
        settings.out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

fn bar(done: u32, total: u32) -> String {
    const WIDTH: u32 = 30;
    let filled = (u64::from(done) * u64::from(WIDTH) / u64::from(total.max(1))) as usize;
    format!(
        "[{}{}]",
        "#".repeat(filled),
        "-".repeat(WIDTH as usize - filled)
    )
}

/// `semshare sim bench`: render `pairs` frames of one scene and print each pair's render time.
pub fn bench(seed: u64, size: (u32, u32), pairs: u32) -> Result<()> {
    let rig = Rig::authors();
    let scene = Scene::generate(seed, pairs as f32 / FRAME_RATE as f32);
    let mut pair = PairRender::new(size, size);
    let mut times = Vec::with_capacity(pairs as usize);
    for frame in 0..pairs {
        let start = Instant::now();
        let world = scene.world_at(f64::from(frame) / FRAME_RATE);
        let (_, views) = frame_views(&scene, &rig, frame, size, size);
        render_pair_into(&world, &views, seed ^ u64::from(frame), &mut pair);
        let ms = start.elapsed().as_secs_f64() * 1e3;
        println!(
            "pair {frame}: {ms:.1} ms ({}x{}, {} threads)",
            size.0,
            size.1,
            rayon::current_num_threads()
        );
        times.push(ms);
    }
    times.sort_by(f64::total_cmp);
    println!("median {:.1} ms per pair", times[times.len() / 2]);
    Ok(())
}

/// Renders `frames` consecutive 30 fps frames of the scene of `seed` (CAM-120 and CAM-60 at
/// `size`), for `publish --sim` to loop over.
pub fn prerender(
    seed: u64,
    size: (u32, u32),
    size60: (u32, u32),
    frames: u32,
) -> Result<Vec<[RgbImage; 2]>> {
    anyhow::ensure!(frames > 0, "--sim-frames must be at least 1");
    let rig = Rig::authors();
    let scene = Scene::generate(seed, frames as f32 / FRAME_RATE as f32);
    let mut pair = PairRender::new(size, size60);
    let mut line = StatusLine::new();
    let mut out = Vec::with_capacity(frames as usize);
    for frame in 0..frames {
        let world = scene.world_at(f64::from(frame) / FRAME_RATE);
        let (_, views) = frame_views(&scene, &rig, frame, size, size60);
        render_pair_into(&world, &views, seed ^ u64::from(frame), &mut pair);
        let image = |camera: &semshare_sim::render::CameraImage| RgbImage {
            width: camera.width,
            height: camera.height,
            pixels: camera.rgb.clone(),
        };
        out.push([image(&pair.cam120), image(&pair.cam60)]);
        line.show(
            &format!(
                "{}  rendered {}/{frames} frames of seed {seed}",
                bar(frame + 1, frames),
                frame + 1
            ),
            frame + 1 == frames,
        );
    }
    line.finish();
    Ok(out)
}
