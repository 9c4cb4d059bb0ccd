#!/usr/bin/env bash
# The second edition (issue #24) as a background job that spans sessions: start it, or resume it where the last
# session stopped (every stage is skipped when its artefact is current, and generation and training resume
# mid-stage). Output: study_second/ (ignored by git), its log study_second.log; when it finishes, paper.sh exports
# it into results/second/ with its report.
#   studies/second.sh          # start or resume, niced, in the background; prints the pid
#   studies/second.sh status   # is it running; stages done of planned
#   studies/second.sh stop     # stop it cleanly before a session ends (SIGTERM: the stage records its time; a
#                              # background job ignores SIGINT), then snapshot
#   studies/second.sh snapshot # copy what is finished to results/second/ (+ PROGRESS.md): commit that before a stop
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-study_second}"
case "${1:-start}" in
  start)
    if [ -f "$OUT.pid" ] && kill -0 "$(cat "$OUT.pid")" 2>/dev/null; then
      echo "already running (pid $(cat "$OUT.pid")); log: $OUT.log"; exit 0
    fi
    make .venv/.installed >/dev/null
    PRESET=second OUT="$OUT" RESULTS=results/second nohup nice -n 10 studies/paper.sh >>"$OUT.log" 2>&1 &
    echo $! >"$OUT.pid"
    echo "started the second edition (pid $!); log: $OUT.log; progress: studies/second.sh status" ;;
  status)
    if [ -f "$OUT.pid" ] && kill -0 "$(cat "$OUT.pid")" 2>/dev/null; then echo "running (pid $(cat "$OUT.pid"))";
    else echo "not running"; fi
    [ -f "$OUT/study.json" ] && .venv/bin/python -c "
import sys; sys.path.insert(0, 'studies'); from pathlib import Path; import export_results as e
print(e.progress(Path('$OUT'), Path('results/second')))" ;;
  stop)
    if [ -f "$OUT.pid" ] && kill -0 "$(cat "$OUT.pid")" 2>/dev/null; then
      pkill -TERM -P "$(cat "$OUT.pid")" || true   # the study process under paper.sh; it stops its workers
      while kill -0 "$(cat "$OUT.pid")" 2>/dev/null; do sleep 1; done
      echo "stopped; finished work is kept (studies/second.sh resumes it)"
    else echo "not running"; fi ;;
  snapshot)
    .venv/bin/python studies/export_results.py --progress "$OUT" results/second ;;
  *) echo "usage: studies/second.sh [start|status|stop|snapshot]" >&2; exit 2 ;;
esac
