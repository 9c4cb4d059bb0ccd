#!/usr/bin/env bash
# Rerun the committed study from scratch and refresh results/ (datasets, runs and evaluations go to $OUT).
#   studies/paper.sh                # the `full` preset (about five hours on a 2-core CPU machine)
#   PRESET=second studies/paper.sh  # issue #15's second edition (about 19 h there: studies/estimate_wall.py second)
#   PRESET=ci studies/paper.sh      # the CI preset (a few minutes)
set -euo pipefail
cd "$(dirname "$0")/.."
PRESET="${PRESET:-full}"
OUT="${OUT:-study_${PRESET}}"
RESULTS="${RESULTS:-results}"
make .venv/.installed >/dev/null
.venv/bin/seqampc study --preset "$PRESET" --out "$OUT" "$@"
.venv/bin/python studies/export_results.py "$OUT" "$RESULTS"
