#!/usr/bin/env bash
# Chapter 4's figures at the small scale as one resumable queue (each grid skips its finished
# cells, so rerunning this script continues where it stopped):
#   bash benchmarks/queue_ch4.sh             (WORKERS=2 by default: both cores)
# figure8-small-p3: Figure 8 rerun after the π_old fix (the -p2-era grid is figure8-small).
set -u
cd "$(dirname "$0")/.."
W=${WORKERS:-2}
run() { echo "$(date +%T) start $*"; "$@" || echo "failed: $*"; echo "$(date +%T) done  $*"; }
run optexp reproduce figure8 --workers "$W" --out benchmarks/out/figure8-small-p3
run python benchmarks/cartpole_novf.py --out benchmarks/out/figure8-small-p3 --seeds 5
run optexp reproduce figure10 --workers "$W" --out benchmarks/out/figure10-small
run optexp reproduce figure9 --workers "$W" --out benchmarks/out/figure9-small
