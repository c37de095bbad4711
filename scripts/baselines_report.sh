#!/usr/bin/env bash
# The baselines table (issue 7): expert, random, Fast Downward, a text-prompt VLM and VLM-TAMP-style (that VLM as
# its subgoal proposer) on containment/id and sorting/id, into runs/baselines/ and the results section of
# docs/baselines.md (the full report, with its plots, in docs/baselines/).
#
#   scripts/baselines_report.sh [--text-checkpoint DIR] [--episodes N] [--workers K] [--runs DIR] [--port P]
#                               [--max-new-tokens T] [--suites "containment/id sorting/id"]
#                               [--report-dir docs/baselines] [--doc docs/baselines.md]
#
# Rerunning continues where it stopped: an existing run folder is resumed (more --episodes extend it). The server it
# starts (random, fast-downward and the text checkpoint, on 127.0.0.1) is stopped on exit.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PY:-.venv/bin/python}
TEXT_CHECKPOINT=checkpoints/text-tiny
EPISODES=50
WORKERS=2
RUNS=runs/baselines
PORT=8765
MAX_NEW_TOKENS=1024
SUITES="containment/id sorting/id"
REPORT_DIR=docs/baselines
DOC=docs/baselines.md

while [ $# -gt 0 ]; do
  case "$1" in
    --text-checkpoint) TEXT_CHECKPOINT=$2; shift 2 ;;
    --episodes) EPISODES=$2; shift 2 ;;
    --workers) WORKERS=$2; shift 2 ;;
    --runs) RUNS=$2; shift 2 ;;
    --port) PORT=$2; shift 2 ;;
    --max-new-tokens) MAX_NEW_TOKENS=$2; shift 2 ;;
    --suites) SUITES=$2; shift 2 ;;
    --report-dir) REPORT_DIR=$2; shift 2 ;;
    --doc) DOC=$2; shift 2 ;;
    -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
    *) echo "error: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

if [ ! -f "$TEXT_CHECKPOINT/planner.json" ]; then
  cat >&2 <<EOF
error: no checkpoint at $TEXT_CHECKPOINT (the trained text-prompt tiny is checkpoints/text-tiny once it exists).
An untrained stand-in with the text prompt style (its answers do not parse; it measures cost, not skill):
  $PY -c "from dataclasses import replace; from planner.tiny import TinySpec, build_tiny_checkpoint; build_tiny_checkpoint('runs/checkpoints/tiny-text', replace(TinySpec.load(), prompt_style='text', name='tiny-text'))"
  $0 --text-checkpoint runs/checkpoints/tiny-text
EOF
  exit 2
fi
TEXT_NAME=$("$PY" -c "import sys; from planner.manifest import Manifest; m = Manifest.load(sys.argv[1]); \
assert m.prompt_style == 'text', f'{sys.argv[1]} has prompt style {m.prompt_style!r}, not text'; print(m.name)" \
  "$TEXT_CHECKPOINT")
ENDPOINT=http://127.0.0.1:$PORT
mkdir -p "$RUNS"

"$PY" -m server --checkpoint random=checkpoints/random --checkpoint fast-downward=checkpoints/fast-downward \
  --checkpoint "$TEXT_NAME=$TEXT_CHECKPOINT" --port "$PORT" >"$RUNS/server.log" 2>&1 &
SERVER_PID=$!
trap 'kill "$SERVER_PID" 2>/dev/null || true; wait "$SERVER_PID" 2>/dev/null || true' EXIT

# run NAME COMMAND ARGS...: one run folder, resumed if it exists; its wall time is appended to timings.tsv.
run() {
  local name=$1; shift
  local out=$RUNS/$name resume=()
  [ -f "$out/manifest.json" ] && resume=(--resume)
  local started=$SECONDS
  "$PY" -m sim_harness "$@" --episodes "$EPISODES" --workers "$WORKERS" --out "$out" "${resume[@]}" --no-progress
  printf '%s\t%s\t%d\n' "$name" "$EPISODES" $((SECONDS - started)) >>"$RUNS/timings.tsv"
}

for suite in $SUITES; do
  tag=${suite//\//-}
  common=(--suite "$suite" --endpoint "$ENDPOINT" --ready-timeout-s 600)
  run "expert-$tag" expert --suite "$suite" --label expert
  run "random-$tag" eval "${common[@]}" --planner random --label random
  run "fast-downward-$tag" eval "${common[@]}" --planner fast-downward --label "Fast Downward"
  run "text-$tag" eval "${common[@]}" --planner "$TEXT_NAME" --max-new-tokens "$MAX_NEW_TOKENS" \
    --label "text-prompt VLM ($TEXT_NAME)"
  run "vlm-tamp-$tag" eval "${common[@]}" --harness-planner vlm_tamp --planner "$TEXT_NAME" \
    --max-new-tokens "$MAX_NEW_TOKENS" --label "VLM-TAMP ($TEXT_NAME)"
done

"$PY" -m sim_harness report "$RUNS"/*/ --out "$REPORT_DIR" --markdown report.md --title "Baselines (issue 7)"

# The report's results table (with its caption) goes into docs/baselines.md between the markers; the run table and
# the plots stay in the full report.
"$PY" - "$REPORT_DIR/report.md" "$DOC" "$RUNS" <<'EOF'
import os, sys
from pathlib import Path

report, doc, runs = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
lines = report.read_text().splitlines()
start = next(i for i, line in enumerate(lines) if line.startswith("Success is the share"))
table_rows = [i for i in range(start, len(lines)) if lines[i].startswith("|")]
end = next(i for i in table_rows if i + 1 not in table_rows)  # the last row of the first table
begin_mark, end_mark = "<!-- baselines-report:start -->", "<!-- baselines-report:end -->"
text = doc.read_text()
head, _, rest = text.partition(begin_mark)
_, _, tail = rest.partition(end_mark)
table = "\n".join(lines[start : end + 1])
body = f"{begin_mark}\nFrom `{runs}/` by `scripts/baselines_report.sh`; runs and plots: [{report}]({os.path.relpath(report, doc.parent)}).\n\n{table}\n{end_mark}"
tmp = doc.with_name(doc.name + ".tmp")
tmp.write_text(head + body + tail)
os.replace(tmp, doc)
print(f"wrote {doc}")
EOF
