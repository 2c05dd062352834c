//! `semshared serve` as a real child process, driven through iceoryx2 as `proto/README.md`
//! says: valid and bad frame pairs, every dual mode, signals, the sensor's silence and the
//! Python client. One test binary, each former test file a module, so that the harness and
//! iceoryx2's generic code compile and link once (`serve_no_alloc.rs` stays apart: it installs
//! its own global allocator).

#[path = "../dual_support/mod.rs"]
mod dual_support;
#[path = "../serve_support/mod.rs"]
mod serve_support;

mod bad_frames;
mod dual;
mod end_to_end;
mod metrics;
mod python_roundtrip;
mod reload;
mod sensor;
mod signals;
