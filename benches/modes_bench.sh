#!/usr/bin/env bash
# Every shipped dual-camera model on every daemon schedule, at the default rig's 960×604:
#   - offline: the pair time of `semshared infer --pair --repeat` (all stages one after another
#     on one pool of every CPU), median; for a plain segmentation file (the baseline) the sum of
#     `semshared infer --image --repeat` on both images;
#   - closed loop: `semshared serve` with `threads.schedule = S` driven by `semshare bench` (the
#     next pair is sent when the last pair's labels are in), per schedule in SCHEDULES;
#   - open loop: `semshare bench --rate RATE` (default 30 Hz: above capacity) on the first
#     schedule in SCHEDULES.
# The whole pass runs ROUNDS times (default 3), each round every case once, so that a host
# whose speed drifts over minutes (a shared VM) slows every case alike; the table gives the
# median over the rounds of each figure, and the ratios' range over the rounds.
# Writes the JSON of every run (OUT/rN/) and a markdown table (OUT/table.md).
#
#   benches/modes_bench.sh [OUT] [CLOSED_PAIRS] [OPEN_PAIRS]
#
# Environment: MODELS (default "baseline loosely_bottleneck loosely_pwc_bottleneck
# tightly_bottleneck", files of models/), SCHEDULES (default "shared per-branch serial"),
# RATE (30), REPEAT (offline passes, 10), ROUNDS (3), SKIP_BUILD=1 (use the release binaries
# as built). Run it on a quiet machine; only ratios within one run mean anything.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/modes-bench}
closed=${2:-40}
open=${3:-300}
models=${MODELS:-baseline loosely_bottleneck loosely_pwc_bottleneck tightly_bottleneck}
schedules=${SCHEDULES:-shared per-branch serial}
rate=${RATE:-30}
repeat=${REPEAT:-10}
rounds=${ROUNDS:-3}
size=960x604
mkdir -p "$out"
[ -n "${SKIP_BUILD:-}" ] || cargo build --release -q -p semshare-service --bin semshared -p semshare-client --bin semshare
bin=target/release
pairs="$out/pairs_$size"
top=$out
[ -f "$pairs/0000_120.png" ] || "$bin/semshare" sim export --pairs 4 --seed 3 --size "$size" --out "$pairs" >/dev/null
threads=$(nproc)

daemon_case() { # model schedule name [bench args...]
    local model=$1 schedule=$2 name=$3
    shift 3
    local prefix="smodes_${name}_$$_"
    cat >"$out/$name.toml" <<TOML
[rig]
name = "modes"
[model]
weights = "$(realpath "models/$model.safetensors")"
[ipc]
prefix = "$prefix"
[threads]
schedule = "$schedule"
TOML
    "$bin/semshared" serve --config "$out/$name.toml" >"$out/$name.daemon.log" 2>&1 &
    local daemon=$!
    for _ in $(seq 600); do grep -q 'serve.* ready' "$out/$name.daemon.log" && break; sleep 0.1; done
    # Warm-up: page faults of every sample, caches.
    "$bin/semshare" bench --prefix "$prefix" --rig modes --images "$pairs" --count 8 >/dev/null 2>&1 || true
    "$bin/semshare" bench --prefix "$prefix" --rig modes --images "$pairs" "$@" \
        --json "$out/$name.json" >"$out/$name.bench.txt" 2>&1
    kill -TERM "$daemon"; wait "$daemon" || true
    rm -f /dev/shm/"$prefix"* 2>/dev/null || true
    echo "$name done" >&2
}

first_schedule=${schedules%% *}
for round in $(seq "$rounds"); do
    out="$top/r$round"
    mkdir -p "$out"
    echo "round $round of $rounds" >&2
    for model in $models; do
        if "$bin/semshared" infer --weights "models/$model.safetensors" \
            --pair "$pairs/0000_120.png" "$pairs/0000_60.png" --repeat "$repeat" --threads "$threads" \
            >"$out/$model.offline.txt" 2>&1; then
            grep pair_ms_median "$out/$model.offline.txt" | cut -d= -f2 >"$out/$model.offline"
        else # a plain segmentation file (the baseline): the network on both images, one after the other
            total=0
            for camera in 120 60; do
                ms=$("$bin/semshared" infer --weights "models/$model.safetensors" --image "$pairs/0000_$camera.png" \
                    --repeat "$repeat" --threads "$threads" 2>/dev/null | grep forward_ms_median | cut -d= -f2)
                total=$(python3 -c "print($total + $ms)")
            done
            echo "$total" >"$out/$model.offline"
        fi
        for schedule in $schedules; do
            daemon_case "$model" "$schedule" "${model}_${schedule}" --count "$closed"
        done
        daemon_case "$model" "$first_schedule" "${model}_${first_schedule}_open" --count "$open" --rate "$rate"
    done
done
out=$top

python3 - "$out" "$models" "$schedules" "$first_schedule" "$rate" "$rounds" >"$out/table.md" <<'PY'
import json, sys, pathlib, statistics
top, models, schedules, first, rate, rounds = pathlib.Path(sys.argv[1]), sys.argv[2].split(), sys.argv[3].split(), sys.argv[4], sys.argv[5], int(sys.argv[6])
dirs = [top / f"r{r}" for r in range(1, rounds + 1)]
med = statistics.median
def runs(name):
    return [json.loads((d / f"{name}.json").read_text()) for d in dirs]
def offl(m):
    return [float((d / f"{m}.offline").read_text()) for d in dirs]
def span(values):
    return f"{min(values):.2f}–{max(values):.2f}"
def get(r, path):
    for k in path:
        r = r.get(k) if r is not None else None
    return r
def mid(rs, *path):
    values = [get(r, path) for r in rs]
    values = [v for v in values if v is not None]
    return med(values) if values else None
def load(name):
    # The median over the rounds of every figure the tables read.
    rs = runs(name)
    out = {"frames_sent": mid(rs, "frames_sent"), "frames_received": mid(rs, "frames_received"),
           "throughput_fps": mid(rs, "throughput_fps"),
           "latency_us": {k: mid(rs, "latency_us", k) for k in ("p50", "p99")},
           "ipc_in_us": {k: mid(rs, "ipc_in_us", k) for k in ("p50", "p99")},
           "ipc_out_us": {k: mid(rs, "ipc_out_us", k) for k in ("p50", "p99")},
           "stages_ms": {k: mid(rs, "stages_ms", k) for k in ("queue", "cam120_branch", "cam60_branch", "join")},
           "latency_p50_by_third_us": [mid([{"t": (r.get("latency_p50_by_third_us") or [None] * 3)[i]} for r in rs], "t") for i in range(3)]}
    return out
print(f"Median over {rounds} rounds (each round every case once, in the order of the table).\n")
base = "baseline" if "baseline" in models else models[0]
print("Closed loop (one pair at a time, the next sent when the labels are in); ms unless stated.\n")
print("| model | offline pair | schedule | latency p50 | p99 | ÷ offline | pairs/s | ÷ offline rate | ÷ baseline pairs/s | queue | ipc in p50 µs | CAM-120 | CAM-60 | join |")
print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
for m in models:
    offline = med(offl(m))
    for s in schedules:
        r, b = load(f"{m}_{s}"), load(f"{base}_{s}")
        l, st = r["latency_us"], r["stages_ms"]
        g = lambda k: f"{st[k]:.1f}" if st.get(k) is not None else "—"
        print(f"| {m} | {offline:.1f} | {s} | {l['p50']/1000:.1f} | {l['p99']/1000:.1f} | {l['p50']/1000/offline:.2f} | "
              f"{r['throughput_fps']:.2f} | {r['throughput_fps']*offline/1000:.2f} | {r['throughput_fps']/b['throughput_fps']:.2f} | "
              f"{g('queue')} | {r['ipc_in_us']['p50']:.0f} | {g('cam120_branch')} | {g('cam60_branch')} | {g('join')} |")
print(f"\nOpen loop at {rate} Hz ({first}): latency against the closed loop's p50.\n")
print("| model | sent | received | pairs/s | ÷ offline rate | ÷ baseline pairs/s | latency p50 | p99 | p99 ÷ closed p50 | p50 by third of the run | last ÷ first third | queue | ipc in p50 / p99 µs | ipc out p50 / p99 µs |")
print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
for m in models:
    offline = med(offl(m))
    r, c, b = load(f"{m}_{first}_open"), load(f"{m}_{first}"), load(f"{base}_{first}_open")
    l, i, o = r["latency_us"], r["ipc_in_us"], r["ipc_out_us"]
    q = r["stages_ms"].get("queue")
    t = r.get("latency_p50_by_third_us") or [float("nan")] * 3
    print(f"| {m} | {r['frames_sent']:.0f} | {r['frames_received']:.0f} | {r['throughput_fps']:.2f} | {r['throughput_fps']*offline/1000:.2f} | "
          f"{r['throughput_fps']/b['throughput_fps']:.2f} | {l['p50']/1000:.1f} | {l['p99']/1000:.1f} | {l['p99']/c['latency_us']['p50']:.2f} | "
          f"{' / '.join(f'{x/1000:.1f}' for x in t)} | {t[2]/t[0]:.2f} | {q:.1f} | "
          f"{i['p50']:.0f} / {i['p99']:.0f} | {o['p50']:.0f} / {o['p99']:.0f} |")
print(f"\nThe ratios of each round ({first}, closed loop), min–max over the {rounds} rounds.\n")
print("| model | latency p50 ÷ offline | pairs/s ÷ baseline pairs/s | offline pair rate ÷ baseline's | pairs/s ÷ offline rate |")
print("|---|---:|---:|---:|---:|")
for m in models:
    rs, bs, o, bo = runs(f"{m}_{first}"), runs(f"{base}_{first}"), offl(m), offl(base)
    lat = [r["latency_us"]["p50"] / 1000 / x for r, x in zip(rs, o)]
    thr = [r["throughput_fps"] / b["throughput_fps"] for r, b in zip(rs, bs)]
    off = [bx / x for x, bx in zip(o, bo)]
    own = [r["throughput_fps"] * x / 1000 for r, x in zip(rs, o)]
    print(f"| {m} | {span(lat)} | {span(thr)} | {span(off)} | {span(own)} |")
PY
cat "$out/table.md"
