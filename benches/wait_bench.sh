#!/usr/bin/env bash
# IPC latency and CPU per wait strategy through the daemon: `semshared serve --wait S` (shared
# schedule, the shipped default model and rig, 960×604) driven by `semshare bench --wait S`,
# closed loop and paced at RATE Hz, for every strategy. "ipc in" is capture → the daemon took
# the pair, "ipc out" publish → the planner took the map; the daemon logs its IPC thread's CPU
# per pair at exit, bench its receiving thread's. Writes JSON and table.md under OUT.
#
#   benches/wait_bench.sh [OUT] [PAIRS]
#
# Environment: RATE (5: below the default model's capacity, so a pair never waits for the one before), STRATEGIES (default "block backoff spin predictive"), SKIP_BUILD=1.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/wait-bench}
count=${2:-100}
rate=${RATE:-5}
strategies=${STRATEGIES:-block backoff spin predictive}
mkdir -p "$out"
[ -n "${SKIP_BUILD:-}" ] || cargo build --release -q -p semshare-service --bin semshared -p semshare-client --bin semshare
bin=target/release

run_case() { # strategy name [bench args...]
    local strategy=$1 name=$2
    shift 2
    local prefix="swait_${name}_$$_"
    "$bin/semshared" serve --prefix "$prefix" --rig waitbench --wait "$strategy" >"$out/$name.daemon.log" 2>&1 &
    local daemon=$!
    for _ in $(seq 600); do grep -q 'serve.* ready' "$out/$name.daemon.log" && break; sleep 0.1; done
    "$bin/semshare" bench --prefix "$prefix" --rig waitbench --pattern 960x604 --count 8 >/dev/null 2>&1 || true
    "$bin/semshare" bench --prefix "$prefix" --rig waitbench --pattern 960x604 --wait "$strategy" "$@" \
        --json "$out/$name.json" >"$out/$name.bench.txt" 2>&1
    kill -TERM "$daemon"; wait "$daemon" || true
    rm -f /dev/shm/"$prefix"* 2>/dev/null || true
    echo "$name done" >&2
}

for strategy in $strategies; do
    run_case "$strategy" "${strategy}_closed" --count "$count"
    run_case "$strategy" "${strategy}_${rate}hz" --count "$count" --rate "$rate"
done

python3 - "$out" "$strategies" "$rate" >"$out/table.md" <<'PY'
import json, re, sys, pathlib
out, strategies, rate = pathlib.Path(sys.argv[1]), sys.argv[2].split(), sys.argv[3]
print("| strategy | loop | pairs | ipc in p50 / p99 µs | ipc out p50 / p99 µs | latency p50 ms | daemon IPC CPU µs/pair | bench receive CPU µs/pair |")
print("|---|---|---:|---:|---:|---:|---:|---:|")
for s in strategies:
    for loop in ["closed", f"{rate}hz"]:
        name = f"{s}_{loop}"
        r = json.loads((out / f"{name}.json").read_text())
        log = re.sub(r"\x1b\[[0-9;]*m", "", (out / f"{name}.daemon.log").read_text())
        m = re.findall(r"ipc_thread_cpu_us_per_pair=([0-9.]+)", log)
        i, o = r["ipc_in_us"], r["ipc_out_us"]
        cpu = r.get("receive_cpu_us_per_pair")
        print(f"| {s} | {loop} | {r['frames_received']} | {i['p50']:.0f} / {i['p99']:.0f} | {o['p50']:.0f} / {o['p99']:.0f} | "
              f"{r['latency_us']['p50']/1000:.1f} | {m[-1] if m else '?'} | {cpu if cpu is None else f'{cpu:.0f}'} |")
PY
cat "$out/table.md"
