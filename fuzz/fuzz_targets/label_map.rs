//! `cargo fuzz run --features libfuzzer label_map`: see [`semshare_fuzz::label_map`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    semshare_fuzz::label_map(data);
});
