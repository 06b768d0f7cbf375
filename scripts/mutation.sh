#!/usr/bin/env bash
# Mutation testing of the math modules: ./scripts/mutation.sh [MUTANT_PATTERN ...]
#
# Sets up (scripts/setup.sh), runs mutmut 3 with the configuration in pyproject.toml
# ([tool.mutmut]: the modules to mutate, the fast ROS-free tests to run) and prints the score
# and every mutant that survived. docs/testing.md records the last score and the survivors.
#
#   ./scripts/mutation.sh                                  # all modules, from scratch
#   ./scripts/mutation.sh 'arc_servo.control.projection*'  # one module (or any mutant pattern)
#
# MUTATION_JOBS (default 1): mutmut workers; the machine is shared, keep it at 1 or 2.
# MUTATION_KEEP=1: keep mutants/ (cached verdicts) instead of starting afresh; mutmut then
# re-tests only mutants of changed functions, not survivors that a new test would kill.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh
VENV="$ROOT/.venv"
MUTMUT="$VENV/bin/mutmut"
[ -x "$MUTMUT" ] || { echo "[mutation] ERROR: $MUTMUT missing (the 'test' extra of pyproject.toml installs it)" >&2; exit 1; }

if [ "${MUTATION_KEEP:-0}" != 1 ]; then
  rm -rf mutants          # mutmut's copy of the code and its cached verdicts
fi

start=$(date +%s)
# The tests are ROS-free (tests/core); no ROS environment is needed. mutmut's progress
# line is redrawn in place: keep the log readable by dropping it.
set +e
PATH="$VENV/bin:$PATH" "$MUTMUT" run --max-children "${MUTATION_JOBS:-1}" "$@" \
  | tr '\r' '\n' | grep -v -E '^[⠋⠙⠹⠸⠼⠴⠦⠧⠇⠏]'
rc=${PIPESTATUS[0]}
set -e
elapsed=$(( $(date +%s) - start ))
[ "$rc" = 0 ] || { echo "[mutation] FAIL: mutmut run exited $rc" >&2; exit "$rc"; }

# Score: killed (a test failed, or the mutant timed out or crashed) over all mutants tested.
PATH="$VENV/bin:$PATH" "$MUTMUT" results --all true 2>/dev/null | "$VENV/bin/python" -c '
import collections, sys
elapsed = int(sys.argv[1])
status = collections.Counter()
survivors = []
for line in sys.stdin:
    name, _, verdict = line.strip().rpartition(": ")
    if not name:
        continue
    status[verdict] += 1
    if verdict in ("survived", "no tests"):
        survivors.append(f"{verdict:9s} {name}")
killed = status["killed"] + status["timeout"] + status["segfault"] + status["suspicious"]
tested = sum(v for k, v in status.items() if k not in ("not checked", "skipped"))
print("[mutation] " + ", ".join(f"{k} {v}" for k, v in sorted(status.items())))
for s in survivors:
    print("[mutation]   " + s)
score = 100.0 * killed / tested if tested else 0.0
print(f"[mutation] score: {killed}/{tested} killed = {score:.1f} % in {elapsed // 60} min {elapsed % 60} s")
' "$elapsed"
echo "[mutation] show one: $MUTMUT show <name>   (run from $ROOT)"
