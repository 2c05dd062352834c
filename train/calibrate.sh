#!/usr/bin/env bash
# Post-hoc class balancing of one model file: its per-class logit offsets fitted on a calibration
# split, written into a copy of the file, and the copy checked against PyTorch:
#
#     cd train && ./calibrate.sh SEMSHARED DATA IN.safetensors OUT.safetensors [THREADS]
#
# DATA is an export (`semshare sim export`) rendered from a seed used nowhere in training or
# testing: the shipped files' is `--pairs 300 --seed 13 --size 960x604`. A dual-camera file gets
# one set of offsets per camera (`logit_bias60`, `logit_bias120`); a segmentation file, which
# serves both cameras, one set fitted on both (added to `classifier.high_classifier.bias`).
# Environment: PYTHON (default python), KEEP=DIR keeps the logits and the fitted offsets there.
set -euo pipefail
usage="usage: calibrate.sh SEMSHARED DATA IN.safetensors OUT.safetensors [THREADS]"
semshared=${1:?$usage}
data=${2:?$usage}
in=${3:?$usage}
out=${4:?$usage}
threads=${5:-2}
python=${PYTHON:-python}
[ -x "$semshared" ] || { echo "error: $semshared: not an executable semshared" >&2; exit 2; }
[ -f "$in" ] || { echo "error: $in: no such model file" >&2; exit 2; }
mapfile -t pairs < <(cd "$data" && ls | sed -n 's/^\([0-9]\{4\}\)_120\.png$/\1/p')
[ "${#pairs[@]}" -gt 0 ] || { echo "error: $data: no NNNN_120.png pairs (an export of semshare sim export)" >&2; exit 2; }
if [ -n "${KEEP:-}" ]; then work=$KEEP; mkdir -p "$work"; else work=$(mktemp -d); trap 'rm -rf "$work"' EXIT; fi
mode=$("$python" -c 'import sys; from safetensors import safe_open
print((safe_open(sys.argv[1], "np").metadata() or {}).get("semshare.mode", "segmentation"))' "$in")
echo "calibrate $in ($mode) on ${#pairs[@]} pairs of $data"
n=0
for p in "${pairs[@]}"; do
    if [ "$mode" = segmentation ]; then
        for cam in 60 120; do
            mkdir -p "$work/seg$cam"
            "$semshared" infer --weights "$in" --image "$data/${p}_$cam.png" --logits-out "$work/seg$cam/$p.safetensors" \
                --threads "$threads" >/dev/null 2>"$work/infer.log" || { cat "$work/infer.log" >&2; exit 1; }
        done
    else
        mkdir -p "$work/dual"
        "$semshared" infer --weights "$in" --pair "$data/${p}_120.png" "$data/${p}_60.png" \
            --logits-out "$work/dual/$p.safetensors" --threads "$threads" >/dev/null 2>"$work/infer.log" \
            || { cat "$work/infer.log" >&2; exit 1; }
    fi
    n=$((n + 1))
    if [ $((n % 50)) -eq 0 ] || [ "$n" -eq "${#pairs[@]}" ]; then echo "  logits of $n/${#pairs[@]} pairs"; fi
done
stem=${pairs[-1]}
if [ "$mode" = segmentation ]; then
    "$python" -m semshare_train.calibrate fit --logits "$work/seg60" --camera 60 --logits "$work/seg120" --camera 120 \
        --data "$data" --json "$work/bias.json"
    "$python" -m semshare_train.calibrate apply --weights "$in" --bias "$work/bias.json" --out "$out" \
        --check-image "$data/${stem}_60.png" --semshared "$semshared"
else
    for cam in 60 120; do
        "$python" -m semshare_train.calibrate fit --logits "$work/dual" --camera $cam --data "$data" --json "$work/bias$cam.json"
    done
    "$python" -m semshare_train.calibrate apply --weights "$in" --bias60 "$work/bias60.json" --bias120 "$work/bias120.json" \
        --out "$out" --check-dual "$data/${stem}_120.png" "$data/${stem}_60.png" --semshared "$semshared"
fi
