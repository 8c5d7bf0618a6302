"""The reliability run: N jobs over W worker processes on a real redis-server, one worker SIGKILLed
every few seconds and restarted; every job must end in a terminal state, none twice, and every
succeeded job's artifacts must be complete (the code is ``service/testing/reliability.py``; the
integration test runs it at 18 jobs with kills aimed at running jobs, this at 200 with random kills).

    .venv/bin/python bench/bench_reliability.py --jobs 200 --workers 3 --prep-workers 1 --kill-every 5
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from _common import machine  # noqa: E402

from service.testing.reliability import run_reliability  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs", type=int, default=200)
    ap.add_argument("--workers", type=int, default=3, help="model workers")
    ap.add_argument("--prep-workers", type=int, default=1, help="preparation workers (0: one queue)")
    ap.add_argument("--kill-policy", choices=("random", "running"), default="random")
    ap.add_argument("--kill-every", type=float, default=5.0)
    ap.add_argument("--texture-every", type=int, default=10, help="every n-th job textures a mesh")
    ap.add_argument("--timeout", type=float, default=3600)
    args = ap.parse_args()
    result = run_reliability(
        jobs=args.jobs,
        workers=args.workers,
        prep_workers=args.prep_workers,
        kill_policy=args.kill_policy,
        kill_every=args.kill_every,
        texture_every=args.texture_every,
        timeout=args.timeout,
        log=lambda m: print(m, file=sys.stderr),
    )
    print(json.dumps({"machine": machine(), **result.as_dict()}, indent=2))
    print("PASS" if result.ok else "FAIL")
    return 0 if result.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
