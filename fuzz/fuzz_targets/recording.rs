//! `cargo fuzz run --features libfuzzer recording`: see [`semshare_fuzz::recording`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    semshare_fuzz::recording(data);
});
