#!/usr/bin/env bash
# The chaos loop of issue 14: ROUNDS rounds of `kill -9` of a random party (daemon, sensor,
# planner) at a random moment, each followed by a restart, invariants checked every round
# (tests/src/bin/chaos.rs says which). Release binaries, the tests' rig (64×48 and 48×32, the
# LR-ASPP fixture's weights). Out of CI: about 4 s a round.
#
#   tests/chaos.sh [ROUNDS] [SEED] [OUT]        # defaults: 100, random, target/chaos
#
# Prints a line per round and a summary table (recovery p50 / p99 / max per victim), written
# with rounds.csv to OUT; the children's output goes to OUT/children.log. Exit 1 on a violation.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-100}
seed=${2:-}
out=${3:-target/chaos}
mkdir -p "$out"
cargo build --release -q -p semshare-service --bin semshared \
    -p semshare-system-tests --bin chaos --bin system-sensor --bin system-planner
args=(--rounds "$rounds" --out "$out")
[ -n "$seed" ] && args+=(--seed "$seed")
SEMSHARED_BIN=target/release/semshared target/release/chaos "${args[@]}" 2>"$out/children.log"
