"""openapi.yaml is the contract: schemathesis, run with every check against it and a live API on a real
redis-server, finds no 5xx, no request the spec allows that the server refuses, no request the spec
forbids that it accepts, and no response the spec does not describe, over at least 1,000 generated
cases with its stateful phase (the links from POST /v1/jobs to the job's operations)."""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys

import pytest

from service.domain.settings import hash_key
from service.testing.harness import ROOT, start_api

pytestmark = [pytest.mark.integration, pytest.mark.slow]

KEY = "contract-key"
# every check schemathesis has (the status, content type, schema and headers of each response, positive
# and negative data, missing headers, ignored auth, undeclared methods and Allow, use after delete,
# resources that links promise, response time), and tests/contract/hooks.py's spec_allowed_is_accepted:
# positive data acceptance with the spec's documented refusals (tests/contract/schemathesis.toml)
CHECKS = "all"


@pytest.fixture(scope="module")
def contract_api(redis_url, tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "MESHTEX_REDIS_URL": redis_url,
        "MESHTEX_STORAGE_URL": f"file://{data}",
        "MESHTEX_API_KEYS": f"contract={hash_key(KEY)}",
        # a webhook_url is refused where no secret signs the deliveries
        "MESHTEX_WEBHOOK_SECRET": "whsec_" + base64.b64encode(b"contract-webhook-secret-32-bytes").decode(),
        # the run submits hundreds of jobs; nothing runs them (no worker), so caps would answer 429
        "MESHTEX_MAX_ACTIVE_JOBS_PER_KEY": "1000000",
        "MESHTEX_RATE_LIMIT_PER_MINUTE": "1000000",
        "MESHTEX_SSE_MAX_S": "0.5",
        "MESHTEX_SSE_PING_S": "0.2",
    }
    log = tmp_path_factory.mktemp("logs") / "api.log"
    proc, base = start_api(env, log)
    yield base, log
    proc.stop()


def test_the_spec_is_the_contract(contract_api, tmp_path):
    base, log = contract_api
    report = tmp_path / "report.json"
    cmd = [
        *(sys.executable, "-m", "schemathesis.cli"),
        *("--config-file", str(ROOT / "tests/contract/schemathesis.toml")),
        "run",
        str(ROOT / "openapi.yaml"),
        *("--url", base),
        *("-H", f"Authorization: Bearer {KEY}"),
        *("--checks", CHECKS),
        *("--phases", "examples,coverage,fuzzing,stateful"),
        *("--max-examples", "100"),
        *("--seed", "3"),
        *("--workers", "1"),
        *("--report", "json", "--report-json-path", str(report)),
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "SCHEMATHESIS_HOOKS": "tests.contract.hooks"}
    run = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    summary = run.stdout[-6000:] + run.stderr[-2000:]
    assert run.returncode == 0, summary
    result = json.loads(report.read_text())
    cases = result["test_cases"]
    assert cases["generated"] >= 1000, cases
    assert cases["with_failures"] == 0 and not result["failures"] and not result["errors"], summary
    assert result["phases"]["stateful"]["status"] == "success", result["phases"]
    assert result["operations"]["tested"] == result["operations"]["total"], result["operations"]
    # the POST /v1/jobs cases reached the validation of real meshes, not only refusals
    posted = result["valid_rates"]["POST /v1/jobs"]["fuzzing"]
    assert posted["accepted"] >= 20, posted
    assert "Traceback" not in log.read_text()
