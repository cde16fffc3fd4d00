#!/usr/bin/env bash
# Regenerate every committed report under results/ from its tables (the commands of results/README.md),
# into the folders themselves, or under ${1} when given (to compare: `diff -r` against results/).
set -euo pipefail
cd "$(dirname "$0")/.."
SLFM=.venv/bin/slfm
DEST=${1:-results}
R=results

report() {  # report OUT DIR...: OUT relative to results/
    local out=$1
    shift
    mkdir -p "$DEST/$out"
    "$SLFM" report "$@" --out "$DEST/$out" > /dev/null
    echo "regenerated $DEST/$out/report.md"
}

report avoiding-d3il $R/avoiding-d3il $R/avoiding-d3il-paper $R/avoiding-d3il-window/window1 \
    $R/avoiding-d3il-window/window10 $R/avoiding-d3il-settings/* $R/avoiding-d3il-sources \
    $R/avoiding-d3il-dp $R/avoiding-d3il-dp-ema $R/avoiding-d3il-dp-3000 $R/avoiding-d3il-dp-4000 \
    $R/avoiding-d3il-dp-5000
report avoiding-d3il-avx512 $R/avoiding-d3il-avx512 $R/avoiding-d3il-avx512/*=* $R/avoiding-d3il-dp-5000
report avoiding-d3il-dp-length $R/avoiding-d3il-dp $R/avoiding-d3il-dp-length/epochs2000 \
    $R/avoiding-d3il-dp-length/epochs3000
report avoiding-d3il-interfaces $R/avoiding-d3il-interfaces $R/avoiding-d3il-interfaces/deterministic
report avoiding-d3il-paper-s1-avx2 $R/avoiding-d3il-paper-s1-avx2
# the paper preset's runs trained on one CPU kind (AMD EPYC, AVX2), seed 1 its retrain: single tables
P=$R/avoiding-d3il-paper
report avoiding-d3il-paper-avx2 $R/avoiding-d3il-paper-s1-avx2/avoiding_{episodes,interventions}-slfm-s1*.parquet \
    $(ls $P/avoiding_{episodes,steps,interventions,sources}-{slfm-s0,slfm-s3,slfm-s4,fm-s0,fm-s3,fm-s4}{,-depth}.parquet \
      2> /dev/null)
report avoiding-d3il-rerun $R/avoiding-d3il-rerun
report avoiding-d3il-window/window1 $R/avoiding-d3il-window/window1
report avoiding-d3il-window/window10 $R/avoiding-d3il-window/window10
report avoiding-pointmass $R/avoiding-pointmass
report crossing $R/crossing
report crossing/state-variant $R/crossing/state-variant
report pusht $R/pusht
report pusht-iso $R/pusht-iso
report pusht-length $R/pusht $R/pusht-length/epochs1000 $R/pusht-length/epochs2000
