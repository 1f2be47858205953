#!/usr/bin/env bash
# The project's tests, as CI runs them:
#   1. lint and format check;
#   2. the default suite (native kernels when a C++ compiler is found), in two processes;
#   3. the pure-JAX path (GOFLOCK_NATIVE=0: what runs without a compiler and on a GPU): the
#      perception, planner, occupancy and simulation tests again (the native-fallback tests
#      set GOFLOCK_NATIVE in each process they start, so the default suite covers them);
#   4. the slow tests (-m slow), in two halves (test_imports.py's slow test, 80 s, runs in lane B:
#      lane A is the longer one).
# Parts 2-4 run in two lanes side by side: a test spends most of its time in XLA's compiler,
# which uses one core, so two pytest processes keep both cores of a 2-core machine busy (and
# one process per part keeps compiled programs from piling up in one long process). The lanes'
# logs and each part's wall time are printed at the end; the exit status is non-zero when any
# part fails; each part lists its ten slowest tests. Extra arguments go to every pytest call
# (e.g. -x).
set -uo pipefail
cd "$(dirname "$0")/.."
logs=$(mktemp -d)

part() {  # part NAME COMMAND...: run it and print its wall time; its status is the command's
    local name=$1 start=$SECONDS status=0
    shift
    echo "== $name"
    "$@" || status=$?
    echo "-- $name: $((SECONDS - start)) s (exit $status)"
    return "$status"
}

pure_jax() {  # part 3 on the given files
    part "pure JAX (GOFLOCK_NATIVE=0)" env GOFLOCK_NATIVE=0 python -m pytest -q --durations=10 "$@"
}

lane_a() {  # the first half of the test files, and a half of the pure-JAX pass
    local status=0
    part "default suite (a-o)" python -m pytest -q --durations=10 "$@" tests/test_[a-o]*.py || status=1
    pure_jax "$@" tests/test_depth_perception.py tests/test_grid_astar.py \
        tests/test_occupancy.py || status=1
    part "slow (a-h, j-o)" python -m pytest -q --durations=10 -m slow "$@" tests/test_[a-hj-o]*.py \
        || status=1
    return "$status"
}

lane_b() {  # the second half of the test files, and the other half of the pure-JAX pass
    local status=0
    part "default suite (p-z)" python -m pytest -q --durations=10 "$@" tests/test_[p-z]*.py || status=1
    pure_jax "$@" tests/test_sim.py || status=1
    part "slow (i, p-z)" python -m pytest -q --durations=10 -m slow "$@" tests/test_[ip-z]*.py \
        || status=1
    return "$status"
}

part "lint" bash -c "ruff check . && ruff format --check ." || exit 1
start=$SECONDS
lane_a "$@" > "$logs/a.log" 2>&1 &
pid_a=$!
lane_b "$@" > "$logs/b.log" 2>&1 &
pid_b=$!
status=0
wait "$pid_a" || status=1
wait "$pid_b" || status=1
cat "$logs/a.log" "$logs/b.log"
echo "== times"
grep -hE '^-- .*: [0-9]+ s \(exit [0-9]+\)$' "$logs/a.log" "$logs/b.log"
echo "-- both lanes: $((SECONDS - start)) s"
rm -rf "$logs"
exit "$status"
