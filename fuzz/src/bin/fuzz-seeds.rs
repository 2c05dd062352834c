//! Writes every target's seed corpus: `cargo run -p semshare-fuzz --bin fuzz-seeds [DIR]`
//! (default `fuzz/seeds`), one folder per target, one file per seed. The committed seeds are
//! this program's output; run it again after a change to a parser's input format.

use std::path::PathBuf;

fn main() -> std::io::Result<()> {
    let root = std::env::args_os()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("seeds"));
    for (target, seeds) in semshare_fuzz::seeds::all() {
        let dir = root.join(target);
        if dir.exists() {
            std::fs::remove_dir_all(&dir)?;
        }
        std::fs::create_dir_all(&dir)?;
        let bytes: usize = seeds.iter().map(|(_, seed)| seed.len()).sum();
        for (name, seed) in &seeds {
            std::fs::write(dir.join(name), seed)?;
        }
        println!("{}: {} seeds, {bytes} B", dir.display(), seeds.len());
    }
    Ok(())
}
