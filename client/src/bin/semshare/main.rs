//! `semshare`: publish frames, watch label maps, benchmark the daemon.

fn main() {}
