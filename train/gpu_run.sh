#!/usr/bin/env bash
# Every shipped model from nothing, in about ten minutes of wall time on one GPU machine (16 cores,
# PyTorch installed, nothing installable): render the training data with the release `semshare`,
# train each stage for a fixed number of minutes (`--minutes`: the step count is set by timing the
# first steps), export the daemon's files and check each against `semshared` (when given), then
# fit each file's per-class logit offsets on a calibration split (`calibrate.sh`, seed 13).
#
#     cd train && ./gpu_run.sh OUT            # on the GPU machine (DEVICE=cuda)
#     cd train && TINY=1 ./gpu_run.sh /tmp/g  # the same script at a tiny size on this CPU, first
#
# OUT gets data/ (the export), runs/ (one run directory per stage: rerun the script to resume a
# stage that was stopped), models/ (the .safetensors files, each under 16 MiB: baseline,
# loosely_bottleneck, loosely_bottleneck_ft, loosely_pwc_bottleneck, tightly_bottleneck) and
# log.txt (every stage's output with the time it took).
#
# The binaries must run where the script runs. The device machine receives at most 64 MiB of
# untracked files, so carry stripped copies:
#     cargo build --release -p semshare-client --bin semshare -p semshare-service --bin semshared
#     mkdir -p train/bin && strip -o train/bin/semshare target/release/semshare \
#         && strip -o train/bin/semshared target/release/semshared
# (SEMSHARE / SEMSHARED default to train/bin/ when it exists, else target/release/).
#
# Environment (defaults for the GPU machine):
#   DEVICE=cuda THREADS=16 WORKERS=14 PAIRS=500 SIZE=960x604 CROP=480x302 SCALES=0.5,1.25
#   SEG_MIN=2 FLOW_MIN=1 TIGHT_MIN=0.75 FFM_MIN=0.4 FT_MIN=0.75 (minutes per stage; FT_MIN for
#   each of the two fine-tunes, loosely and tightly coupled)
#   SEG_BATCH=32 PAIR_BATCH=8 PAIR_SIZE=960x604 (the dual stages' pair size)
#   FT_LR=0.002 (the fine-tune's rate: the stage's default 0.015 is the from-scratch one, and
#   0.002 is what lifted the CPU-trained default, models/README.md)
#   CAL_PAIRS=60 (the calibration split, seed 13; 0: the files stay uncalibrated and
#   `calibrate.sh` can calibrate them anywhere later, e.g. on 300 pairs as models/README.md did)
#   PYTHON=python
#   TINY=1: DEVICE=cpu, 12 pairs at 256x160, 0.1 minutes per stage (a check of the script itself)
set -euo pipefail
out=${1:?usage: gpu_run.sh OUT}
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/.." && pwd)
if [[ ${TINY:-0} == 1 ]]; then
    : "${DEVICE:=cpu}" "${THREADS:=1}" "${WORKERS:=0}" "${PAIRS:=12}" "${SIZE:=256x160}" "${CROP:=128x80}"
    : "${SEG_MIN:=0.1}" "${FLOW_MIN:=0.1}" "${TIGHT_MIN:=0.1}" "${FFM_MIN:=0.1}" "${FT_MIN:=0.1}"
    : "${SEG_BATCH:=2}" "${PAIR_BATCH:=2}" "${PAIR_SIZE:=256x160}" "${FLOW_CROP:=128x64}" "${VAL_FRACTION:=0.34}"
    : "${CAL_PAIRS:=4}"
fi
DEVICE=${DEVICE:-cuda} THREADS=${THREADS:-16} WORKERS=${WORKERS:-14} PAIRS=${PAIRS:-500}
SIZE=${SIZE:-960x604} CROP=${CROP:-480x302} SCALES=${SCALES:-0.5,1.25}
SEG_MIN=${SEG_MIN:-2} FLOW_MIN=${FLOW_MIN:-1} TIGHT_MIN=${TIGHT_MIN:-0.75} FFM_MIN=${FFM_MIN:-0.4}
FT_MIN=${FT_MIN:-0.75} SEG_BATCH=${SEG_BATCH:-32} PAIR_BATCH=${PAIR_BATCH:-8} PAIR_SIZE=${PAIR_SIZE:-960x604}
FLOW_CROP=${FLOW_CROP:-448x256} VAL_FRACTION=${VAL_FRACTION:-0.05} CAL_PAIRS=${CAL_PAIRS:-60}
python=${PYTHON:-python}
bin_dir=$repo/target/release
[[ -x $here/bin/semshare ]] && bin_dir=$here/bin
SEMSHARE=${SEMSHARE:-$bin_dir/semshare}
SEMSHARED=${SEMSHARED:-$bin_dir/semshared}

mkdir -p "$out"/runs "$out"/models
out=$(cd "$out" && pwd)
log=$out/log.txt
say() { echo "[gpu_run $(date -u +%H:%M:%S)] $*" | tee -a "$log"; }
started=$SECONDS

[[ -x $SEMSHARE ]] || { say "no semshare binary at $SEMSHARE (see the header of this script)"; exit 2; }
"$python" - <<EOF || { say "the Python environment cannot train (above)"; exit 2; }
import torch, torchvision, safetensors, numpy, PIL
if "$DEVICE".startswith("cuda") and not torch.cuda.is_available():
    raise SystemExit("DEVICE=$DEVICE but torch.cuda.is_available() is False")
print(f"torch {torch.__version__}, torchvision {torchvision.__version__}, device $DEVICE"
      + (f" ({torch.cuda.get_device_name()})" if "$DEVICE".startswith("cuda") else ""))
EOF

data=$out/data
if [[ ! -f $data/manifest.json ]]; then
    say "render $PAIRS pairs at $SIZE (seed 11)"
    t=$SECONDS
    "$SEMSHARE" sim export --pairs "$PAIRS" --seed 11 --size "$SIZE" --out "$data" --threads "$THREADS" \
        2>&1 | tr '\r' '\n' | tail -n 1 | tee -a "$log"
    say "rendered in $((SECONDS - t)) s"
fi

common=(--data "$data" --device "$DEVICE" --threads "$THREADS" --workers "$WORKERS"
        --val-fraction "$VAL_FRACTION" --val-limit 40 --val-every 1000 --log-every 50)
stage() {  # stage NAME ARGS...: one training run, its output in the log, resumed if it exists
    local name=$1 t=$SECONDS
    shift
    say "stage $name: $*"
    (cd "$here" && "$python" -m semshare_train.train "$@" "${common[@]}") 2>&1 | tr '\r' '\n' \
        | grep -v '^step ' | tee -a "$log"
    say "stage $name done in $((SECONDS - t)) s"
}
runs=$out/runs
stage seg seg --run "$runs/seg" --crop "$CROP" --scales "$SCALES" --rare-crop 0.5 --ohem 0.3 \
    --batch "$SEG_BATCH" --minutes "$SEG_MIN"
stage flow flow --run "$runs/flow" --crop "$FLOW_CROP" --batch "$PAIR_BATCH" --minutes "$FLOW_MIN"
pairs=(--size "$PAIR_SIZE" --batch "$PAIR_BATCH")
stage ffm ffm --run "$runs/ffm" --init "$runs/seg" "${pairs[@]}" --ohem 0.3 --minutes "$FFM_MIN"
stage finetune finetune --run "$runs/ft" --init "$runs/ffm" "${pairs[@]}" --ohem 0.3 --loss60-weight 2 --lr "${FT_LR:-0.002}" \
    --minutes "$FT_MIN"
stage ffm_pwc ffm --run "$runs/ffm_pwc" --init "$runs/seg" --flow-run "$runs/flow" --flow-scale 0.5 \
    "${pairs[@]}" --ohem 0.3 --minutes "$FFM_MIN"
stage tight tight --run "$runs/tight" --init "$runs/seg" "${pairs[@]}" --minutes "$TIGHT_MIN"
stage ffm_tight ffm --run "$runs/ffm_tight" --init "$runs/tight" "${pairs[@]}" --ohem 0.3 --minutes "$FFM_MIN"
stage ft_tight finetune --run "$runs/ft_tight" --init "$runs/ffm_tight" "${pairs[@]}" --ohem 0.3 --loss60-weight 2 \
    --lr "${FT_LR:-0.002}" --minutes "$FT_MIN"

models=$out/models
check=()
stem=$(cd "$data" && ls | sed -n 's/_120\.png$//p' | tail -n 1)
if [[ -x $SEMSHARED ]]; then
    check=(--semshared "$SEMSHARED")
fi
export_one() {  # export_one RUN OPTIONS...: one export, checked against semshared when it is there
    say "export $*"
    (cd "$here" && "$python" -m semshare_train.export "$@") 2>&1 | tee -a "$log"
}
if [[ ${#check[@]} -gt 0 ]]; then
    export_one "$runs/seg" --seg-out "$models/baseline.safetensors" --check-image "$data/${stem}_120.png" "${check[@]}"
    dual=(--check-dual "$data/${stem}_120.png" "$data/${stem}_60.png" "${check[@]}")
else
    say "no semshared at $SEMSHARED: the exports are not checked against the engine"
    export_one "$runs/seg" --seg-out "$models/baseline.safetensors"
    dual=()
fi
export_one "$runs/ffm" --dual-out "$models/loosely_bottleneck.safetensors" "${dual[@]}"
export_one "$runs/ft" --dual-out "$models/loosely_bottleneck_ft.safetensors" "${dual[@]}"
export_one "$runs/ffm_pwc" --dual-out "$models/loosely_pwc_bottleneck.safetensors" --flow-scale 0.5 "${dual[@]}"
export_one "$runs/ft_tight" --dual-out "$models/tightly_bottleneck.safetensors" "${dual[@]}"
if [[ ${#check[@]} -gt 0 && $CAL_PAIRS -gt 0 ]]; then
    cal=$out/cal
    if [[ ! -f $cal/manifest.json ]]; then
        say "render the calibration split: $CAL_PAIRS pairs at $SIZE (seed 13, used nowhere in training)"
        "$SEMSHARE" sim export --pairs "$CAL_PAIRS" --seed 13 --size "$SIZE" --out "$cal" --threads "$THREADS" \
            2>&1 | tr '\r' '\n' | tail -n 1 | tee -a "$log"
    fi
    # One calibration per file, all at once on a share of the cores each (most of a file's time
    # is starting semshared once per pair), each file in place.
    mkdir -p "$out/cal_logs"
    files=("$models"/*.safetensors)
    per=$(( THREADS / ${#files[@]} > 0 ? THREADS / ${#files[@]} : 1 ))
    say "calibrate ${#files[@]} files on $CAL_PAIRS pairs, $per threads each"
    t=$SECONDS
    pids=()
    for f in "${files[@]}"; do
        (cd "$here" && PYTHON=$python ./calibrate.sh "$SEMSHARED" "$cal" "$f" "$f" "$per") \
            > "$out/cal_logs/$(basename "$f" .safetensors).txt" 2>&1 &
        pids+=($!)
    done
    failed=0
    for i in "${!pids[@]}"; do
        name=$(basename "${files[$i]}")
        if wait "${pids[$i]}"; then
            grep -v 'logit maps' "$out/cal_logs/${name%.safetensors}.txt" >> "$log"
        else
            say "calibrating $name failed:"; tee -a "$log" < "$out/cal_logs/${name%.safetensors}.txt"; failed=1
        fi
    done
    [[ $failed == 0 ]] || exit 1
    say "calibrated in $((SECONDS - t)) s"
else
    say "the files are not calibrated (no semshared, or CAL_PAIRS=0)"
fi
for f in "$models"/*.safetensors; do
    size=$(stat -c %s "$f")
    if (( size >= 16 * 1024 * 1024 )); then
        say "$f is $size bytes: over 16 MiB"
        exit 1
    fi
done
say "done in $((SECONDS - started)) s: $(ls "$models" | tr '\n' ' ')"
