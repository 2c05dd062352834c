//! The wake-up latency floor of this machine, for reading `semshare bench`'s IPC numbers.
//!
//! Two processes, one message every `--period-ms` (both sides idle in between, as between camera
//! frames), one-way latency from the sender's `CLOCK_MONOTONIC` stamp taken just before sending
//! to the receiver's stamp just after it has the message:
//!
//! 1. `unix`: a blocking `recv` on a Unix datagram socket: what the kernel (here: the VM) costs
//!    to wake an idle thread in another process.
//! 2. `iceoryx2`: a publish-subscribe sample plus an event notification, the receiver idling
//!    by a wait strategy (`semshare_proto::wait`, as `semshare watch|bench --wait`): `block` in a
//!    WaitSet and taking the sample after the wake-up (the daemon's path without the daemon),
//!    `backoff`, `spin` or `predictive` polling the subscriber as the strategy says. Each line
//!    also gives the receiving thread's CPU time per message (`CLOCK_THREAD_CPUTIME_ID`).
//!
//! ```sh
//! cargo run --release -p semshare-client --example ipc_floor -- [COUNT] [PERIOD_MS] [STRATEGY|all]
//! ```

use std::os::unix::net::UnixDatagram;
use std::process::{Command, ExitCode};
use std::time::Duration;

use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use semshare_proto::{
    ArrivalPeriod, Idle, WaitStep, WaitStrategy, WaitTuning, monotonic_now_ns, thread_cpu_time_ns,
};

const SERVICE: &str = "semshare/ipc-floor/stamps";
const EVENT: &str = "semshare/ipc-floor/wake";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--child-iceoryx2") {
        return child_iceoryx2(&args[2], args[3].parse().unwrap(), args[4].parse().unwrap());
    }
    let count: usize = match args.get(1).map(|s| s.parse()) {
        None => 2000,
        Some(Ok(n)) if n > 0 => n,
        Some(_) => return usage("COUNT must be a positive integer"),
    };
    let period_ms: u64 = match args.get(2).map(|s| s.parse()) {
        None => 5,
        Some(Ok(n)) => n,
        Some(_) => return usage("PERIOD_MS must be a non-negative integer"),
    };
    let strategies = match args.get(3).map(String::as_str) {
        None | Some("all") => WaitStrategy::ALL.to_vec(),
        Some(name) => match name.parse::<WaitStrategy>() {
            Ok(strategy) => vec![strategy],
            Err(error) => return usage(&error.to_string()),
        },
    };
    let period = Duration::from_millis(period_ms);
    println!("{count} messages, one every {period_ms} ms; one-way latency in µs");
    let cpu_before_ns = thread_cpu_time_ns();
    let latencies = unix_floor(count, period);
    report(
        "unix datagram",
        latencies,
        thread_cpu_time_ns() - cpu_before_ns,
        count,
    );
    for strategy in strategies {
        match iceoryx2_floor(count, period_ms, strategy) {
            Ok((latencies, cpu_ns)) => report(
                &format!("iceoryx2 sample + event, {strategy}"),
                latencies,
                cpu_ns,
                count,
            ),
            Err(err) => {
                eprintln!("iceoryx2 measurement ({strategy}) failed: {err}");
                return ExitCode::FAILURE;
            }
        }
    }
    ExitCode::SUCCESS
}

fn usage(why: &str) -> ExitCode {
    eprintln!("{why}\nusage: ipc_floor [COUNT] [PERIOD_MS] [block|backoff|spin|predictive|all]");
    ExitCode::from(2)
}

/// One line: the latency percentiles, the receiving thread's CPU µs per message, and how many
/// of `count` messages were lost.
fn report(name: &str, mut us: Vec<f64>, cpu_ns: u64, count: usize) {
    us.sort_by(f64::total_cmp);
    let at = |q: f64| us[((us.len() - 1) as f64 * q).round() as usize];
    println!(
        "{name:<36} p50 {:7.1}  p90 {:7.1}  p99 {:7.1}  max {:8.1}  min {:6.1}  cpu/msg {:7.1}  lost {}",
        at(0.5),
        at(0.9),
        at(0.99),
        us[us.len() - 1],
        us[0],
        cpu_ns as f64 / 1000.0 / us.len() as f64,
        count - us.len()
    );
}

/// The sender is a thread of this process that sleeps, stamps and sends; what is measured is
/// the wake-up of the receiver (the main thread, blocked in `recv`), which costs the kernel the
/// same whether the sender lives in this address space or another.
fn unix_floor(count: usize, period: Duration) -> Vec<f64> {
    let dir = std::env::temp_dir().join(format!("ipc-floor-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("sock");
    let receiver = UnixDatagram::bind(&path).unwrap();
    let sender = std::thread::spawn({
        let path = path.clone();
        move || {
            let socket = UnixDatagram::unbound().unwrap();
            for _ in 0..count {
                std::thread::sleep(period);
                let stamp = monotonic_now_ns();
                socket.send_to(&stamp.to_le_bytes(), &path).unwrap();
            }
        }
    });
    let mut latencies = Vec::with_capacity(count);
    let mut bytes = [0u8; 8];
    for _ in 0..count {
        receiver.recv(&mut bytes).unwrap();
        let now = monotonic_now_ns();
        latencies.push(now.saturating_sub(u64::from_le_bytes(bytes)) as f64 / 1000.0);
    }
    sender.join().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    latencies
}

fn node(prefix: &str) -> Result<Node<ipc::Service>, String> {
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| format!("{e:?}"))?;
    NodeBuilder::new()
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| format!("{e:?}"))
}

type Services = (
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, u64, ()>,
    iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
);

/// The stamps service (latest-sample-wins, like the daemon's frames) and the wake-up event.
fn open_services(node: &Node<ipc::Service>) -> Result<Services, String> {
    let stamps = node
        .service_builder(&ServiceName::new(SERVICE).map_err(|e| format!("{e:?}"))?)
        .publish_subscribe::<u64>()
        .subscriber_max_buffer_size(1)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| format!("{e:?}"))?;
    let event = node
        .service_builder(&ServiceName::new(EVENT).map_err(|e| format!("{e:?}"))?)
        .event()
        .open_or_create()
        .map_err(|e| format!("{e:?}"))?;
    Ok((stamps, event))
}

/// The latencies and the receiving thread's CPU time (ns) of `count` messages received by
/// `strategy`.
fn iceoryx2_floor(
    count: usize,
    period_ms: u64,
    strategy: WaitStrategy,
) -> Result<(Vec<f64>, u64), String> {
    let prefix = format!("ipcfloor_{}_{strategy}_", std::process::id());
    let node = node(&prefix)?;
    let (service, event) = open_services(&node)?;
    let subscriber = service
        .subscriber_builder()
        .buffer_size(1)
        .create()
        .map_err(|e| format!("{e:?}"))?;
    let listener = event
        .listener_builder()
        .create()
        .map_err(|e| format!("{e:?}"))?;
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| format!("{e:?}"))?;
    let guard = waitset
        .attach_notification(&listener)
        .map_err(|e| format!("{e:?}"))?;

    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let mut child = Command::new(exe)
        .args([
            "--child-iceoryx2",
            &prefix,
            &count.to_string(),
            &period_ms.to_string(),
        ])
        .spawn()
        .map_err(|e| e.to_string())?;
    let mut latencies = Vec::with_capacity(count);
    let mut arrivals = ArrivalPeriod::new();
    let cpu_before_ns = thread_cpu_time_ns();
    'messages: while latencies.len() < count {
        let idle = Idle::new(strategy, WaitTuning::DEFAULT, monotonic_now_ns());
        let started = std::time::Instant::now();
        loop {
            // Latest wins: a receiver descheduled for a whole period loses a message; once the
            // sender is done, report what arrived.
            if started.elapsed() > Duration::from_millis(4 * period_ms + 100)
                && child.try_wait().map_err(|e| e.to_string())?.is_some()
            {
                break 'messages;
            }
            if let Some(sample) = subscriber.receive().map_err(|e| format!("{e:?}"))? {
                let now = monotonic_now_ns();
                latencies.push(now.saturating_sub(*sample) as f64 / 1000.0);
                arrivals.observe(now);
                break;
            }
            if started.elapsed() > Duration::from_secs(10) {
                let _ = child.kill();
                let _ = child.wait();
                return Err("no message within 10 s".into());
            }
            match idle.step(monotonic_now_ns(), arrivals.next_due_ns()) {
                WaitStep::Spin => core::hint::spin_loop(),
                WaitStep::Yield => std::thread::yield_now(),
                // The WaitSet rounds a timeout up to whole ms (epoll): block for the whole ms
                // of a planned block and sleep the rest, as PlannerClient does.
                WaitStep::Block(Some(at_most)) if at_most < Duration::from_millis(1) => {
                    std::thread::sleep(at_most)
                }
                WaitStep::Block(at_most) => {
                    let timeout = at_most.map_or(Duration::from_secs(1), |d| {
                        Duration::from_millis(d.min(Duration::from_secs(1)).as_millis() as u64)
                    });
                    let outcome = waitset
                        .wait_and_process_once_with_timeout(
                            |id| {
                                if id.has_event_from(&guard) {
                                    let _ = listener.try_wait(|_| {});
                                }
                                CallbackProgression::Continue
                            },
                            timeout,
                        )
                        .map_err(|e| format!("{e:?}"))?;
                    if let WaitSetRunResult::Interrupt | WaitSetRunResult::TerminationRequest =
                        outcome
                    {
                        let _ = child.kill();
                        let _ = child.wait();
                        return Err("interrupted".into());
                    }
                }
            }
        }
    }
    let cpu_ns = thread_cpu_time_ns() - cpu_before_ns;
    let status = child.wait().map_err(|e| e.to_string())?;
    if !status.success() {
        return Err(format!("the sending process failed: {status}"));
    }
    Ok((latencies, cpu_ns))
}

fn child_iceoryx2(prefix: &str, count: usize, period_ms: u64) -> ExitCode {
    let run = || -> Result<(), String> {
        let node = node(prefix)?;
        let (service, event) = open_services(&node)?;
        let publisher = service
            .publisher_builder()
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| format!("{e:?}"))?;
        // Let the subscriber connect before the first sample.
        std::thread::sleep(Duration::from_millis(200));
        for _ in 0..count {
            std::thread::sleep(Duration::from_millis(period_ms));
            let sample = publisher.loan_uninit().map_err(|e| format!("{e:?}"))?;
            let sample = sample.write_payload(monotonic_now_ns());
            sample.send().map_err(|e| format!("{e:?}"))?;
            notifier.notify().map_err(|e| format!("{e:?}"))?;
        }
        Ok(())
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("sender: {err}");
            ExitCode::FAILURE
        }
    }
}
