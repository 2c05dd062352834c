//! `semshared`: the semshare daemon and its offline tools.

fn main() {}
