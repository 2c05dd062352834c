#!/usr/bin/env bash
# Throughput and latency of `semshared serve` through shared memory, per-branch vs serial vs shared, at
# 960×604 and 1920×1208, with `semshare bench` (closed loop: the next pair is sent when the
# previous pair's labels arrive — the daemon's own pace). Writes JSON, SVG histograms and a
# markdown table under OUT (default target/daemon-bench).
#
#   benches/daemon_bench.sh [OUT] [COUNT_960] [COUNT_1920]
#
# Run on a quiet machine; it builds the release binaries first.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/daemon-bench}
count960=${2:-300}
count1920=${3:-80}
mkdir -p "$out"
[ -n "${SKIP_BUILD:-}" ] || cargo build --release -q -p semshare-service --bin semshared -p semshare-client --bin semshare
bin=target/release

run_case() { # name width height schedule threads count
    local name=$1 width=$2 height=$3 schedule=$4 threads=$5 count=$6
    local prefix="sbench_${name}_$$_" rig="bench${width}"
    local config="$out/$name.toml"
    cat >"$config" <<TOML
[rig]
name = "$rig"
[rig.cam120]
width = $width
height = $height
[rig.cam60]
width = $width
height = $height
[ipc]
prefix = "$prefix"
[threads]
cam120 = $threads
cam60 = $threads
schedule = "$schedule"
TOML
    "$bin/semshared" serve --config "$config" >"$out/$name.daemon.log" 2>&1 &
    local daemon=$!
    for _ in $(seq 600); do grep -q 'serve.* ready' "$out/$name.daemon.log" && break; sleep 0.1; done
    "$bin/semshare" bench --prefix "$prefix" --rig "$rig" --pattern "${width}x${height}" \
        --count 20 >/dev/null 2>&1 || true  # warm-up: page faults, caches
    "$bin/semshare" bench --prefix "$prefix" --rig "$rig" --pattern "${width}x${height}" \
        --count "$count" --json "$out/$name.json" --plot "$out/$name.svg" 2>"$out/$name.bench.log"
    kill -TERM "$daemon"; wait "$daemon" || true
    rm -f /dev/shm/"$prefix"* 2>/dev/null || true
    echo "$name done"
}

run_case shared_960 960 604 shared 1 "$count960"
run_case perbranch_960 960 604 per-branch 1 "$count960"
run_case serial_960 960 604 serial 1 "$count960"
run_case serial2_960 960 604 serial 2 "$count960"
run_case shared_1920 1920 1208 shared 1 "$count1920"
run_case perbranch_1920 1920 1208 per-branch 1 "$count1920"
run_case serial_1920 1920 1208 serial 1 "$count1920"
run_case serial2_1920 1920 1208 serial 2 "$count1920"

python3 - "$out" <<'PY'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
rows = []
for name in ["shared_960", "perbranch_960", "serial_960", "serial2_960", "shared_1920", "perbranch_1920", "serial_1920", "serial2_1920"]:
    r = json.loads((out / f"{name}.json").read_text())
    l, i, o = r["latency_us"], r["ipc_in_us"], r["ipc_out_us"]
    rows.append(f"| {name} | {r['throughput_fps']:.1f} | {l['p50']/1000:.1f} | {l['p99']/1000:.1f} | "
                f"{i['p50']:.0f} / {i['p99']:.0f} | {o['p50']:.0f} / {o['p99']:.0f} | "
                f"{r['frames_sent']} / {r['frames_received']} / {r['dropped']} |")
print("| case | pairs/s | latency p50 ms | p99 ms | IPC in p50/p99 µs | IPC out p50/p99 µs | sent / received / dropped |")
print("|---|---:|---:|---:|---:|---:|---|")
print("\n".join(rows))
PY
