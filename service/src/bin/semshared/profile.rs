//! `semshared infer --profile`: the engine's layer spans (`semshare_service` at TRACE), timed in
//! memory over the timed passes and printed as one table of per-pass medians.
//!
//! `RUST_LOG=semshare_service=trace` prints a line per span as it closes; formatting and writing
//! that line happens on the thread that closes the span, between the pass's parallel regions,
//! which stretches a two-thread pass by a quarter (77.6 against 62 ms at 960×604 on Zen 3). This
//! layer only adds the span's busy time to a table, so the times it reports are those of an
//! ordinary pass, per layer.

use std::collections::HashMap;
use std::fmt::{self, Write as _};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tracing::Subscriber;
use tracing::field::{Field, Visit};
use tracing::span::{Attributes, Id};
use tracing_subscriber::layer::{Context, Layer};
use tracing_subscriber::registry::LookupSpan;

/// Not recording: the warm-up pass, and after the last timed pass.
const IDLE: usize = usize::MAX;

/// The spans' busy times per pass, shared by its clones: one installed as the tracing layer,
/// one the caller starts the passes with and reports from.
#[derive(Clone, Default)]
pub struct Profile {
    shared: Arc<Shared>,
}

struct Shared {
    /// The pass being recorded, or [`IDLE`].
    pass: AtomicUsize,
    rows: Mutex<Rows>,
}

impl Default for Shared {
    fn default() -> Shared {
        Shared {
            pass: AtomicUsize::new(IDLE),
            rows: Mutex::new(Rows::default()),
        }
    }
}

/// One row per span path, in the order the spans first opened in a timed pass.
#[derive(Default)]
struct Rows {
    order: Vec<String>,
    /// Per path: its depth (0 for a root span) and its busy milliseconds per pass.
    by_path: HashMap<String, (usize, Vec<f64>)>,
}

impl Rows {
    /// The per-pass times of `path`, a new row after the others if it has none.
    fn row(&mut self, path: &str, depth: usize) -> &mut Vec<f64> {
        let order = &mut self.order;
        &mut self
            .by_path
            .entry(path.to_string())
            .or_insert_with(|| {
                order.push(path.to_string());
                (depth, Vec::new())
            })
            .1
    }
}

/// What the layer keeps in a span's extensions.
struct Timing {
    path: String,
    depth: usize,
    busy: Duration,
    entered: Option<Instant>,
}

impl Profile {
    /// Spans that close from now on belong to pass `pass` (0, 1, …).
    pub fn start_pass(&self, pass: usize) {
        self.shared.pass.store(pass, Ordering::SeqCst);
    }

    /// Stops recording.
    pub fn stop(&self) {
        self.shared.pass.store(IDLE, Ordering::SeqCst);
    }

    /// The table: per span path, indented by depth, its median busy time over `passes` passes
    /// (a span that runs several times in a pass counts its sum; one that did not run in a
    /// pass, 0) and that median's share of the pass's, the sum of its root spans; then that
    /// sum's median.
    pub fn report(&self, passes: usize) -> String {
        let rows = self.shared.rows.lock().unwrap_or_else(|e| e.into_inner());
        let in_pass = |per_pass: &[f64], p: usize| per_pass.get(p).copied().unwrap_or(0.0);
        let median = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            match v.len() {
                0 => 0.0,
                n if n % 2 == 1 => v[n / 2],
                n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
            }
        };
        let pass_total = median(
            (0..passes)
                .map(|p| {
                    rows.by_path
                        .values()
                        .filter(|(depth, _)| *depth == 0)
                        .map(|(_, per_pass)| in_pass(per_pass, p))
                        .sum()
                })
                .collect(),
        );
        let share = |ms: f64| {
            if pass_total > 0.0 {
                100.0 * ms / pass_total
            } else {
                0.0
            }
        };
        let mut out = format!("| span ({passes} passes) | median ms | share |\n|---|---:|---:|\n");
        for path in &rows.order {
            let (depth, per_pass) = &rows.by_path[path];
            let name = path.rsplit('/').next().unwrap_or(path);
            let ms = median((0..passes).map(|p| in_pass(per_pass, p)).collect());
            let indent = "\u{a0}\u{a0}".repeat(*depth);
            let _ = writeln!(out, "| {indent}{name} | {ms:.3} | {:.1} % |", share(ms));
        }
        let _ = writeln!(
            out,
            "| the pass (its root spans) | {pass_total:.3} | {:.1} % |",
            share(pass_total)
        );
        out
    }
}

/// A span's fields as `{a=1 b=2}` (empty without fields).
#[derive(Default)]
struct Fields(String);

impl Visit for Fields {
    fn record_debug(&mut self, field: &Field, value: &dyn fmt::Debug) {
        let sep = if self.0.is_empty() { "" } else { " " };
        let _ = write!(self.0, "{sep}{}={value:?}", field.name());
    }
}

/// A clone of a profile is a layer that records into it (filter it to the spans to time).
impl<S> Layer<S> for Profile
where
    S: Subscriber + for<'a> LookupSpan<'a>,
{
    fn on_new_span(&self, attrs: &Attributes<'_>, id: &Id, ctx: Context<'_, S>) {
        let Some(span) = ctx.span(id) else { return };
        let mut fields = Fields::default();
        attrs.record(&mut fields);
        let name = if fields.0.is_empty() {
            span.name().to_string()
        } else {
            format!("{}{{{}}}", span.name(), fields.0)
        };
        let (path, depth) = match span.parent().and_then(|p| {
            p.extensions()
                .get::<Timing>()
                .map(|t| (t.path.clone(), t.depth))
        }) {
            Some((parent, depth)) => (format!("{parent}/{name}"), depth + 1),
            None => (name, 0),
        };
        if self.shared.pass.load(Ordering::SeqCst) != IDLE {
            self.shared.register(&path, depth); // rows in the order the spans open
        }
        span.extensions_mut().insert(Timing {
            path,
            depth,
            busy: Duration::ZERO,
            entered: None,
        });
    }

    fn on_enter(&self, id: &Id, ctx: Context<'_, S>) {
        if let Some(span) = ctx.span(id)
            && let Some(timing) = span.extensions_mut().get_mut::<Timing>()
        {
            timing.entered = Some(Instant::now());
        }
    }

    fn on_exit(&self, id: &Id, ctx: Context<'_, S>) {
        if let Some(span) = ctx.span(id)
            && let Some(timing) = span.extensions_mut().get_mut::<Timing>()
            && let Some(since) = timing.entered.take()
        {
            timing.busy += since.elapsed();
        }
    }

    fn on_close(&self, id: Id, ctx: Context<'_, S>) {
        let pass = self.shared.pass.load(Ordering::SeqCst);
        if pass == IDLE {
            return;
        }
        let Some(span) = ctx.span(&id) else { return };
        let extensions = span.extensions();
        let Some(timing) = extensions.get::<Timing>() else {
            return;
        };
        self.shared.record(
            pass,
            &timing.path,
            timing.depth,
            timing.busy.as_secs_f64() * 1e3,
        );
    }
}

impl Shared {
    /// Gives span path `path` its row (after those there are), if it has none.
    fn register(&self, path: &str, depth: usize) {
        let mut rows = self.rows.lock().unwrap_or_else(|e| e.into_inner());
        rows.row(path, depth);
    }

    /// Adds `ms` to span path `path`'s time in pass `pass`.
    fn record(&self, pass: usize, path: &str, depth: usize, ms: f64) {
        let mut rows = self.rows.lock().unwrap_or_else(|e| e.into_inner());
        let per_pass = rows.row(path, depth);
        if per_pass.len() <= pass {
            per_pass.resize(pass + 1, 0.0);
        }
        per_pass[pass] += ms;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tracing_subscriber::layer::SubscriberExt;

    fn spin(ms: u64) {
        let end = Instant::now() + Duration::from_millis(ms);
        while Instant::now() < end {
            std::hint::spin_loop();
        }
    }

    fn rows(table: &str) -> Vec<(String, f64, String)> {
        table
            .lines()
            .skip(2)
            .map(|row| {
                // ASCII spaces only: the indent is no-break spaces, which `str::trim` removes.
                let cells: Vec<&str> = row.split('|').map(|c| c.trim_matches(' ')).collect();
                (
                    cells[1].to_string(),
                    cells[2].parse().unwrap(),
                    cells[3].to_string(),
                )
            })
            .collect()
    }

    #[test]
    fn the_table_is_per_pass_medians_of_per_pass_sums() {
        let profile = Profile::default();
        let shared = &profile.shared;
        for (pass, ms) in [4.0, 2.0, 3.0].into_iter().enumerate() {
            shared.record(pass, "pass/block{index=0}", 1, ms);
            shared.record(pass, "pass/block{index=0}", 1, 1.0); // twice in a pass: summed
            shared.record(pass, "pass", 0, 10.0 * ms);
        }
        shared.record(1, "pass/rare", 1, 8.0); // one pass of three: median 0
        shared.record(0, "head", 0, 10.0); // a second root span: part of the pass, one pass of three
        let got = rows(&profile.report(3));
        let row = |name: &str, ms: f64, share: &str| (name.to_string(), ms, share.to_string());
        assert_eq!(
            got,
            [
                row("\u{a0}\u{a0}block{index=0}", 4.0, "13.3 %"),
                row("pass", 30.0, "100.0 %"),
                row("\u{a0}\u{a0}rare", 0.0, "0.0 %"),
                row("head", 0.0, "0.0 %"),
                // per pass 50, 20, 30: the median of the sums, not the sum of the medians
                row("the pass (its root spans)", 30.0, "100.0 %"),
            ]
        );
        let two = rows(&profile.report(2));
        assert_eq!(two[1].1, 30.0, "even count: the mean of the middle two");
        assert_eq!(two[4].1, 35.0, "passes 50 and 20");
    }

    #[test]
    fn only_the_spans_of_the_timed_passes_are_recorded_with_their_paths() {
        let profile = Profile::default();
        let subscriber = tracing_subscriber::registry().with(profile.clone());
        tracing::subscriber::with_default(subscriber, || {
            tracing::trace_span!("warm_up").in_scope(|| spin(1));
            for pass in 0..3 {
                profile.start_pass(pass);
                let _outer = tracing::trace_span!("pass").entered();
                for index in 0..2 {
                    let _block = tracing::trace_span!("block", index).entered();
                    spin(2);
                }
            }
            profile.stop();
            tracing::trace_span!("after_the_last").in_scope(|| spin(1));
        });
        let got = rows(&profile.report(3));
        let names: Vec<&str> = got.iter().map(|(n, _, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "pass",
                "\u{a0}\u{a0}block{index=0}",
                "\u{a0}\u{a0}block{index=1}",
                "the pass (its root spans)"
            ]
        );
        // Spin loops only bound the busy time from below.
        assert!(got[1].1 >= 2.0 && got[2].1 >= 2.0, "{got:?}");
        assert!(got[0].1 >= 4.0, "{got:?}");
    }
}
