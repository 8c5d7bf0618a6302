"""The suite's figures from a pytest log run with ``--durations=0``: the slowest tests and each test
file's total (setup, call and teardown), as the Markdown tables of docs/testing.md.

    bash scripts/test.sh --durations=0 2>&1 | tee suite.log
    .venv/bin/python bench/suite_durations.py suite.log [--top 30]
"""

from __future__ import annotations

import argparse
import collections
import re
from pathlib import Path

LINE = re.compile(r"^\s*([0-9.]+)s (setup|call|teardown)\s+(\S+)$")


def parse(text: str) -> list[tuple[float, str, str]]:
    """[(seconds, phase, node id)] from the durations section."""
    return [(float(m[1]), m[2], m[3]) for m in map(LINE.match, text.splitlines()) if m]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--top", type=int, default=30)
    args = ap.parse_args()
    rows = parse(args.log.read_text(errors="replace"))
    per_test: dict[str, float] = collections.defaultdict(float)
    per_file: dict[str, float] = collections.defaultdict(float)
    for seconds, _, node in rows:
        per_test[node] += seconds
        per_file[node.split("::")[0]] += seconds
    print("| # | test | s (setup + call + teardown) |\n|---|---|---|")
    for i, (node, s) in enumerate(sorted(per_test.items(), key=lambda kv: -kv[1])[: args.top], 1):
        print(f"| {i} | `{node.split('/')[-1]}` | {s:.1f} |")
    print("\n| file | tests | s |\n|---|---|---|")
    counts = collections.Counter(node.split("::")[0] for node in per_test)
    for path, s in sorted(per_file.items(), key=lambda kv: -kv[1]):
        print(f"| `{path}` | {counts[path]} | {s:.1f} |")
    print(f"\nsum of all test times: {sum(per_file.values()):.0f} s over {len(per_test)} tests")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
