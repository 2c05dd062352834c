//! The daemon's memory budget: what it will allocate, known before it allocates.
//!
//! At startup the daemon plans the engine workspaces of every stage (each branch's boxes, the
//! join's, the warm-up's) and maps the shared-memory segments of every service. Both grow with
//! the camera sizes, and a config of two 8192×8192 cameras asks for tens of GiB. Before any of
//! it is allocated, [`MemoryBudget::estimate`] computes the total and
//! [`MemoryBudget::check`] compares it with what the host has (`MemAvailable`) and with
//! `limits.memory_mib`, so that such a daemon refuses at once, naming both numbers, instead of
//! growing until the OOM killer ends it.
//!
//! Workspace sizes are measured, not modelled: the `semshared` binary allocates through
//! [`MeteredAllocator`], which counts every byte requested, and the estimate plans each stage's
//! workspace at two reduced sizes of the same aspect ratio and extrapolates linearly in the
//! pixel count to the real size (every buffer of the engine is a per-pixel map, plus a few
//! constants). Planning allocates zeroed memory, which the OS maps lazily, so measuring costs
//! little. Without the metered allocator (a test binary with its own) nothing is measured and
//! the check only logs that.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, Ordering};

use semshare_proto::CameraId;

use crate::config::{Schedule, ServeConfig};
use crate::model::LrasppMobileNetV3;
use crate::model::dual::DualModel;
use crate::model::rig::{RigGeometry, RigGeometryError};

thread_local! {
    /// Bytes this thread requested so far (const-initialised, no destructor: safe to touch
    /// from inside the allocator).
    static REQUESTED: Cell<u64> = const { Cell::new(0) };
}
static INSTALLED: AtomicBool = AtomicBool::new(false);

/// The system allocator, counting per thread the bytes requested (allocations and growth;
/// frees are not subtracted). Install it as the `#[global_allocator]` of a binary to let the daemon measure
/// its workspaces.
#[derive(Debug, Default)]
pub struct MeteredAllocator;

impl MeteredAllocator {
    fn count(bytes: usize) {
        let _ = REQUESTED.try_with(|requested| requested.set(requested.get() + bytes as u64));
        if !INSTALLED.load(Ordering::Relaxed) {
            INSTALLED.store(true, Ordering::Relaxed);
        }
    }
}

// SAFETY: every call is forwarded unchanged to `System`, which upholds `GlobalAlloc`'s
// contract; the counting touches only an atomic and a const thread-local, and never allocates.
unsafe impl GlobalAlloc for MeteredAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        Self::count(layout.size());
        // SAFETY: the caller's `layout` contract is `System`'s.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        Self::count(layout.size());
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System` with `layout` (every allocation above forwards).
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        Self::count(new_size.saturating_sub(layout.size()));
        // SAFETY: as for `dealloc`; `new_size` is the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// The bytes `f` requested from the allocator on this thread (freed or not), with its result;
/// `None` when the process does not allocate through [`MeteredAllocator`].
pub fn requested_by<T>(f: impl FnOnce() -> T) -> (T, Option<u64>) {
    let before = REQUESTED.with(Cell::get);
    let value = f();
    let after = REQUESTED.with(Cell::get);
    let installed = INSTALLED.load(Ordering::Relaxed);
    (value, installed.then(|| after.saturating_sub(before)))
}

/// `MemAvailable` of `/proc/meminfo`, in bytes.
pub fn mem_available() -> std::io::Result<u64> {
    let text = std::fs::read_to_string("/proc/meminfo")?;
    parse_mem_available(&text).ok_or_else(|| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            "/proc/meminfo has no `MemAvailable: N kB` line",
        )
    })
}

fn parse_mem_available(meminfo: &str) -> Option<u64> {
    let line = meminfo.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let mut words = line.split_whitespace().skip(1);
    let kib: u64 = words.next()?.parse().ok()?;
    (words.next()? == "kB").then_some(kib * 1024)
}

/// The network the daemon will serve, as far as its memory is concerned.
#[derive(Clone, Copy, Debug)]
pub enum Planned<'a> {
    /// A plain segmentation file: one workspace per branch.
    Segmentation(&'a LrasppMobileNetV3),
    /// A dual-camera model.
    Dual(&'a DualModel),
}

/// What the daemon will allocate at startup, in bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MemoryBudget {
    /// Every shared-memory segment of every service (`ipc::shm_bytes_needed`).
    pub shared_memory: u64,
    /// Every engine workspace of every stage with its warm-up buffers; `None` when it could not
    /// be measured (no [`MeteredAllocator`]).
    pub workspaces: Option<u64>,
}

/// The daemon would need more memory than it may have.
#[derive(Debug, thiserror::Error)]
#[error(
    "the daemon needs about {} MiB ({} MiB of shared memory for the services + {} MiB of engine \
     workspaces, for {}×{} and {}×{} cameras), more than {limit_name} allows: {} MiB; use smaller \
     cameras (`rig.cam120`, `rig.cam60`){}",
    mib(*needed), mib(*shared_memory), mib(*workspaces), cameras[0].0, cameras[0].1,
    cameras[1].0, cameras[1].1, mib(*limit),
    if limit_name.starts_with('`') { ", or raise the limit" } else { ", or free memory" }
)]
pub struct MemoryBudgetError {
    /// Total bytes needed.
    pub needed: u64,
    /// Of which shared memory.
    pub shared_memory: u64,
    /// Of which engine workspaces.
    pub workspaces: u64,
    /// The limit it exceeds, in bytes.
    pub limit: u64,
    /// `the host's MemAvailable` or `` `limits.memory_mib` ``.
    pub limit_name: &'static str,
    /// The camera sizes, in [`CameraId`] order.
    pub cameras: [(u32, u32); 2],
}

fn mib(bytes: u64) -> u64 {
    bytes.div_ceil(1 << 20)
}

impl MemoryBudget {
    /// Measures the workspaces `model` needs under `config`'s schedule and cameras.
    pub fn estimate(
        model: Planned<'_>,
        config: &ServeConfig,
        shared_memory: u64,
    ) -> Result<MemoryBudget, RigGeometryError> {
        let sizes = [
            config.camera_size(CameraId::Cam120),
            config.camera_size(CameraId::Cam60),
        ];
        let workspaces = extrapolate(sizes, |sizes| {
            stage_bytes(model, &config.geometry, config.schedule, sizes)
        })?;
        Ok(MemoryBudget {
            shared_memory,
            workspaces,
        })
    }

    /// Checks the budget against `available` (the host's `MemAvailable`, when known) and
    /// `limit` (`limits.memory_mib`, when set).
    pub fn check(
        &self,
        cameras: [(u32, u32); 2],
        available: Option<u64>,
        limit: Option<u64>,
    ) -> Result<u64, MemoryBudgetError> {
        let workspaces = self.workspaces.unwrap_or(0);
        let needed = self.shared_memory + workspaces;
        let limits = [
            (limit, "`limits.memory_mib`"),
            (available, "the host's MemAvailable"),
        ];
        for (bound, limit_name) in limits {
            if let Some(bound) = bound
                && needed > bound
            {
                return Err(MemoryBudgetError {
                    needed,
                    shared_memory: self.shared_memory,
                    workspaces,
                    limit: bound,
                    limit_name,
                    cameras,
                });
            }
        }
        Ok(needed)
    }
}

/// The bytes `measure` reports at `sizes`, from two reduced sizes of the same aspect ratio
/// (a quarter and a half of each side, the larger capped at 1024 pixels a side), extrapolated
/// linearly in the pixel count; measured at `sizes` itself when they are that small already.
fn extrapolate(
    sizes: [(u32, u32); 2],
    mut measure: impl FnMut([(u32, u32); 2]) -> Result<Option<u64>, RigGeometryError>,
) -> Result<Option<u64>, RigGeometryError> {
    const SMALL: u32 = 1024;
    let largest = sizes.iter().map(|&(w, h)| w.max(h)).max().unwrap_or(1);
    if largest <= SMALL {
        return measure(sizes);
    }
    let scaled = |factor: f64| {
        sizes.map(|(w, h)| {
            let side = |v: u32| ((f64::from(v) * factor).round() as u32).max(1);
            (side(w), side(h))
        })
    };
    let big = f64::from(SMALL) / f64::from(largest);
    let (s1, s2) = (scaled(big / 2.0), scaled(big));
    let (Some(b1), Some(b2)) = (measure(s1)?, measure(s2)?) else {
        return Ok(None);
    };
    let pixels =
        |s: [(u32, u32); 2]| -> f64 { s.iter().map(|&(w, h)| f64::from(w) * f64::from(h)).sum() };
    let (p1, p2, p) = (pixels(s1), pixels(s2), pixels(sizes));
    let per_pixel = (b2 as f64 - b1 as f64) / (p2 - p1);
    Ok(Some(
        (b2 as f64 + per_pixel.max(0.0) * (p - p2)).round() as u64
    ))
}

/// The workspace bytes of every stage at `sizes`, as the daemon's startup plans them: each
/// branch's workspaces (with a dual model, [`Schedule::branch_workspaces`] boxes per branch)
/// and its black warm-up images, the join's workspace with the branch workspaces and
/// label maps of its warm-up pass.
fn stage_bytes(
    model: Planned<'_>,
    rig: &RigGeometry,
    schedule: Schedule,
    [size120, size60]: [(u32, u32); 2],
) -> Result<Option<u64>, RigGeometryError> {
    let pixels = |(w, h): (u32, u32)| u64::from(w) * u64::from(h);
    let images = 3 * (pixels(size120) + pixels(size60));
    let labels = pixels(size120) + pixels(size60);
    let measured = match model {
        Planned::Segmentation(net) => {
            let (_, bytes) = requested_by(|| {
                [size120, size60].map(|(w, h)| net.workspace(h as usize, w as usize))
            });
            bytes.map(|ws| ws + images + labels)
        }
        Planned::Dual(dual) => {
            let boxes = schedule.branch_workspaces() as u64;
            let (cam120, b120) = requested_by(|| dual.cam120_workspace(size120));
            drop(cam120);
            let (cam60, b60) = requested_by(|| dual.cam60_workspace(rig, size120, size60));
            drop(cam60?);
            let (join, bjoin) = requested_by(|| dual.join_workspace(rig, size120, size60));
            drop(join?);
            match (b120, b60, bjoin) {
                (Some(b120), Some(b60), Some(bjoin)) => Some(
                    // Branch boxes, the join's own warm-up boxes, the join workspace; each
                    // branch's warm-up images (both cameras), the join's labels.
                    (boxes + 1) * (b120 + b60) + bjoin + 2 * images + labels,
                ),
                _ => None,
            }
        }
    };
    Ok(measured)
}

#[cfg(test)]
#[global_allocator]
static TEST_ALLOCATOR: MeteredAllocator = MeteredAllocator;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mem_available_is_read_from_meminfo() {
        let text = "MemTotal:       24683520 kB\nMemFree:  100 kB\nMemAvailable:   23382528 kB\n";
        assert_eq!(parse_mem_available(text), Some(23_382_528 * 1024));
        assert_eq!(parse_mem_available("MemTotal: 1 kB\n"), None);
        assert_eq!(parse_mem_available("MemAvailable: 12 MB\n"), None);
        assert!(mem_available().unwrap() > 0);
    }

    #[test]
    fn the_metered_allocator_counts_what_is_requested() {
        let (v, bytes) = requested_by(|| vec![0u8; 1 << 20]);
        assert_eq!(v.len(), 1 << 20);
        assert!(bytes.unwrap() >= 1 << 20, "{bytes:?}");
    }

    #[test]
    fn extrapolation_is_exact_for_bytes_linear_in_pixels() {
        // 1000 bytes of constants + 20 bytes per pixel of either camera.
        let measure = |s: [(u32, u32); 2]| {
            let p: u64 = s.iter().map(|&(w, h)| u64::from(w) * u64::from(h)).sum();
            Ok(Some(1000 + 20 * p))
        };
        let sizes = [(8192, 8192), (4096, 2048)];
        let exact = 1000 + 20 * (8192 * 8192 + 4096 * 2048);
        let estimate = extrapolate(sizes, measure).unwrap().unwrap();
        assert!(
            estimate.abs_diff(exact) < exact / 1000,
            "{estimate} vs {exact}"
        );
        // Small enough: measured as they are.
        let small = [(640, 480), (320, 240)];
        assert_eq!(
            extrapolate(small, measure).unwrap(),
            Some(1000 + 20 * (640 * 480 + 320 * 240))
        );
        assert_eq!(extrapolate(sizes, |_| Ok(None)).unwrap(), None);
    }

    #[test]
    fn the_segmentation_estimate_from_small_sizes_matches_the_real_plan() {
        let file = crate::engine::weights::WeightFile::open(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("tests/fixtures/lraspp/weights.safetensors"),
        )
        .unwrap();
        let net = LrasppMobileNetV3::from_file(&file).unwrap();
        let rig = crate::config::ServeConfig::from_toml_str("", None)
            .unwrap()
            .geometry;
        let sizes = [(1920, 1208), (1920, 1208)];
        let measure = |s| stage_bytes(Planned::Segmentation(&net), &rig, Schedule::Shared, s);
        let real = measure(sizes).unwrap().unwrap();
        let estimate = extrapolate(sizes, measure).unwrap().unwrap();
        let error = (estimate as f64 - real as f64).abs() / real as f64;
        assert!(
            error < 0.1,
            "estimate {estimate} vs planned {real}: {error:.3}"
        );
    }

    #[test]
    fn the_check_names_the_bound_it_exceeds() {
        let budget = MemoryBudget {
            shared_memory: 100 << 20,
            workspaces: Some(900 << 20),
        };
        let cameras = [(8192, 8192), (8192, 8192)];
        assert_eq!(
            budget.check(cameras, Some(2 << 30), None).unwrap(),
            1000 << 20
        );
        let host = budget.check(cameras, Some(512 << 20), None).unwrap_err();
        let text = host.to_string();
        assert!(
            text.contains("needs about 1000 MiB (100 MiB of shared memory")
                && text.contains("900 MiB of engine workspaces, for 8192×8192 and 8192×8192")
                && text.contains("the host's MemAvailable allows: 512 MiB"),
            "{text}"
        );
        let limit = budget
            .check(cameras, Some(2 << 30), Some(256 << 20))
            .unwrap_err();
        assert!(
            limit
                .to_string()
                .contains("`limits.memory_mib` allows: 256 MiB")
        );
        assert!(limit.to_string().contains("raise the limit"));
        let unmeasured = MemoryBudget {
            workspaces: None,
            ..budget
        };
        assert_eq!(
            unmeasured.check(cameras, Some(1 << 30), None).unwrap(),
            100 << 20
        );
    }
}
