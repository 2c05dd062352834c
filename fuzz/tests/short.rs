//! The fuzz targets' checks, briefly, under proptest: each seed as it is, then seeds under
//! random mutations (bit flips, bytes and interesting integers written at random places,
//! truncation, insertion) and plain random bytes. The long runs are `cargo fuzz`'s
//! (tests/README.md, "Fuzzing").

use std::io::Cursor;
use std::path::Path;

use proptest::prelude::*;
use semshare_client::recording::RecordingReader;
use semshare_fuzz::{fuzz_rig, seeds};
use semshare_proto::{FramePairHeader, LabelMapHeader};
use semshare_service::config::ServeConfig;
use semshare_service::engine::weights::WeightFile;
use semshare_service::image::decode_rgb_png;

/// One edit of an input.
#[derive(Clone, Debug)]
enum Mutation {
    FlipBit(usize),
    SetByte(usize, u8),
    /// An interesting little-endian integer over 4 bytes (lengths, offsets, counts).
    SetU32(usize, u32),
    /// An interesting little-endian integer over 8 bytes.
    SetU64(usize, u64),
    Truncate(usize),
    Insert(usize, Vec<u8>),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let position = any::<usize>();
    let u32s = prop_oneof![
        Just(0u32),
        Just(1),
        Just(u32::MAX),
        Just(0x8000_0000),
        Just(8192),
        Just(8193),
        any::<u32>()
    ];
    let u64s = prop_oneof![
        Just(0u64),
        Just(u64::MAX),
        Just(1 << 63),
        Just(u64::from(u32::MAX) + 1),
        any::<u64>()
    ];
    prop_oneof![
        position.prop_map(Mutation::FlipBit),
        (position, any::<u8>()).prop_map(|(at, byte)| Mutation::SetByte(at, byte)),
        (position, u32s).prop_map(|(at, value)| Mutation::SetU32(at, value)),
        (position, u64s).prop_map(|(at, value)| Mutation::SetU64(at, value)),
        position.prop_map(Mutation::Truncate),
        (position, prop::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(at, bytes)| Mutation::Insert(at, bytes)),
    ]
}

fn apply(input: &mut Vec<u8>, mutation: &Mutation) {
    if input.is_empty() {
        if let Mutation::Insert(_, bytes) = mutation {
            input.extend_from_slice(bytes);
        }
        return;
    }
    let len = input.len();
    let mut write = |at: usize, bytes: &[u8]| {
        let at = at % len;
        let end = (at + bytes.len()).min(len);
        input[at..end].copy_from_slice(&bytes[..end - at]);
    };
    match mutation {
        Mutation::FlipBit(at) => input[(at / 8) % len] ^= 1 << (at % 8),
        Mutation::SetByte(at, byte) => write(*at, &[*byte]),
        Mutation::SetU32(at, value) => write(*at, &value.to_le_bytes()),
        Mutation::SetU64(at, value) => write(*at, &value.to_le_bytes()),
        Mutation::Truncate(at) => input.truncate(at % len),
        Mutation::Insert(at, bytes) => {
            let at = at % (len + 1);
            input.splice(at..at, bytes.iter().copied());
        }
    }
}

/// Seeds of `target` with 1–8 mutations each, or random bytes.
fn inputs(target: &'static str) -> impl Strategy<Value = Vec<u8>> {
    let seeds: Vec<Vec<u8>> = seeds::all()
        .into_iter()
        .find(|(name, _)| *name == target)
        .expect("a known target")
        .1
        .into_iter()
        .map(|(_, bytes)| bytes)
        .collect();
    let mutated = (
        prop::sample::select(seeds),
        prop::collection::vec(mutation(), 1..8),
    )
        .prop_map(|(mut input, mutations)| {
            for mutation in &mutations {
                apply(&mut input, mutation);
            }
            input
        });
    prop_oneof![
        4 => mutated,
        1 => prop::collection::vec(any::<u8>(), 0..512),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn frame_pair(input in inputs("frame_pair")) {
        semshare_fuzz::frame_pair(&input);
    }

    #[test]
    fn label_map(input in inputs("label_map")) {
        semshare_fuzz::label_map(&input);
    }

    #[test]
    fn config(input in inputs("config")) {
        semshare_fuzz::config(&input);
    }

    #[test]
    fn recording(input in inputs("recording")) {
        semshare_fuzz::recording(&input);
    }

    #[test]
    fn png(input in inputs("png")) {
        semshare_fuzz::png(&input);
    }
}

proptest! {
    // Each case deserialises a safetensors header and walks a model's key tree: fewer cases.
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn weights(input in inputs("weights")) {
        semshare_fuzz::weights(&input);
    }
}

/// The seeds reach past the first check of their parser (else the fuzzer starts from
/// rejections): every frame pair but the one made to be rejected validates, every label map,
/// config and weights file parses, the 8-bit RGB and RGBA PNGs decode.
#[test]
fn seeds_are_accepted_inputs() {
    for (target, seeds) in seeds::all() {
        assert!(!seeds.is_empty(), "{target} has seeds");
        for (name, bytes) in seeds {
            let what = format!("{target}/{name}");
            match target {
                "frame_pair" => {
                    let (wire, payload) = bytes[1..].split_at(FramePairHeader::SIZE);
                    let header = FramePairHeader::from_bytes(wire).unwrap();
                    let validated = header.validate(payload.len(), &fuzz_rig(bytes[0]));
                    assert_eq!(
                        validated.is_ok(),
                        name != "rejected_format",
                        "{what}: {validated:?}"
                    );
                }
                "label_map" => {
                    let (wire, payload) = bytes.split_at(LabelMapHeader::SIZE);
                    let header = LabelMapHeader::from_bytes(wire).unwrap();
                    header.validate(payload.len()).expect(&what);
                }
                "weights" => {
                    WeightFile::from_bytes("seed", bytes).expect(&what);
                }
                "config" => {
                    let text = std::str::from_utf8(&bytes).unwrap();
                    ServeConfig::from_toml_str(text, None).expect(&what);
                }
                "png" => {
                    let decoded = decode_rgb_png(Cursor::new(&bytes), Path::new("seed"));
                    assert_eq!(
                        decoded.is_ok(),
                        name.ends_with('8') && name.starts_with("rgb"),
                        "{what}"
                    );
                }
                "recording" => {
                    let read: Vec<_> = RecordingReader::new(&bytes[..])
                        .collect::<Result<_, _>>()
                        .expect(&what);
                    assert_eq!(read.len(), 3, "{what}: a pair and two label maps");
                }
                other => panic!("no acceptance rule for target {other}"),
            }
        }
    }
}

/// The committed corpus is what [`seeds::all`] makes (run `fuzz-seeds` after changing it).
#[test]
fn committed_seeds_are_current() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("seeds");
    for (target, seeds) in seeds::all() {
        for (name, bytes) in seeds {
            let path = root.join(target).join(&name);
            let committed = std::fs::read(&path)
                .unwrap_or_else(|err| panic!("{}: {err}; run fuzz-seeds", path.display()));
            assert!(
                committed == bytes,
                "{} is stale; run fuzz-seeds",
                path.display()
            );
        }
    }
}

/// The mutations are not all rejected at the first check: of 2000 inputs per target (a fixed
/// proptest seed), at least 0.25 % must get through the parser to the checks behind it (PNG's
/// checksums make it the rarest: 11 of 2000 when this was written; the others 75–367).
#[test]
fn mutations_reach_past_the_first_check() {
    use proptest::strategy::ValueTree;
    use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
    type Check = fn(&[u8]) -> semshare_fuzz::Outcome;
    let targets: [(&'static str, Check); 6] = [
        ("frame_pair", semshare_fuzz::frame_pair),
        ("label_map", semshare_fuzz::label_map),
        ("weights", semshare_fuzz::weights),
        ("config", semshare_fuzz::config),
        ("png", semshare_fuzz::png),
        ("recording", semshare_fuzz::recording),
    ];
    for (target, check) in targets {
        let rng = TestRng::deterministic_rng(RngAlgorithm::ChaCha);
        let mut runner = TestRunner::new_with_rng(Config::default(), rng);
        let strategy = inputs(target);
        let runs = 2000;
        let accepted = (0..runs)
            .filter(|_| {
                let input = strategy.new_tree(&mut runner).unwrap().current();
                check(&input) == semshare_fuzz::Outcome::Accepted
            })
            .count();
        println!("{target}: {accepted} of {runs} mutated inputs accepted");
        assert!(
            accepted >= runs / 400,
            "{target}: only {accepted} of {runs} mutated inputs got past the parser"
        );
    }
}
