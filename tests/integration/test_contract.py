"""openapi.yaml is the contract: schemathesis, run with every check and its stateful phase against it
and a live API on a real redis-server, finds no 5xx, no request the spec allows that the server refuses,
no request the spec forbids that it accepts, and no response the spec does not describe, over every
operation (``service/testing/contract``). The suite draws 8 examples per operation; the 1,000-case run
is ``bench/bench_contract.py`` (docs/benchmarks.md)."""

from __future__ import annotations

import pytest

from service.testing.contract import contract_env, run_contract
from service.testing.harness import start_api

pytestmark = [pytest.mark.integration, pytest.mark.slow]
EXAMPLES = 8


@pytest.fixture(scope="module")
def contract_api(redis_url, tmp_path_factory):
    env = contract_env(redis_url, f"file://{tmp_path_factory.mktemp('data')}")
    log = tmp_path_factory.mktemp("logs") / "api.log"
    proc, base = start_api(env, log)
    yield base, log
    proc.stop()


def test_the_spec_is_the_contract(contract_api, tmp_path):
    base, log = contract_api
    run = run_contract(base, tmp_path, max_examples=EXAMPLES, timeout=900)
    assert run.returncode == 0, run.output
    result = run.report
    cases = result["test_cases"]
    assert cases["with_failures"] == 0 and not result["failures"] and not result["errors"], run.output
    assert result["phases"]["stateful"]["status"] == "success", result["phases"]
    assert result["operations"]["tested"] == result["operations"]["total"], result["operations"]
    # the POST /v1/jobs cases reached the validation of real meshes, not only refusals
    posted = result["valid_rates"]["POST /v1/jobs"]["fuzzing"]
    assert posted["accepted"] >= 2, posted
    assert "Traceback" not in log.read_text()
