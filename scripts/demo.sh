#!/usr/bin/env bash
# The main job on built-in data, written to ${1:-runs/demo}:
# 1. the crossing-flow diagnostic for SL-FM, SL-FM without lift and FM (one sweep: train, deploy, report);
# 2. a short Avoiding run on the built-in scripted demonstrator and the point-mass backend
#    (no data files needed): train SL-FM briefly, deploy it, and run the same-prefix
#    counterfactual protocol on it, render the branches of its first matched state as a video
#    (2-D, point mass), then report.
# The crossing sweep (two workers) and the Avoiding training run side by side, one torch thread each, so the
# demo uses the cores it has without oversubscribing them (slfm_cli/core/threads.py).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/demo}
SLFM=.venv/bin/slfm
mkdir -p "$OUT"
"$SLFM" sweep --task crossing --methods slfm,slfm-nolift,fm --seeds 0 --runs "$OUT" --results "$OUT/results" \
    --workers 2 > "$OUT/crossing-sweep.log" &
crossing=$!
trap 'kill "$crossing" 2> /dev/null || true' EXIT  # a failed step below stops the sweep too
run="$OUT/avoiding-slfm"
if [ ! -f "$run/model.safetensors" ]; then
    "$SLFM" train --task avoiding --method slfm --seed 0 --preset cpu --epochs 200 \
        --set data.source=scripted --set data.n_demos=48 --set env.backend=pointmass --out "$run" --no-progress
fi
wait "$crossing" || { echo "the crossing sweep failed: $OUT/crossing-sweep.log" >&2; exit 1; }
"$SLFM" deploy --checkpoint "$run" --episodes 96 --out "$OUT/avoiding" --no-progress
"$SLFM" intervene --checkpoint "$run" --pairs all --window 5 --states 16 --out "$OUT/avoiding" --no-progress \
    --video 1
"$SLFM" report "$OUT/avoiding" > /dev/null
echo "crossing report: $OUT/results/report.md (figure crossing_paths.png; runs $OUT/METHOD-s0)"
echo "avoiding report: $OUT/avoiding/report.md (deployment, same-prefix intervention; figure avoiding_rollouts.png)"
echo "branch video: $OUT/avoiding/videos/branches-slfm-s0-band-state0.mp4 (GIF and poster PNG beside it)"
