//! `cargo fuzz run --features libfuzzer config`: see [`semshare_fuzz::config`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    semshare_fuzz::config(data);
});
