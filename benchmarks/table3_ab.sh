#!/usr/bin/env bash
# Table 3 (1000 seeds) interleaved against an older tree (issue 27 item 9):
#   git archive 5e2408d | (mkdir -p /tmp/old && tar -x -C /tmp/old)
#   benchmarks/table3_ab.sh /tmp/old 4
# Each round: the old tree (its own benchmarks/table3.py, on PYTHONPATH), then this tree
# with --no-metric-paper, then with metric_paper; the compilation cache off.  One JSON line
# per run, prefixed old / nomp / mp; the rounds' ratios are the comparison (the VM's speed
# moves between rounds).
set -euo pipefail
OLD=${1:?usage: benchmarks/table3_ab.sh OLD_TREE [ROUNDS]}
ROUNDS=${2:-3}
HERE="$(cd "$(dirname "$0")/.." && pwd)"
PY="${PYTHON:-$HERE/.venv/bin/python}"
for r in $(seq 1 "$ROUNDS"); do
  echo "== round $r $(date -u +%H:%M:%S) load $(cut -d' ' -f1 /proc/loadavg)"
  (cd "$OLD" && PYTHONPATH="$OLD" "$PY" benchmarks/table3.py 2>&1 | tail -1 | sed 's/^/old   /')
  (cd "$HERE" && JAXFID_CACHE_DIR=off "$PY" benchmarks/table3.py --no-metric-paper 2>&1 | tail -1 | sed 's/^/nomp  /')
  (cd "$HERE" && JAXFID_CACHE_DIR=off "$PY" benchmarks/table3.py 2>&1 | tail -1 | sed 's/^/mp    /')
done
