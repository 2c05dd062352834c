//! `cargo fuzz run --features libfuzzer png`: see [`semshare_fuzz::png`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    semshare_fuzz::png(data);
});
