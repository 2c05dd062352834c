//! CPU affinity of the calling thread (`threads.affinity`): which CPUs the process may run on,
//! and pinning a thread to some of them. Linux only; elsewhere both say "unsupported".

/// The CPUs the calling thread may run on now (its affinity mask), ascending.
pub fn allowed_cpus() -> std::io::Result<Vec<usize>> {
    #[cfg(target_os = "linux")]
    {
        let set = rustix::thread::sched_getaffinity(None)?;
        Ok((0..rustix::thread::CpuSet::MAX_CPU)
            .filter(|&cpu| set.is_set(cpu))
            .collect())
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err(std::io::Error::new(
            std::io::ErrorKind::Unsupported,
            "CPU affinity is a Linux feature here",
        ))
    }
}

/// Lets the calling thread run on `cpus` only; nothing for an empty list.
pub fn pin_current_thread(cpus: &[usize]) -> std::io::Result<()> {
    if cpus.is_empty() {
        return Ok(());
    }
    #[cfg(target_os = "linux")]
    {
        let max = rustix::thread::CpuSet::MAX_CPU;
        if let Some(&cpu) = cpus.iter().find(|&&cpu| cpu >= max) {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("CPU {cpu} is beyond the {max} a CPU set holds"),
            ));
        }
        let mut set = rustix::thread::CpuSet::new();
        for &cpu in cpus {
            set.set(cpu);
        }
        Ok(rustix::thread::sched_setaffinity(None, &set)?)
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err(std::io::Error::new(
            std::io::ErrorKind::Unsupported,
            "CPU affinity is a Linux feature here",
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pinned_thread_runs_on_its_cpu_only_and_others_keep_theirs() {
        let before = allowed_cpus().unwrap();
        assert!(!before.is_empty());
        let last = *before.last().unwrap();
        let pinned = std::thread::spawn(move || {
            pin_current_thread(&[last]).unwrap();
            allowed_cpus().unwrap()
        })
        .join()
        .unwrap();
        assert_eq!(pinned, vec![last]);
        assert_eq!(
            allowed_cpus().unwrap(),
            before,
            "the spawning thread keeps its mask"
        );
        pin_current_thread(&[]).unwrap();
        assert!(pin_current_thread(&[1 << 20]).is_err());
    }
}
