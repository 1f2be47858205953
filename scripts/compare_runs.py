"""Compare every runs.csv under REF_DIR with the one at the same place under NEW_DIR, byte for
byte; prints one line per file (identical / different / missing) and exits 1 unless all are
identical.

    python scripts/compare_runs.py REF_DIR NEW_DIR

A difference is located by its first differing line (row and column of runs.csv)."""

from __future__ import annotations

import sys
from pathlib import Path


def first_difference(a: bytes, b: bytes) -> str:
    la, lb = a.decode().splitlines(), b.decode().splitlines()
    header = la[0].split(",") if la else []
    for i, (x, y) in enumerate(zip(la, lb, strict=False)):
        if x != y:
            pairs = zip(header, x.split(","), y.split(","), strict=False)
            cols = [h for h, u, v in pairs if u != v]
            return f"line {i + 1} differs in {cols}"
    return f"{len(la)} vs {len(lb)} lines"


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    ref, new = Path(argv[0]), Path(argv[1])
    files = sorted(ref.rglob("runs.csv"))
    if not files:
        print(f"no runs.csv under {ref}", file=sys.stderr)
        return 2
    same = 0
    for f in files:
        rel = f.relative_to(ref)
        other = new / rel
        if not other.exists():
            print(f"missing    {rel}")
            continue
        a, b = f.read_bytes(), other.read_bytes()
        if a == b:
            same += 1
            rows = len(a.splitlines()) - 1
            print(f"identical  {rel} ({rows} rows)")
        else:
            print(f"different  {rel}: {first_difference(a, b)}")
    print(f"{same} of {len(files)} runs.csv identical")
    return 0 if same == len(files) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
