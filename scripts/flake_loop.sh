#!/usr/bin/env bash
# The hardware tests (drivers against the fake SDKs) N times in a row with two CPU-bound processes beside them,
# to show that none of them depends on how the scheduler treats it (issue 15, item 9). Prints one line per run
# (pass/fail, seconds, load) and "passed K of N"; exits 1 if any run failed. The logs of failed runs are kept.
#
#   scripts/flake_loop.sh [N=20]     PYTHON=... the interpreter; HOGS=2 how many hogs; NICE=10 the niceness of
#                                    the tests and of the hogs (the same: the hogs compete with the tests as
#                                    equals, and do not starve the other work on a shared machine)
#
# The hogs are started with `timeout` (a bound on their life even if this script is killed with SIGKILL) and
# killed by their process ids when the script exits, however it exits.
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
runs="${1:-20}"
python="${PYTHON:-$root/.venv/bin/python}"
hogs="${HOGS:-2}"
niceness="${NICE:-10}"
logs="$(mktemp -d "${TMPDIR:-/tmp}/fp3-flake.XXXXXX")"
tests=(
  tests/test_zed.py
  tests/test_franka.py
  tests/test_franka_check_hardware.py
  tests/test_teleop_oculus.py
  tests/test_safety.py
  tests/test_kinematics.py
  tests/test_rate.py
  tests/test_calibration_real.py
  "tests/test_collect_plan.py::test_collect_cli_with_the_quest_quits_cleanly_at_the_first_prompt"
)

hog_pids=()
cleanup() {
  for pid in "${hog_pids[@]}"; do
    kill "$pid" 2>/dev/null
  done
  wait "${hog_pids[@]}" 2>/dev/null
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# At most 4 min a run (a run takes 0.5 to 2 min under this load), so the hogs die on their own even if the trap
# never runs.
hog_life_s=$((runs * 240 + 60))
for _ in $(seq 1 "$hogs"); do
  timeout "$hog_life_s" nice -n "$niceness" "$python" -c 'while 1: pass' &
  hog_pids+=("$!")
done
echo "[flake] $runs runs at nice $niceness, $hogs CPU-bound hogs (pids ${hog_pids[*]:-none}, at most ${hog_life_s} s), logs in $logs"
echo "[flake] $(nproc) CPUs; $(uptime)"

passed=0
for i in $(seq 1 "$runs"); do
  t0=$(date +%s)
  if MUJOCO_GL="${MUJOCO_GL:-egl}" nice -n "$niceness" "$python" -m pytest -q -p no:cacheprovider -W ignore::FutureWarning \
    "${tests[@]}" >"$logs/run-$i.log" 2>&1; then
    passed=$((passed + 1))
    result=pass
  else
    result="FAIL (log $logs/run-$i.log)"
  fi
  summary=$(grep -E '(passed|failed|error)' "$logs/run-$i.log" | tail -1)
  [ "$result" = pass ] && rm -f "$logs/run-$i.log"
  echo "[flake] run $i/$runs: $result in $(($(date +%s) - t0)) s; load $(cut -d' ' -f1-3 /proc/loadavg) $summary"
done
echo "[flake] passed $passed of $runs; $(uptime)"
[ "$passed" -eq "$runs" ]
