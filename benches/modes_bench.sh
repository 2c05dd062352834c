#!/usr/bin/env bash
# Every dual-camera mode at 960×604 and 1920×1208: the pair time offline (`semshared infer --pair
# --repeat`, all stages one after another on one 2-thread pool) and through the daemon
# (`semshare bench` closed loop on `semshared serve`, pipelined, one engine thread per branch),
# with the daemon's per-stage medians. Writes JSON and a markdown table under OUT.
#
#   benches/modes_bench.sh [OUT] [PAIRS_960] [PAIRS_1920]
#
# Needs the random-weight models of `cd train && python -m semshare_train.bench_models --out
# ../target/bench-models` and builds the release binaries first (SKIP_BUILD=1 skips that).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/modes-bench}
count960=${2:-60}
count1920=${3:-20}
models=target/bench-models
mkdir -p "$out"
[ -n "${SKIP_BUILD:-}" ] || cargo build --release -q -p semshare-service --bin semshared -p semshare-client --bin semshare
bin=target/release
for m in baseline loosely_stage1 loosely_pwc tightly; do
    [ -f "$models/$m.safetensors" ] || { echo "missing $models/$m.safetensors (run train/semshare_train/bench_models.py)" >&2; exit 1; }
done
for size in 960x604 1920x1208; do
    dir="$out/pairs_$size"
    [ -f "$dir/0000_120.png" ] || "$bin/semshare" sim export --pairs 2 --seed 3 --size "$size" --out "$dir" >/dev/null
done

run_case() { # model size count
    local model=$1 size=$2 count=$3
    local width=${size%x*} height=${size#*x}
    local name="${model}_${size}" prefix="smodes_${model}_$$_" rig="modes${width}"
    local dir="$out/pairs_$size"
    "$bin/semshared" infer --weights "$models/$model.safetensors" --pair "$dir/0000_120.png" "$dir/0000_60.png" \
        --repeat 5 --threads 2 2>/dev/null | grep pair_ms_median | cut -d= -f2 >"$out/$name.offline"
    cat >"$out/$name.toml" <<TOML
[rig]
name = "$rig"
[rig.cam120]
width = $width
height = $height
[rig.cam60]
width = $width
height = $height
[model]
weights = "$(realpath "$models/$model.safetensors")"
[ipc]
prefix = "$prefix"
[threads]
cam120 = 1
cam60 = 1
schedule = "pipelined"
TOML
    "$bin/semshared" serve --config "$out/$name.toml" >"$out/$name.daemon.log" 2>&1 &
    local daemon=$!
    for _ in $(seq 600); do grep -q 'serve.* ready' "$out/$name.daemon.log" && break; sleep 0.1; done
    "$bin/semshare" bench --prefix "$prefix" --rig "$rig" --images "$dir" --count 6 >/dev/null 2>&1 || true
    "$bin/semshare" bench --prefix "$prefix" --rig "$rig" --images "$dir" --count "$count" \
        --json "$out/$name.json" 2>"$out/$name.bench.log" >/dev/null
    kill -TERM "$daemon"; wait "$daemon" || true
    rm -f /dev/shm/"$prefix"* 2>/dev/null || true
    echo "$name done" >&2
}

for m in baseline loosely_stage1 loosely_pwc tightly; do
    run_case "$m" 960x604 "$count960"
    run_case "$m" 1920x1208 "$count1920"
done

python3 - "$out" <<'PY'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
print("| model | size | offline pair ms (2 threads) | daemon pairs/s | latency p50 ms | CAM-120 branch ms | CAM-60 branch ms | join ms | labels ms |")
print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
for m in ["baseline", "loosely_stage1", "loosely_pwc", "tightly"]:
    for size in ["960x604", "1920x1208"]:
        name = f"{m}_{size}"
        offline = (out / f"{name}.offline").read_text().strip() or "?"
        r = json.loads((out / f"{name}.json").read_text())
        s = r["stages_ms"]
        g = lambda k: f"{s[k]:.1f}" if k in s else "—"
        print(f"| {m} | {size} | {float(offline):.1f} | {r['throughput_fps']:.2f} | {r['latency_us']['p50']/1000:.1f} | "
              f"{g('cam120_branch')} | {g('cam60_branch')} | {g('join')} | {g('labels_write')} |")
PY
