#!/usr/bin/env bash
# Soak at the real size: `semshared serve` (the shipped default model and rig, 960×604) fed by
# `semshare publish --pattern 960x604` at RATE Hz for MINUTES, watched by `semshare watch`.
# Every 10 s it samples the resident memory (VmRSS) and open file descriptors of the daemon,
# the publisher and the watcher. At the end it reconciles every counter: the pairs the
# publisher sent, the daemon's heartbeat (`semshare status`: received = processed + rejected +
# failed + in flight; sent = received + dropped as stale) and the maps the watcher got.
# Writes samples.csv, rss.svg (RSS over time), summary.md and the processes' logs under OUT.
#
#   benches/soak.sh [OUT] [MINUTES]
#
# Environment: RATE (Hz; default: 90 % of the closed-loop pairs/s of a 20-pair `semshare bench`
# run first, the highest rate the daemon sustains without dropping), SKIP_BUILD=1.
# A soak, not a test: out of CI. Drift = the last sample against the one at 1 minute (after
# warm-up and the first page faults).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/soak}
minutes=${2:-30}
mkdir -p "$out"
[ -n "${SKIP_BUILD:-}" ] || cargo build --release -q -p semshare-service --bin semshared -p semshare-client --bin semshare
bin=target/release
prefix="ssoak_$$_"
rig=soak
pids=()
cleanup() {
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    wait 2>/dev/null || true
    "$bin/semshared" cleanup --prefix "$prefix" >/dev/null 2>&1 || true
}
trap cleanup EXIT

NO_COLOR=1 "$bin/semshared" serve --prefix "$prefix" --rig "$rig" >"$out/daemon.log" 2>&1 &
daemon=$!
pids+=("$daemon")
for _ in $(seq 600); do grep -q ' ready' "$out/daemon.log" && break; sleep 0.1; done
grep -q ' ready' "$out/daemon.log" || { echo "the daemon did not get ready" >&2; exit 1; }

if [ -z "${RATE:-}" ]; then
    "$bin/semshare" bench --prefix "$prefix" --rig "$rig" --pattern 960x604 --count 20 \
        --json "$out/capacity.json" >"$out/capacity.txt" 2>&1
    RATE=$(python3 -c "import json; print(round(0.9 * json.load(open('$out/capacity.json'))['throughput_fps'], 1))")
fi
count=$(python3 -c "print(int($RATE * $minutes * 60))")
echo "soak: $minutes min at $RATE Hz ($count pairs), prefix $prefix" >&2
# The capacity run's pairs are in the heartbeat too: count from here.
"$bin/semshare" status --prefix "$prefix" --rig "$rig" >"$out/status_before.txt"

"$bin/semshare" watch --prefix "$prefix" --rig "$rig" --duration $((minutes * 60 + 20)) >"$out/watch.log" 2>&1 &
watch=$!
pids+=("$watch")
sleep 1
"$bin/semshare" publish --prefix "$prefix" --rig "$rig" --pattern 960x604 --rate "$RATE" --count "$count" \
    >"$out/publish.log" 2>&1 &
publish=$!
pids+=("$publish")

sample() { # pid → "rss_kib fds"
    local pid=$1
    if [ -r "/proc/$pid/status" ]; then
        echo "$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status") $(ls "/proc/$pid/fd" 2>/dev/null | wc -l)"
    else
        echo "- -"
    fi
}
echo "t_s,daemon_rss_kib,daemon_fds,publish_rss_kib,publish_fds,watch_rss_kib,watch_fds" >"$out/samples.csv"
start=$(date +%s)
while kill -0 "$publish" 2>/dev/null; do
    t=$(( $(date +%s) - start ))
    read -r drss dfd <<<"$(sample "$daemon")"
    read -r prss pfd <<<"$(sample "$publish")"
    read -r wrss wfd <<<"$(sample "$watch")"
    echo "$t,$drss,$dfd,$prss,$pfd,$wrss,$wfd" >>"$out/samples.csv"
    printf '\r%5d s / %d s  daemon RSS %s KiB, %s fds' "$t" $((minutes * 60)) "$drss" "$dfd" >&2
    sleep 10
done
echo >&2
wait "$publish" || true
sleep 3 # the last pairs' labels
"$bin/semshare" status --prefix "$prefix" --rig "$rig" >"$out/status_after.txt"
kill -TERM "$watch" 2>/dev/null || true
wait "$watch" || true

python3 - "$out" "$count" "$RATE" "$minutes" >"$out/summary.md" <<'PY'
import csv, re, sys, pathlib
out, count, rate, minutes = pathlib.Path(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
rows = [r for r in csv.DictReader(open(out / "samples.csv")) if r["daemon_rss_kib"] != "-"]
def status(name):
    text = (out / name).read_text()
    m = re.search(r"pairs received (\d+) = processed (\d+) \+ rejected (\d+) \+ failed (\d+) \+ in flight (\d+)", text)
    stale = int(re.search(r"superseded by a newer pair\): (\d+)", text).group(1))
    return [int(x) for x in m.groups()] + [stale]
b, a = status("status_before.txt"), status("status_after.txt")
received, processed, rejected, failed, in_flight, stale = [x - y for x, y in zip(a, b)]
sent = int(re.search(r"sent (\d+) frame pairs", (out / "publish.log").read_text()).group(1))
watched = re.search(r"watched [0-9.]+ s: cam120: (\d+) maps .*? dropped (\d+) \| cam60: (\d+) maps .*? dropped (\d+)",
                    (out / "watch.log").read_text())
w120, wd120, w60, wd60 = (int(x) for x in watched.groups()) if watched else (None,) * 4
print(f"Soak: {minutes} min at {rate} Hz, {count} pairs of 960×604 asked for.\n")
print("| counter | value |\n|---|---:|")
for name, value in [("sent by the publisher", sent), ("received by the daemon", received),
                    ("processed (both maps published)", processed), ("rejected", rejected),
                    ("failed", failed), ("in flight at the end", in_flight),
                    ("never taken (superseded: latest frame wins)", stale),
                    ("CAM-120 maps the watcher got", w120), ("CAM-60 maps the watcher got", w60),
                    ("sequence gaps the watcher saw, CAM-120 / CAM-60", f"{wd120} / {wd60}")]:
    print(f"| {name} | {value} |")
checks = [("received = processed + rejected + failed + in flight", received == processed + rejected + failed + in_flight),
          ("sent = received + never taken", sent == received + stale),
          ("every processed pair reached the watcher (both cameras)", w120 is not None and w120 >= processed and w60 >= processed)]
print()
for text, ok in checks:
    print(f"- {'✓' if ok else '✗'} {text}")
def drift(key):
    base = next((r for r in rows if int(r["t_s"]) >= 60), rows[0])
    first, last = float(base[key]), float(rows[-1][key])
    return first, last, 100.0 * (last - first) / first
print("\n| process | RSS at 1 min KiB | RSS at the end KiB | drift | fds at 1 min → end |\n|---|---:|---:|---:|---|")
for proc in ["daemon", "publish", "watch"]:
    f, l, d = drift(f"{proc}_rss_kib")
    base = next((r for r in rows if int(r["t_s"]) >= 60), rows[0])
    print(f"| {proc} | {f:.0f} | {l:.0f} | {d:+.2f} % | {base[proc + '_fds']} → {rows[-1][proc + '_fds']} |")
# RSS over time, one polyline per process, each scaled to its own first sample.
w, h, pad = 640, 240, 40
ts = [int(r["t_s"]) for r in rows]
span = max(ts[-1], 1)
colours = {"daemon": "#c0392b", "publish": "#2980b9", "watch": "#27ae60"}
lines = []
base = next((r for r in rows if int(r["t_s"]) >= 60), rows[0])
for proc, colour in colours.items():
    values = [min(max(float(r[f"{proc}_rss_kib"]) / float(base[f"{proc}_rss_kib"]), 0.9), 1.1) for r in rows]
    pts = " ".join(f"{pad + (w - 2 * pad) * t / span:.1f},{h - pad - (h - 2 * pad) * (v - 0.9) / 0.2:.1f}" for t, v in zip(ts, values))
    lines.append(f'<polyline fill="none" stroke="{colour}" stroke-width="1.5" points="{pts}"/>')
labels = "".join(f'<text x="{w - pad - 60}" y="{pad + 14 * i}" fill="{c}" font-size="11">{p}</text>' for i, (p, c) in enumerate(colours.items()))
axes = (f'<line x1="{pad}" y1="{h - pad}" x2="{w - pad}" y2="{h - pad}" stroke="#888"/>'
        f'<line x1="{pad}" y1="{pad}" x2="{pad}" y2="{h - pad}" stroke="#888"/>'
        f'<text x="{pad}" y="{h - 10}" font-size="11">0 s</text><text x="{w - pad - 30}" y="{h - 10}" font-size="11">{span} s</text>'
        f'<text x="2" y="{pad + 4}" font-size="11">1.1×</text><text x="2" y="{h - pad}" font-size="11">0.9×</text>'
        f'<text x="{pad + 4}" y="16" font-size="12">RSS ÷ the sample at 1 min (clipped to 0.9–1.1), {minutes} min at {rate} Hz</text>')
(out / "rss.svg").write_text(f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif">{axes}{"".join(lines)}{labels}</svg>\n')
PY
cat "$out/summary.md"
