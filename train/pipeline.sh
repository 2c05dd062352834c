#!/usr/bin/env bash
# The whole training schedule, one stage after the other, then the exports:
#
#     cd train && ./pipeline.sh DATA RUNS [options for every stage, e.g. --threads 1]
#
# Run it again to resume: each stage resumes from its last checkpoint or is already done. A stage
# stopped by SIGINT/SIGTERM checkpoints and ends the script (exit 130/143). SEG=DIR uses an
# existing seg run directory; FFM_TYPES="bottleneck" limits the fusion-module types (loosely
# coupled, stage I and with the PWC-Net; tightly coupled).
set -euo pipefail
data=${1:?usage: pipeline.sh DATA RUNS [options]}
runs=${2:?usage: pipeline.sh DATA RUNS [options]}
shift 2
python=${PYTHON:-python}
seg=${SEG:-$runs/seg}
types=${FFM_TYPES:-basic residual bottleneck}
stage() { "$python" -m semshare_train.train "$@"; }

stage seg --data "$data" --run "$seg" "$@"
stage flow --data "$data" --run "$runs/flow_sup" "$@"
stage flow --data "$data" --run "$runs/flow_unsup" --init "$runs/flow_sup" --flow-loss unsup --epochs 2 "$@"
stage flow --data "$data" --run "$runs/flow_sem" --init "$runs/flow_unsup" --flow-loss semantic --epochs 2 "$@"
stage tight --data "$data" --run "$runs/tight" --init "$seg" "$@"
for t in $types; do
    stage ffm --data "$data" --run "$runs/ffm_$t" --init "$seg" --ffm60 "$t" --ffm120 "$t" "$@"
    stage finetune --data "$data" --run "$runs/ft_$t" --init "$runs/ffm_$t" --ffm60 "$t" --ffm120 "$t" "$@"
    stage ffm --data "$data" --run "$runs/ffm_pwc_$t" --init "$seg" --flow-run "$runs/flow_sem" \
        --flow-scale 1.0 --ffm60 "$t" --ffm120 "$t" "$@"
    stage ffm --data "$data" --run "$runs/ffm_tight_$t" --init "$runs/tight" --ffm60 "$t" --ffm120 "$t" "$@"
done

out=$runs/export
mkdir -p "$out"
"$python" -m semshare_train.export "$seg" --seg-out "$out/baseline.safetensors"
"$python" -m semshare_train.export "$runs/flow_sem" --flow-out "$out/pwc_lite.safetensors"
# The daemon's CAM-60 is twice the training size (960×604 vs 480×302): the PWC-Net trained at
# --flow-scale 1.0 runs at 0.5 there, at the resolution it was trained at.
for t in $types; do
    "$python" -m semshare_train.export "$runs/ft_$t" --dual-out "$out/loosely_$t.safetensors"
    "$python" -m semshare_train.export "$runs/ffm_pwc_$t" --dual-out "$out/loosely_pwc_$t.safetensors" --flow-scale 0.5
    "$python" -m semshare_train.export "$runs/ffm_tight_$t" --dual-out "$out/tightly_$t.safetensors"
done
echo "exported to $out"
