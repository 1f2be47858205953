#!/usr/bin/env bash
# The project's tests, as CI runs them (each part's wall time is printed at the end):
#   1. lint and format check;
#   2. the default suite (native kernels when a C++ compiler is found), in two processes;
#   3. the pure-JAX path (GOFLOCK_NATIVE=0: what runs without a compiler and on a GPU): the
#      perception, planner, occupancy and simulation tests again (the native-fallback tests
#      set GOFLOCK_NATIVE in each process they start, so the default suite covers them);
#   4. the slow tests (-m slow).
# Extra arguments go to every pytest call (e.g. -x).
set -euo pipefail
cd "$(dirname "$0")/.."
times=()
part() {  # part NAME COMMAND...: run it, record its wall time
    local name=$1 start=$SECONDS
    shift
    echo "== $name"
    "$@"
    times+=("$name: $((SECONDS - start)) s")
}
part "lint" bash -c "ruff check . && ruff format --check ."
# The default suite in two processes: one long process accumulates compiled programs.
part "default suite (a-o)" python -m pytest -q "$@" tests/test_[a-o]*.py
part "default suite (p-z)" python -m pytest -q "$@" tests/test_[p-z]*.py
part "pure JAX (GOFLOCK_NATIVE=0)" env GOFLOCK_NATIVE=0 python -m pytest -q "$@" \
    tests/test_depth_perception.py tests/test_grid_astar.py \
    tests/test_occupancy.py tests/test_sim.py
part "slow" python -m pytest -q -m slow "$@"
printf '%s\n' "${times[@]}"
