//! The engine's thread pools, and the OS priorities of the daemon's threads.
//!
//! With [`Schedule::Shared`] every stage (both branch threads and the join) gets the same
//! pool: each stage's thread only coordinates, its kernels run on the pool's workers, and
//! rayon's work stealing gives a worker that one stage leaves idle the other stage's split
//! work. With [`Schedule::PerBranch`] and [`Schedule::Serial`] each stage has a pool of its
//! own (`threads.cam120`, `threads.cam60`, `threads.join`).
//!
//! Every engine thread runs `threads.engine_nice` steps below the daemon's own priority, so
//! the IPC thread (and the sensor and planner processes of the host) preempt it as soon as
//! they wake; `threads.ipc_realtime_priority` opts the IPC thread into `SCHED_FIFO`.

use std::sync::Arc;

use super::StageWarmUpError;
use crate::config::{Schedule, ServeConfig};

/// A pool of engine threads; stages that share cores hold clones of one.
pub type EnginePool = Arc<rayon::ThreadPool>;

/// The pools the stages of a pair run their kernels on.
#[derive(Debug)]
pub struct StagePools {
    /// The CAM-120 and CAM-60 branches', in [`semshare_proto::CameraId`] order.
    pub branches: [EnginePool; 2],
    /// The join stage's (dual-camera models; a plain segmentation file's join computes
    /// nothing).
    pub join: Option<EnginePool>,
}

impl StagePools {
    /// The pools `config.schedule` asks for; `join` says whether the join stage computes.
    pub fn build(config: &ServeConfig, join: bool) -> Result<StagePools, StageWarmUpError> {
        let (nice, cpus) = (config.engine_nice, &config.engine_cpus);
        match config.schedule {
            Schedule::Shared => {
                let pool = engine_pool("engine", "shared", config.engine_threads, nice, cpus)?;
                Ok(StagePools {
                    branches: [Arc::clone(&pool), Arc::clone(&pool)],
                    join: join.then_some(pool),
                })
            }
            Schedule::PerBranch | Schedule::Serial => Ok(StagePools {
                branches: [
                    engine_pool("cam120 branch", "cam120", config.threads[0], nice, cpus)?,
                    engine_pool("cam60 branch", "cam60", config.threads[1], nice, cpus)?,
                ],
                join: if join {
                    Some(engine_pool(
                        "join",
                        "join",
                        config.join_threads,
                        nice,
                        cpus,
                    )?)
                } else {
                    None
                },
            }),
        }
    }
}

/// A pool of `threads` engine threads for `stage`, named `engine-{tag}-{i}`, each
/// `nice` steps below the priority of the thread that builds it and, unless `cpus` is empty,
/// allowed on those CPUs only.
pub fn engine_pool(
    stage: &'static str,
    tag: &'static str,
    threads: usize,
    nice: i32,
    cpus: &[usize],
) -> Result<EnginePool, StageWarmUpError> {
    let cpus: Arc<[usize]> = cpus.into();
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(move |i| format!("engine-{tag}-{i}"))
        .start_handler(move |i| {
            if let Err(err) = lower_priority(nice) {
                tracing::warn!(
                    thread = format_args!("engine-{tag}-{i}"),
                    nice,
                    "cannot lower the engine thread's priority (threads.engine_nice): {err}"
                );
            }
            // The config loader checked that the process may use every CPU listed.
            if let Err(err) = crate::cpus::pin_current_thread(&cpus) {
                tracing::warn!(
                    thread = format_args!("engine-{tag}-{i}"),
                    cpus = ?cpus,
                    "cannot pin the engine thread (threads.affinity.engine): {err}"
                );
            }
        })
        .build()
        .map(Arc::new)
        .map_err(|err| StageWarmUpError::ThreadPool {
            stage,
            threads,
            reason: err.to_string(),
        })
}

/// Adds `steps` to the calling thread's nice value (Linux: per thread).
pub fn lower_priority(steps: i32) -> std::io::Result<()> {
    if steps == 0 {
        return Ok(());
    }
    #[cfg(target_os = "linux")]
    {
        // On Linux `PRIO_PROCESS` with a thread id is that thread's nice value.
        let tid = Some(rustix::thread::gettid());
        let current = rustix::process::getpriority_process(tid)?;
        rustix::process::setpriority_process(tid, (current + steps).min(19))?;
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err(std::io::Error::new(
            std::io::ErrorKind::Unsupported,
            "per-thread nice values are a Linux feature",
        ))
    }
}

/// The calling thread's nice value (Linux; `None` elsewhere or on error).
pub fn thread_nice() -> Option<i32> {
    #[cfg(target_os = "linux")]
    {
        rustix::process::getpriority_process(Some(rustix::thread::gettid())).ok()
    }
    #[cfg(not(target_os = "linux"))]
    {
        None
    }
}

/// Puts the calling thread under `SCHED_FIFO` at `priority` (1..=99).
pub fn set_realtime(priority: u8) -> std::io::Result<()> {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param {
            sched_priority: i32::from(priority),
        };
        // SAFETY: pid 0 is the calling thread; `param` outlives the call.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(())
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = priority;
        Err(std::io::Error::new(
            std::io::ErrorKind::Unsupported,
            "SCHED_FIFO for one thread is a Linux feature here",
        ))
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::{Duration, Instant};

    use rayon::prelude::*;

    use super::*;

    #[test]
    fn engine_threads_run_on_the_engine_cpus_only() {
        let allowed = crate::cpus::allowed_cpus().unwrap();
        let last = *allowed.last().unwrap();
        let pool = engine_pool("test", "pinned", 2, 0, &[last]).unwrap();
        let masks = pool.broadcast(|_| crate::cpus::allowed_cpus().unwrap());
        assert_eq!(masks, vec![vec![last]; 2]);
        let free = engine_pool("test", "free", 1, 0, &[]).unwrap();
        assert_eq!(
            free.install(|| crate::cpus::allowed_cpus().unwrap()),
            allowed
        );
    }

    #[test]
    fn engine_threads_run_below_the_builders_priority() {
        let before = thread_nice().expect("Linux reports nice values");
        let pool = engine_pool("test", "nice", 2, 3, &[]).unwrap();
        let nices: Vec<Option<i32>> = pool.broadcast(|_| thread_nice());
        assert_eq!(nices, vec![Some((before + 3).min(19)); 2]);
        assert_eq!(thread_nice(), Some(before), "the builder keeps its own");
    }

    /// The scheduling property the shared pool exists for: while stage A has split work
    /// queued, a worker that stage B (installed at the same time, from another thread) left
    /// idle takes A's work. A's first task waits until another of A's tasks runs on a different
    /// worker; without stealing across stages that never happens and the test fails at the
    /// (generous) deadline instead of hanging.
    #[test]
    fn a_stage_uses_the_core_another_stage_leaves_idle() {
        let pool = engine_pool("test", "steal", 2, 0, &[]).unwrap();
        let deadline = Instant::now() + Duration::from_secs(30);
        let seen_elsewhere = AtomicBool::new(false);
        let first_worker = std::sync::OnceLock::new();
        let stolen = std::thread::scope(|scope| {
            let a = scope.spawn(|| {
                pool.install(|| {
                    (0..64).into_par_iter().with_max_len(1).any(|task| {
                        let me = rayon::current_thread_index().unwrap();
                        let first = *first_worker.get_or_init(|| me);
                        if me != first {
                            seen_elsewhere.store(true, Ordering::SeqCst);
                        }
                        if task == 0 {
                            while !seen_elsewhere.load(Ordering::SeqCst) {
                                if Instant::now() > deadline {
                                    return false;
                                }
                                std::hint::spin_loop();
                            }
                        }
                        false
                    });
                });
                seen_elsewhere.load(Ordering::SeqCst)
            });
            // Stage B: a short job, on the same pool, at the same time.
            scope.spawn(|| pool.install(|| (0..1000u64).into_par_iter().sum::<u64>()));
            a.join().unwrap()
        });
        assert!(stolen, "stage A's work never ran on a second worker");
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn lowering_a_threads_priority_leaves_the_others_alone() {
        let before = thread_nice().expect("the nice value is readable");
        let lowered = std::thread::spawn(move || {
            let start = thread_nice().expect("readable in the thread");
            lower_priority(2).expect("lowering one's own priority is always allowed");
            (start, thread_nice().expect("readable after"))
        })
        .join()
        .unwrap();
        assert_eq!(lowered.1, (lowered.0 + 2).min(19), "{lowered:?}");
        assert_eq!(
            thread_nice(),
            Some(before),
            "the calling thread kept its nice value"
        );
        lower_priority(0).unwrap();
        assert_eq!(thread_nice(), Some(before));
    }
}
