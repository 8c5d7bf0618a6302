"""The contract at full size: schemathesis with every check and its stateful phase at 100 examples per
operation (over 1,000 cases) against ``openapi.yaml`` and a live API on a real redis-server (the suite's
``tests/integration/test_contract.py`` runs the same code at 8 examples).

    .venv/bin/python bench/bench_contract.py [--max-examples 100] [--seed 3]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from _common import machine

from service.testing.contract import contract_env, run_contract
from service.testing.harness import redis_server, start_api


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--max-examples", type=int, default=100)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-contract-") as tmp, redis_server() as redis:
        work = Path(tmp)
        proc, base = start_api(contract_env(redis.url, f"file://{work / 'data'}"), work / "api.log")
        try:
            t0 = time.monotonic()
            run = run_contract(base, work, max_examples=args.max_examples, seed=args.seed)
            seconds = time.monotonic() - t0
        finally:
            proc.stop()
        report = run.report
        summary = {
            "benchmark": "contract",
            "machine": machine(),
            "max_examples": args.max_examples,
            "seed": args.seed,
            "returncode": run.returncode,
            "seconds": round(seconds, 1),
            "test_cases": report.get("test_cases"),
            "operations": report.get("operations"),
            "phases": {k: v.get("status") for k, v in (report.get("phases") or {}).items()},
            "failures": len(report.get("failures") or []),
            "errors": len(report.get("errors") or []),
            "traceback_in_api_log": "Traceback" in (work / "api.log").read_text(),
        }
        print(json.dumps(summary, indent=2))
        if run.returncode != 0:
            print(run.output, file=sys.stderr)
        return 0 if run.returncode == 0 and not summary["traceback_in_api_log"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
