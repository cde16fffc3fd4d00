#!/usr/bin/env bash
# The crossing-flow runs behind results/crossing/: every method x seeds 0-2 with the task's
# default settings, then the report. Usage: bash scripts/crossing_runs.sh RUNS_DIR RESULTS_DIR
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/crossing}
RESULTS=${2:-results/crossing}
SLFM=${SLFM:-.venv/bin/slfm}
for seed in 0 1 2; do
    for method in slfm slfm-nolift fm cpd mm-fm modal-coupling z-field; do
        run="$RUNS/$method-s$seed"
        # --resume finishes an interrupted run and does nothing for a finished one
        "$SLFM" train --task crossing --method "$method" --seed "$seed" --resume \
            --out "$run" --set train.threads="${THREADS:-0}" --no-progress
        "$SLFM" deploy --checkpoint "$run" --out "$RESULTS"
    done
done
# the variant in which the state decides which pairs cross
for method in slfm slfm-nolift fm; do
    run="$RUNS/state-$method-s0"
    "$SLFM" train --task crossing --method "$method" --seed 0 --resume \
        --set data.variant=state --out "$run" --set train.threads="${THREADS:-0}" --no-progress
    "$SLFM" deploy --checkpoint "$run" --out "$RESULTS/state-variant"
done
"$SLFM" report "$RESULTS"
"$SLFM" report "$RESULTS/state-variant"
