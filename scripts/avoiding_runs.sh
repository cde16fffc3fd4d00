#!/usr/bin/env bash
# The Avoiding runs behind results/avoiding/: train (cpu preset, the 96 real demonstrations),
# then free deployment of 480 rollouts, for each "method seed" line on stdin; two jobs at a
# time, one torch thread each. A rerun resumes unfinished trainings and skips finished ones.
# Usage: printf 'slfm 0\nfm 0\n' | bash scripts/avoiding_runs.sh RUNS_DIR RESULTS_DIR
set -euo pipefail
cd "$(dirname "$0")/.."
export RUNS=${1:-runs/avoiding} RESULTS=${2:-results/avoiding} SLFM=${SLFM:-.venv/bin/slfm}
xargs -P "${JOBS:-2}" -L 1 bash -c '
    set -e
    run="$RUNS/$0-s$1"
    "$SLFM" train --task avoiding --method "$0" --seed "$1" --preset cpu --set train.threads=1 \
        --out "$run" --resume --no-progress
    # per-step trajectories only for seed 0 (the report draws one seed per method)
    "$SLFM" deploy --task avoiding --checkpoint "$run" --episodes 480 --out "$RESULTS" --no-progress \
        $( [ "$1" = 0 ] || echo --no-trajectories )
'
