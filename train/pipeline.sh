#!/usr/bin/env bash
# The whole training schedule, one stage after the other, then the exports:
#
#     cd train && ./pipeline.sh DATA RUNS [options for every stage, e.g. --threads 1]
#
# Run it again to resume: each stage resumes from its last checkpoint or is already done. A stage
# stopped by SIGINT/SIGTERM checkpoints and ends the script (exit 130/143). SEG=DIR uses an
# existing seg run directory; FFM_TYPES="bottleneck" limits the fusion-module types.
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
for t in $types; do
    stage ffm --data "$data" --run "$runs/ffm_$t" --init "$seg" --ffm60 "$t" --ffm120 "$t" "$@"
    stage finetune --data "$data" --run "$runs/ft_$t" --init "$runs/ffm_$t" --ffm60 "$t" --ffm120 "$t" "$@"
done

out=$runs/export
mkdir -p "$out"
"$python" -m semshare_train.export "$seg" --seg-out "$out/baseline.safetensors"
"$python" -m semshare_train.export "$runs/flow_sem" --flow-out "$out/pwc_lite.safetensors"
for t in $types; do
    "$python" -m semshare_train.export "$runs/ft_$t" --dual-out "$out/loosely_$t.safetensors"
done
echo "exported to $out"
