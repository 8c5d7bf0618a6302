"""The contract run: schemathesis, with every check and its stateful phase, against ``openapi.yaml`` and a
live API on a real redis-server (no worker: jobs stay queued). The suite runs it at a few examples per
operation (``tests/integration/test_contract.py``); ``bench/bench_contract.py`` at 100 (over 1,000
cases)."""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from service.domain.settings import hash_key
from service.testing.harness import ROOT, service_env

HERE = Path(__file__).resolve().parent
KEY = "contract-key"
# every check schemathesis has (the status, content type, schema and headers of each response, positive
# and negative data, missing headers, ignored auth, undeclared methods and Allow, use after delete,
# resources that links promise, response time), and hooks.py's spec_allowed_is_accepted: positive data
# acceptance with the spec's documented refusals (schemathesis.toml)
CHECKS = "all"


def contract_env(redis_url: str, storage_url: str) -> dict[str, str]:
    """The API's environment for the run: one key, a webhook secret, caps high enough for it."""
    return service_env(
        redis_url,
        storage_url,
        MESHTEX_API_KEYS=f"contract={hash_key(KEY)}",
        # a webhook_url is refused where no secret signs the deliveries
        MESHTEX_WEBHOOK_SECRET="whsec_" + base64.b64encode(b"contract-webhook-secret-32-bytes").decode(),
        # the run submits hundreds of jobs; nothing runs them (no worker), so caps would answer 429
        MESHTEX_MAX_ACTIVE_JOBS_PER_KEY="1000000",
        MESHTEX_RATE_LIMIT_PER_MINUTE="1000000",
        MESHTEX_SSE_MAX_S="0.5",
        MESHTEX_SSE_PING_S="0.2",
    )


@dataclass(frozen=True)
class ContractResult:
    returncode: int
    report: dict  # schemathesis's JSON report
    output: str  # the tail of its output

    @property
    def generated(self) -> int:
        return int(self.report.get("test_cases", {}).get("generated", 0))


def run_contract(
    base: str, workdir: Path, *, max_examples: int, seed: int = 3, timeout: float = 1800
) -> ContractResult:
    """Run the schemathesis CLI against ``base`` with every phase and check."""
    report = workdir / "report.json"
    cmd = [
        *(sys.executable, "-m", "schemathesis.cli"),
        *("--config-file", str(HERE / "schemathesis.toml")),
        "run",
        str(ROOT / "openapi.yaml"),
        *("--url", base),
        *("-H", f"Authorization: Bearer {KEY}"),
        *("--checks", CHECKS),
        *("--phases", "examples,coverage,fuzzing,stateful"),
        *("--max-examples", str(max_examples)),
        *("--seed", str(seed)),
        *("--workers", "1"),
        *("--report", "json", "--report-json-path", str(report)),
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "SCHEMATHESIS_HOOKS": "service.testing.contract.hooks"}
    run = subprocess.run(cmd, cwd=workdir, env=env, capture_output=True, text=True, timeout=timeout)
    data = json.loads(report.read_text()) if report.exists() else {}
    return ContractResult(run.returncode, data, run.stdout[-6000:] + run.stderr[-2000:])
