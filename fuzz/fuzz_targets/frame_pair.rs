//! `cargo fuzz run --features libfuzzer frame_pair`: see [`semshare_fuzz::frame_pair`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    semshare_fuzz::frame_pair(data);
});
