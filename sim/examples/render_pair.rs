//! Renders pairs of a seed and prints the time of each step; writes the last pair to a folder.
//!
//! `cargo run --release -p semshare-sim --example render_pair -- SEED WxH DIR [REPEAT]`
//! (timings are only meaningful on an otherwise idle machine).

use std::time::Instant;

use semshare_sim::export::{frame_views, write_sample};
use semshare_sim::{PairRender, Rig, Scene, render_pair_into};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = args.get(1).map_or(1, |s| s.parse().expect("seed"));
    let size = args.get(2).map_or((960, 604), |s| {
        let (w, h) = s.split_once('x').expect("WxH");
        (w.parse().expect("width"), h.parse().expect("height"))
    });
    let out = std::path::PathBuf::from(args.get(3).map_or("/tmp/semshare-sim", String::as_str));
    let repeat: u32 = args.get(4).map_or(3, |s| s.parse().expect("repeat"));
    std::fs::create_dir_all(&out).expect("output folder");
    let rig = Rig::authors();
    let mut pair = PairRender::new(size, size);
    for frame in 0..repeat {
        let start = Instant::now();
        let scene = Scene::generate(seed, 1.0);
        let world = scene.world_at(f64::from(frame) / 30.0);
        let (_, views) = frame_views(&scene, &rig, frame, size, size);
        let built = Instant::now();
        render_pair_into(&world, &views, seed, &mut pair);
        let rendered = Instant::now();
        write_sample(&out, &format!("{frame:04}"), &pair, true).expect("write");
        let written = Instant::now();
        println!(
            "{}x{} pair: scene {:.0} ms ({} shapes), render {:.0} ms, write {:.0} ms",
            size.0,
            size.1,
            (built - start).as_secs_f64() * 1e3,
            world.shape_count(),
            (rendered - built).as_secs_f64() * 1e3,
            (written - rendered).as_secs_f64() * 1e3
        );
    }
}
