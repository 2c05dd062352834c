//! `cargo fuzz run --features libfuzzer weights`: see [`semshare_fuzz::weights`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    semshare_fuzz::weights(data);
});
