//! The one clock of the contract, and the thread CPU clock that wait strategies are measured by.

use iceoryx2_bb_posix::clock::{ClockType, Time};

/// Nanoseconds since an arbitrary fixed point of Linux `CLOCK_MONOTONIC`, the clock of every
/// timestamp in the contract.
///
/// `CLOCK_MONOTONIC` is system-wide: two processes on one host (in one time namespace) read the
/// same clock, so a planner subtracts a header's `capture_timestamp_ns` from its own
/// `monotonic_now_ns()` to get capture→now latency. It does not count time suspended and is not
/// comparable across hosts or reboots.
///
/// # Panics
/// If `clock_gettime(CLOCK_MONOTONIC)` fails, which POSIX rules out for a valid clock id.
pub fn monotonic_now_ns() -> u64 {
    let now = Time::now_with_clock(ClockType::Monotonic)
        .expect("clock_gettime(CLOCK_MONOTONIC) cannot fail");
    now.seconds() * 1_000_000_000 + u64::from(now.nanoseconds())
}

/// CPU time the calling thread has used, in ns (`CLOCK_THREAD_CPUTIME_ID`): what a wait
/// strategy costs the thread that waits (the daemon's IPC thread, a planner's receiver).
pub fn thread_cpu_time_ns() -> u64 {
    let time = rustix::time::clock_gettime(rustix::time::ClockId::ThreadCPUTime);
    (time.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(time.tv_nsec as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_clock_never_goes_back_and_matches_std_instant() {
        let before = std::time::Instant::now();
        let first = monotonic_now_ns();
        std::thread::sleep(std::time::Duration::from_millis(2));
        let second = monotonic_now_ns();
        let elapsed_std = before.elapsed().as_nanos() as u64;
        assert!(second >= first + 2_000_000);
        assert!(second - first <= elapsed_std);
    }

    #[test]
    fn thread_cpu_time_grows_with_work_but_not_with_sleep() {
        let start = thread_cpu_time_ns();
        std::thread::sleep(std::time::Duration::from_millis(20));
        let slept = thread_cpu_time_ns() - start;
        assert!(slept < 10_000_000, "sleeping cost {slept} ns of CPU");
        // Spin until the clock has counted 20 ms of this thread's CPU. On a loaded machine the
        // thread is preempted and that takes longer in wall time (20 ms of wall-clock spinning
        // counted 9.4 ms in a CI run beside other tests), so the wall-time bound is generous: a
        // clock that does not grow with work fails here.
        let from = thread_cpu_time_ns();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
        while thread_cpu_time_ns() - from < 20_000_000 {
            assert!(
                std::time::Instant::now() < deadline,
                "30 s of spinning counted {} ns of CPU",
                thread_cpu_time_ns() - from
            );
            std::hint::spin_loop();
        }
    }
}
