//! `chaos`: rounds of `kill -9` of a random party — the daemon, the sensor or the planner — at
//! a random moment, each followed by a restart of the killed party, with the invariants checked
//! every round. A soak-style run, not a CI test (`tests/chaos.sh` builds and runs it; figures in
//! tests/README.md).
//!
//! ```text
//! chaos [--rounds N] [--seed S] [--out DIR]
//! ```
//!
//! Invariants:
//! 1. **No label map for a pair never sent**: every pair the planner reports has a sequence
//!    some sensor published (each sensor generation numbers its pairs on from the last one's,
//!    `--first-sequence`), and labels equal to those any earlier map of that sequence had.
//! 2. **Every processed pair reaches the live planner**: each round, with the sensor stopped
//!    (SIGSTOP) and the pipeline drained, the daemon's heartbeat is read, the sensor runs for a
//!    second, is stopped again and drained, and the heartbeat's `processed` must have grown by
//!    exactly the number of new pairs the planner got, with nothing in flight and
//!    received = processed + rejected + failed + in flight.
//! 3. **No process hung**: after each restart the labels flow again (a pair published after
//!    the kill reaches the planner) within [`RECOVERY_LIMIT`], all three processes are alive
//!    at the end of every round, and at the end the daemon and the planner exit cleanly on
//!    SIGTERM.
//!
//! Recovery time of a round: from the `kill -9` to the planner's first pair that was published
//! after it. Writes `rounds.csv` and `summary.md` into `--out` (default `target/chaos`); exits 1
//! on any violation. Binaries: `SEMSHARED_BIN` (the daemon), and `system-sensor` and
//! `system-planner` beside this executable.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use semshare_client::StatusClient;
use semshare_client::proto::{RigName, StatusHeartbeat, monotonic_now_ns};
use semshare_client::stats::nearest_rank;
use semshare_system_tests::{
    Daemon, DaemonConfig, Process, SensorOptions, ShmPrefix, start_planner, start_sensor,
};

/// Longest a restart may take until labels flow again before the round counts as hung.
const RECOVERY_LIMIT: Duration = Duration::from_secs(30);
/// Quiet time after stopping the sensor, for the pairs in flight to reach the planner.
const DRAIN: Duration = Duration::from_millis(400);
/// How long the sensor runs inside the check window of invariant 2.
const WINDOW: Duration = Duration::from_secs(1);
const RIG: &str = "chaos";

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum Victim {
    Daemon,
    Sensor,
    Planner,
}

impl Victim {
    const ALL: [Victim; 3] = [Victim::Daemon, Victim::Sensor, Victim::Planner];

    fn name(self) -> &'static str {
        match self {
            Victim::Daemon => "daemon",
            Victim::Sensor => "sensor",
            Victim::Planner => "planner",
        }
    }
}

/// xorshift64*: the rounds are reproducible from `--seed`.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

/// One round's record.
struct Round {
    victim: Victim,
    killed_after_ms: u64,
    recovery_ms: f64,
    window_processed: u64,
    window_received: u64,
    violations: Vec<String>,
}

/// The three parties and what the driver has seen of them.
struct Rig {
    prefix: ShmPrefix,
    config: DaemonConfig,
    daemon: Daemon,
    sensor: Process,
    planner: Process,
    /// Per sensor generation, its first sequence and the last it reported published.
    generations: Vec<(u64, Option<u64>)>,
    /// The newest sequence any sensor reported published, and when the driver read it.
    last_published: Option<(u64, Instant)>,
    /// Label hashes (CAM-120, CAM-60) of every sequence a planner got.
    labels: HashMap<u64, (String, String)>,
    /// Distinct pairs the current planner reported, and the newest.
    planner_pairs: u64,
    planner_last: Option<(u64, Instant)>,
    duplicates: u64,
    violations: Vec<String>,
}

impl Rig {
    fn start(prefix: ShmPrefix) -> Rig {
        let config = DaemonConfig::new(RIG);
        let daemon = Daemon::start(&prefix, &config);
        let planner = start_planner(&prefix, RIG);
        let sensor = start_sensor(&prefix, RIG, &SensorOptions::default());
        Rig {
            prefix,
            config,
            daemon,
            sensor,
            planner,
            generations: vec![(1, None)],
            last_published: None,
            labels: HashMap::new(),
            planner_pairs: 0,
            planner_last: None,
            duplicates: 0,
            violations: Vec::new(),
        }
    }

    /// Whether some sensor may have sent `sequence`: a generation's reported pairs, and the one
    /// after its last report (sent, then killed before it printed).
    fn may_have_been_sent(&self, sequence: u64) -> bool {
        self.generations.iter().any(|&(first, last)| {
            let end = last.map_or(first, |last| last + 1);
            (first..=end).contains(&sequence)
        })
    }

    /// Reads every line the sensor and the planner wrote since the last call and checks
    /// invariant 1 on each pair.
    fn poll(&mut self) {
        let now = Instant::now();
        for line in self.sensor.drain() {
            let Some(event) = json_line(&line.text, line.stdout) else {
                continue;
            };
            if event["event"] == "published"
                && let Some(sequence) = event["sequence"].as_u64()
            {
                self.generations.last_mut().expect("a generation").1 = Some(sequence);
                self.last_published = Some((sequence, now));
            }
        }
        for line in self.planner.drain() {
            let Some(event) = json_line(&line.text, line.stdout) else {
                continue;
            };
            if event["event"] == "error" {
                self.violations
                    .push(format!("planner error: {}", event["message"]));
                continue;
            }
            if event["event"] != "pair" {
                continue;
            }
            let (Some(sequence), Some(cam120), Some(cam60)) = (
                event["sequence"].as_u64(),
                event["cam120"].as_str(),
                event["cam60"].as_str(),
            ) else {
                self.violations
                    .push(format!("malformed pair line: {event}"));
                continue;
            };
            if !self.may_have_been_sent(sequence) {
                self.violations.push(format!(
                    "label maps for pair {sequence}, which no sensor sent"
                ));
            }
            let hashes = (cam120.to_owned(), cam60.to_owned());
            match self.labels.get(&sequence) {
                Some(seen) if *seen != hashes => self.violations.push(format!(
                    "pair {sequence}: labels {hashes:?} differ from the earlier {seen:?}"
                )),
                Some(_) => self.duplicates += 1,
                None => {
                    self.labels.insert(sequence, hashes);
                }
            }
            if self.planner_last.is_none_or(|(last, _)| sequence > last) {
                self.planner_pairs += 1;
                self.planner_last = Some((sequence, now));
            }
        }
    }

    /// Polls for `duration`.
    fn run_for(&mut self, duration: Duration) {
        let end = Instant::now() + duration;
        while Instant::now() < end {
            self.poll();
            std::thread::sleep(Duration::from_millis(2));
        }
        self.poll();
    }

    /// Kills `victim` with SIGKILL, restarts it, and waits until a pair published after the
    /// kill reaches the planner; the time from the kill to then.
    fn kill_and_recover(&mut self, victim: Victim) -> Result<Duration> {
        self.poll();
        let before = self.last_published.map_or(0, |(sequence, _)| sequence);
        let killed = Instant::now();
        match victim {
            Victim::Daemon => {
                self.daemon.process.kill9();
                self.daemon = Daemon::start(&self.prefix, &self.config);
            }
            Victim::Sensor => {
                self.sensor.kill9();
                self.poll();
                let last = self.generations.last().expect("a generation");
                // On from the last pair it reported, skipping the one it may have sent unreported.
                let first = last.1.map_or(last.0 + 1, |last| last + 2);
                self.generations.push((first, None));
                let options = SensorOptions {
                    first_sequence: Some(first),
                    ..SensorOptions::default()
                };
                self.sensor = start_sensor(&self.prefix, RIG, &options);
            }
            Victim::Planner => {
                self.planner.kill9();
                self.planner = start_planner(&self.prefix, RIG);
                self.planner_pairs = 0;
                self.planner_last = None;
            }
        }
        loop {
            self.poll();
            if let Some((sequence, at)) = self.planner_last
                && sequence > before
                && at > killed
            {
                return Ok(at - killed);
            }
            if killed.elapsed() > RECOVERY_LIMIT {
                bail!(
                    "no label pair published after the kill of the {} reached the planner within \
                     {RECOVERY_LIMIT:?}",
                    victim.name()
                );
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Stops the sensor, lets the pipeline drain and returns a heartbeat published after that
    /// with the planner's pair count then. The sensor stays stopped.
    fn quiesced(&mut self) -> Result<(StatusHeartbeat, u64)> {
        self.sensor.signal("STOP");
        self.run_for(DRAIN);
        let drained_ns = monotonic_now_ns();
        let rig = RigName::new(RIG)?;
        let status = StatusClient::new(self.prefix.as_str(), &rig)
            .context("cannot open the status services")?;
        let deadline = Instant::now() + Duration::from_secs(5);
        let heartbeat = loop {
            if let Some(heartbeat) = status.wait_heartbeat(Duration::from_millis(200))?
                && heartbeat.publish_timestamp_ns > drained_ns
            {
                break heartbeat;
            }
            if Instant::now() > deadline {
                bail!("no heartbeat within 5 s of draining the pipeline");
            }
        };
        self.poll();
        Ok((heartbeat, self.planner_pairs))
    }

    /// Invariant 2 over one window: (processed, received) in it, and what did not add up.
    fn check_window(&mut self) -> Result<(u64, u64, Vec<String>)> {
        let mut problems = Vec::new();
        let (before, pairs_before) = self.quiesced()?;
        self.sensor.signal("CONT");
        self.run_for(WINDOW);
        let (after, pairs_after) = self.quiesced()?;
        self.sensor.signal("CONT");
        let processed = after
            .frames_processed
            .saturating_sub(before.frames_processed);
        let received = pairs_after - pairs_before;
        if after.daemon_start_timestamp_ns != before.daemon_start_timestamp_ns {
            problems.push("the daemon restarted inside the check window".to_owned());
        }
        if processed == 0 {
            problems.push("no pair was processed in the check window".to_owned());
        }
        if processed != received {
            problems.push(format!(
                "the daemon processed {processed} pairs in the window, the planner got {received}"
            ));
        }
        for heartbeat in [&before, &after] {
            if heartbeat.frames_in_flight != 0 {
                problems.push(format!(
                    "{} pairs in flight with the sensor stopped and drained",
                    heartbeat.frames_in_flight
                ));
            }
            if heartbeat.accounted() != heartbeat.frames_received {
                problems.push(format!(
                    "received {} ≠ processed + rejected + failed + in flight = {}",
                    heartbeat.frames_received,
                    heartbeat.accounted()
                ));
            }
        }
        Ok((processed, received, problems))
    }

    /// The processes that are not running.
    fn dead(&mut self) -> Vec<&'static str> {
        let mut dead = Vec::new();
        if !self.daemon.process.is_running() {
            dead.push("daemon");
        }
        if !self.sensor.is_running() {
            dead.push("sensor");
        }
        if !self.planner.is_running() {
            dead.push("planner");
        }
        dead
    }
}

/// The JSON object of a child's stdout line (stderr lines and other text: `None`).
fn json_line(text: &str, stdout: bool) -> Option<serde_json::Value> {
    if !stdout {
        return None;
    }
    serde_json::from_str(text).ok()
}

struct Args {
    rounds: usize,
    seed: u64,
    out: PathBuf,
}

fn parse_args() -> Result<Args> {
    let mut args = Args {
        rounds: 100,
        seed: monotonic_now_ns() | 1,
        out: PathBuf::from("target/chaos"),
    };
    let mut argv = std::env::args().skip(1);
    while let Some(flag) = argv.next() {
        let value = argv
            .next()
            .with_context(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--rounds" => args.rounds = value.parse().context("--rounds")?,
            "--seed" => args.seed = value.parse::<u64>().context("--seed")? | 1,
            "--out" => args.out = PathBuf::from(value),
            other => {
                bail!("unknown argument {other:?} (chaos [--rounds N] [--seed S] [--out DIR])")
            }
        }
    }
    Ok(args)
}

fn main() -> Result<()> {
    let args = parse_args()?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut rng = Rng(args.seed);
    println!("chaos: {} rounds, seed {}", args.rounds, args.seed);
    let mut rig = Rig::start(ShmPrefix::new("chaos"));
    rig.run_for(Duration::from_millis(500));
    let mut rounds = Vec::new();
    let started = Instant::now();
    for round in 1..=args.rounds {
        let victim = Victim::ALL[rng.below(3) as usize];
        let killed_after_ms = 50 + rng.below(1450);
        rig.run_for(Duration::from_millis(killed_after_ms));
        let violations_before = rig.violations.len();
        let recovery = rig.kill_and_recover(victim)?;
        let (window_processed, window_received, mut violations) = rig.check_window()?;
        let dead = rig.dead();
        if !dead.is_empty() {
            violations.push(format!("not running at the end of the round: {dead:?}"));
        }
        violations.extend(rig.violations.drain(violations_before..));
        println!(
            "round {round:3}/{}: kill -9 {:7} after {killed_after_ms:4} ms, labels again after \
             {:7.1} ms, window {window_processed}/{window_received} pairs{}",
            args.rounds,
            victim.name(),
            recovery.as_secs_f64() * 1e3,
            if violations.is_empty() {
                String::new()
            } else {
                format!(", VIOLATIONS: {violations:?}")
            }
        );
        rounds.push(Round {
            victim,
            killed_after_ms,
            recovery_ms: recovery.as_secs_f64() * 1e3,
            window_processed,
            window_received,
            violations,
        });
    }
    // Clean ends: the daemon and the planner stop on SIGTERM (the test sensor has no handler).
    let mut end_violations = Vec::new();
    rig.sensor.kill9();
    for (name, process) in [
        ("daemon", &mut rig.daemon.process),
        ("planner", &mut rig.planner),
    ] {
        process.signal("TERM");
        let status = process.wait_exit();
        if !status.success() {
            end_violations.push(format!("{name} after SIGTERM: {status}"));
        }
    }
    let elapsed = started.elapsed();
    let summary = summarize(&args, &rounds, &end_violations, elapsed, rig.duplicates);
    print!("{summary}");
    std::fs::write(args.out.join("summary.md"), &summary)?;
    let mut csv = String::from(
        "round,victim,killed_after_ms,recovery_ms,window_processed,window_received,violations\n",
    );
    for (i, round) in rounds.iter().enumerate() {
        let _ = writeln!(
            csv,
            "{},{},{},{:.2},{},{},\"{}\"",
            i + 1,
            round.victim.name(),
            round.killed_after_ms,
            round.recovery_ms,
            round.window_processed,
            round.window_received,
            round.violations.join("; ").replace('"', "'")
        );
    }
    std::fs::write(args.out.join("rounds.csv"), csv)?;
    let violations: usize =
        rounds.iter().map(|r| r.violations.len()).sum::<usize>() + end_violations.len();
    if violations > 0 {
        bail!("{violations} violations (see above)");
    }
    Ok(())
}

fn summarize(
    args: &Args,
    rounds: &[Round],
    end_violations: &[String],
    elapsed: Duration,
    duplicates: u64,
) -> String {
    let mut text = format!(
        "\n## Chaos: {} rounds of kill -9 (seed {}), {:.0} s\n\n\
         | victim | rounds | recovery p50 ms | p99 ms | max ms | rounds with violations |\n\
         |---|---:|---:|---:|---:|---:|\n",
        rounds.len(),
        args.seed,
        elapsed.as_secs_f64()
    );
    let mut row = |name: &str, selected: Vec<&Round>| {
        if selected.is_empty() {
            return;
        }
        let mut times: Vec<f64> = selected.iter().map(|r| r.recovery_ms).collect();
        times.sort_by(f64::total_cmp);
        let bad = selected.iter().filter(|r| !r.violations.is_empty()).count();
        let _ = writeln!(
            text,
            "| {name} | {} | {:.1} | {:.1} | {:.1} | {bad} |",
            selected.len(),
            nearest_rank(&times, 50.0),
            nearest_rank(&times, 99.0),
            times[times.len() - 1],
        );
    };
    for victim in Victim::ALL {
        row(
            victim.name(),
            rounds.iter().filter(|r| r.victim == victim).collect(),
        );
    }
    row("all", rounds.iter().collect());
    let processed: u64 = rounds.iter().map(|r| r.window_processed).sum();
    let received: u64 = rounds.iter().map(|r| r.window_received).sum();
    let _ = writeln!(
        text,
        "\nCheck windows: {processed} pairs processed by the daemon, {received} received by the \
         planner; {duplicates} maps of a sequence a planner had already got (after a restart)."
    );
    let violations: Vec<&String> = rounds
        .iter()
        .flat_map(|r| &r.violations)
        .chain(end_violations)
        .collect();
    if violations.is_empty() {
        text += "No violation of the invariants.\n";
    } else {
        let _ = writeln!(text, "{} violations:", violations.len());
        for violation in violations {
            let _ = writeln!(text, "- {violation}");
        }
    }
    text
}
