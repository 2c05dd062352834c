//! What every test harness of the workspace shares (the service's serve tests, the client's
//! tests, the system tests), so that each rule is written once:
//! - [`ShmPrefix`], [`unique_prefix`], [`shm_files`], [`remove_shm_files`]: an iceoryx2
//!   prefix that no other test or process uses, and the `/dev/shm` files iceoryx2 leaves under it;
//! - [`PATIENCE`]: how long a helper waits for something that must happen (a hang guard, never a
//!   timing claim);
//! - [`CAM120`], [`CAM60`]: the camera sizes of the tests' rig;
//! - [`CountingAllocator`]: the global allocator of the no-allocation tests.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

/// How long a helper waits for something the code under test must do before it fails the test.
pub const PATIENCE: Duration = Duration::from_secs(60);

/// CAM-120's `(width, height)` in the tests' rig: small, so the network runs in milliseconds.
pub const CAM120: (u32, u32) = (64, 48);
/// CAM-60's `(width, height)`: distinct from CAM-120's, so swapped cameras are caught.
pub const CAM60: (u32, u32) = (48, 32);

/// A shared-memory prefix for `test` that no other test or process uses (the process id is in
/// it): `sst_<test>_<pid>_`.
pub fn unique_prefix(test: &str) -> String {
    format!("sst_{test}_{}_", std::process::id())
}

/// The files in `/dev/shm` whose names start with `prefix`.
pub fn shm_files(prefix: &str) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter(|entry| entry.file_name().to_string_lossy().starts_with(prefix))
        .map(|entry| entry.path())
        .collect()
}

/// Removes the files iceoryx2 left under `prefix` (once every node of the prefix is gone).
pub fn remove_shm_files(prefix: &str) {
    for path in shm_files(prefix) {
        let _ = std::fs::remove_file(path);
    }
}

/// An iceoryx2 prefix owned by one test ([`unique_prefix`]); its `/dev/shm` files are removed
/// when it is made and when it drops.
#[derive(Debug)]
pub struct ShmPrefix(String);

impl ShmPrefix {
    /// The prefix of `test`.
    pub fn new(test: &str) -> ShmPrefix {
        let prefix = ShmPrefix(unique_prefix(test));
        remove_shm_files(&prefix.0);
        prefix
    }

    /// The prefix string.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// Files in `/dev/shm` that start with the prefix.
    pub fn files(&self) -> Vec<PathBuf> {
        shm_files(&self.0)
    }
}

impl Drop for ShmPrefix {
    fn drop(&mut self) {
        remove_shm_files(&self.0);
    }
}

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
static BYTES: AtomicUsize = AtomicUsize::new(0);
static LARGE_ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
static LARGE_BYTES: AtomicUsize = AtomicUsize::new(usize::MAX);

thread_local! {
    static UNCOUNTED: Cell<bool> = const { Cell::new(false) };
}

/// What [`CountingAllocator`] counted so far in this process.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AllocationCounts {
    /// Allocations (a reallocation counts as one of its new size).
    pub allocations: usize,
    /// Bytes asked for by them.
    pub bytes: usize,
    /// Those of at least [`CountingAllocator::set_large`] bytes.
    pub large: usize,
}

impl std::ops::Sub for AllocationCounts {
    type Output = AllocationCounts;

    fn sub(self, earlier: AllocationCounts) -> AllocationCounts {
        AllocationCounts {
            allocations: self.allocations - earlier.allocations,
            bytes: self.bytes - earlier.bytes,
            large: self.large - earlier.large,
        }
    }
}

/// The system allocator, counting the allocations of every thread of the process but those
/// that called [`exclude_this_thread`](Self::exclude_this_thread). A test binary installs it:
/// `#[global_allocator] static GLOBAL: CountingAllocator = CountingAllocator;`.
#[derive(Debug)]
pub struct CountingAllocator;

impl CountingAllocator {
    /// The counts so far; subtract two of them for what happened between.
    pub fn counts() -> AllocationCounts {
        AllocationCounts {
            allocations: ALLOCATIONS.load(Ordering::SeqCst),
            bytes: BYTES.load(Ordering::SeqCst),
            large: LARGE_ALLOCATIONS.load(Ordering::SeqCst),
        }
    }

    /// Allocations of at least `bytes` count as large too (none do until this is called).
    pub fn set_large(bytes: usize) {
        LARGE_BYTES.store(bytes, Ordering::SeqCst);
    }

    /// The calling thread's allocations are not counted from now on (a test's own sensor or
    /// planner beside the code under test).
    pub fn exclude_this_thread() {
        UNCOUNTED.with(|flag| flag.set(true));
    }

    fn count(size: usize) {
        if !UNCOUNTED.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
            BYTES.fetch_add(size, Ordering::Relaxed);
            if size >= LARGE_BYTES.load(Ordering::Relaxed) {
                LARGE_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

// SAFETY: forwards every call to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        CountingAllocator::count(layout.size());
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        CountingAllocator::count(new_size);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[global_allocator]
    static GLOBAL: CountingAllocator = CountingAllocator;

    #[test]
    fn the_allocator_counts_allocations_bytes_and_large_ones_of_counted_threads() {
        CountingAllocator::set_large(1 << 20);
        let before = CountingAllocator::counts();
        let small = std::hint::black_box(vec![1u8; 1000]);
        let large = std::hint::black_box(vec![1u8; 2 << 20]);
        let counted = CountingAllocator::counts() - before;
        // Other tests of this binary may allocate at the same time: at least ours are seen.
        assert!(counted.allocations >= 2, "{counted:?}");
        assert!(counted.bytes >= 1000 + (2 << 20), "{counted:?}");
        assert!(counted.large >= 1, "{counted:?}");
        drop((small, large));
        let excluded = std::thread::spawn(|| {
            CountingAllocator::exclude_this_thread();
            let before = CountingAllocator::counts();
            let buffer = std::hint::black_box(vec![1u8; 4 << 20]);
            drop(buffer);
            (CountingAllocator::counts() - before).large
        });
        // Only a 4 MiB allocation of the excluded thread would be large in that window.
        assert_eq!(excluded.join().unwrap(), 0);
    }

    #[test]
    fn a_prefix_owns_its_files_and_removes_them() {
        let prefix = ShmPrefix::new("support_self_test");
        assert!(prefix.as_str().contains(&std::process::id().to_string()));
        if std::path::Path::new("/dev/shm").is_dir() {
            let file = PathBuf::from("/dev/shm").join(format!("{}probe", prefix.as_str()));
            std::fs::write(&file, b"x").unwrap();
            assert_eq!(prefix.files(), vec![file.clone()]);
            drop(prefix);
            assert!(!file.exists());
        }
    }
}
