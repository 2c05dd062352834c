#!/usr/bin/env bash
# The whole system on the shipped defaults, in one command: builds the release binaries, starts
# `semshared serve` (default model, default rig), feeds it a simulated 30 fps drive
# (`semshare publish --sim`) and watches the label maps (`semshare watch`), writing colour
# overlays of every 10th pair. Stops everything after SECONDS and says where the overlays are.
#
#   scripts/demo.sh [SECONDS (default 45)] [OVERLAY_DIR (default target/demo-overlays)]
#
# Each run uses its own iceoryx2 prefix, so it never meets another daemon on the machine.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-45}
out=${2:-target/demo-overlays}
case "$seconds" in '' | *[!0-9]*) echo "SECONDS must be a whole number, not '$seconds'" >&2; exit 2 ;; esac

echo "== building the release binaries (the first build takes several minutes)"
cargo build --release -q -p semshare-service --bin semshared -p semshare-client --bin semshare
bin=target/release
prefix="demo_$$_"
mkdir -p "$out"
log=$(mktemp -t semshared-demo.XXXXXX)
pids=()
cleanup() {
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null || true; done
    rm -f /dev/shm/"$prefix"* 2>/dev/null || true
}
trap cleanup EXIT

"$bin/semshared" serve --prefix "$prefix" >"$log" 2>&1 &
pids+=($!)
for _ in $(seq 600); do
    grep -q ' ready' "$log" && break
    if ! kill -0 "${pids[0]}" 2>/dev/null; then
        echo "the daemon stopped during startup:" >&2
        cat "$log" >&2
        exit 1
    fi
    sleep 0.1
done
grep -q ' ready' "$log" || { echo "the daemon did not get ready in 60 s; its log: $log" >&2; exit 1; }
echo "== daemon ready (log: $log); rendering a simulated drive, then publishing it at 10 pairs/s"

"$bin/semshare" watch --prefix "$prefix" --rig default --overlay-every 10 --overlay-dir "$out" \
    --duration "$seconds" &
watcher=$!
"$bin/semshare" publish --prefix "$prefix" --rig default --sim --seed 7 --sim-frames 10 --rate 10 &
pids+=($!)
wait "$watcher" || true
echo "== overlays in $out:"
ls "$out" | tail -n 5
