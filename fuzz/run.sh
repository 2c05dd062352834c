#!/usr/bin/env bash
# Runs every fuzz target (or those named) until 10 M executions or MINUTES minutes, whichever
# comes first (issue 14's bar: ≥ 30 min or ≥ 10 M executions, 0 crashes, 0 hangs, 0 OOM), and
# writes one table of the figures to OUT/table.md (and prints it).
#
#   fuzz/run.sh [TARGET ...]        # default: all targets
#
# Environment: MINUTES (default 30), RUNS (default 10000000), PARALLEL (targets at a time,
# default 1), OUT (default target/fuzz). Needs cargo-fuzz (`cargo install cargo-fuzz`) and the
# nightly toolchain. The corpus grows in fuzz/corpus/TARGET (not committed), starting from the
# committed seeds in fuzz/seeds/TARGET; findings land in fuzz/artifacts/TARGET. Per input:
# a hang is a run over 10 s, an OOM a process over 2 GiB of RSS or one allocation over it.
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${MINUTES:-30}
runs=${RUNS:-10000000}
parallel=${PARALLEL:-1}
out=${OUT:-target/fuzz}
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(frame_pair label_map weights config png)
mkdir -p "$out"
# Every target at once (ASan, sanitizer coverage; about 7 min the first time on 2 cores).
cargo +nightly fuzz build --features libfuzzer

run_one() {
    local target=$1
    mkdir -p "fuzz/corpus/$target" "fuzz/artifacts/$target"
    local before
    before=$(ls "fuzz/artifacts/$target" | wc -l)
    local start=$SECONDS
    # libFuzzer exits non-zero on a finding; the table counts the artifacts.
    cargo +nightly fuzz run --features libfuzzer "$target" "fuzz/corpus/$target" "fuzz/seeds/$target" -- \
        -max_total_time=$((minutes * 60)) -runs="$runs" -timeout=10 -rss_limit_mb=2048 \
        -print_final_stats=1 >"$out/$target.log" 2>&1 || true
    local seconds=$((SECONDS - start))
    local after
    after=$(ls "fuzz/artifacts/$target" | wc -l)
    local done_line execs rate rss
    done_line=$(grep -E '^#[0-9]+[[:space:]]+DONE' "$out/$target.log" | tail -1 || true)
    execs=$(awk '/stat::number_of_executed_units/ {print $2}' "$out/$target.log" | tail -1)
    rate=$(awk '/stat::average_exec_per_sec/ {print $2}' "$out/$target.log" | tail -1)
    rss=$(awk '/stat::peak_rss_mb/ {print $2}' "$out/$target.log" | tail -1)
    local cov ft corp
    cov=$(sed -nE 's/.* cov: ([0-9]+).*/\1/p' <<<"$done_line")
    ft=$(sed -nE 's/.* ft: ([0-9]+).*/\1/p' <<<"$done_line")
    corp=$(sed -nE 's/.* corp: ([0-9]+)\/.*/\1/p' <<<"$done_line")
    local crashes hangs ooms
    crashes=$(ls "fuzz/artifacts/$target" | grep -c '^crash-' || true)
    hangs=$(ls "fuzz/artifacts/$target" | grep -c '^timeout-' || true)
    ooms=$(ls "fuzz/artifacts/$target" | grep -c '^oom-' || true)
    echo "| $target | $seconds | ${execs:-?} | ${rate:-?} | ${cov:-?} | ${ft:-?} | ${corp:-?} | ${rss:-?} | $crashes | $hangs | $ooms | $((after - before)) |" \
        >"$out/$target.row"
    echo "$target: $seconds s, ${execs:-?} executions, $((after - before)) new findings" >&2
}

running=0
for target in "${targets[@]}"; do
    run_one "$target" &
    running=$((running + 1))
    if [ "$running" -ge "$parallel" ]; then
        wait -n
        running=$((running - 1))
    fi
done
wait

{
    echo "Fuzzing, $(date -u +%F), $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), until ${runs} executions or ${minutes} min, ${parallel} at a time:"
    echo
    echo "| target | seconds | executions | exec/s | coverage (edges) | features | corpus | peak RSS MB | crashes | hangs | OOM | new findings |"
    echo "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    for target in "${targets[@]}"; do cat "$out/$target.row"; done
} | tee "$out/table.md"
