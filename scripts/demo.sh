#!/usr/bin/env bash
# The main job on built-in data: the crossing-flow diagnostic for SL-FM, SL-FM without
# lift and FM (train, deploy, report), written to ${1:-runs/demo}.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/demo}
SLFM=.venv/bin/slfm
for method in slfm slfm-nolift fm; do
    if [ ! -f "$OUT/$method/model.safetensors" ]; then
        "$SLFM" train --task crossing --method "$method" --seed 0 --out "$OUT/$method"
    fi
    "$SLFM" deploy --checkpoint "$OUT/$method" --out "$OUT/results"
done
"$SLFM" report "$OUT/results"
echo "report: $OUT/results/report.md, figure: $OUT/results/crossing_paths.png"
