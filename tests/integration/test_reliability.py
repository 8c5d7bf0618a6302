"""The reliability suite: 200 jobs over 4 worker processes (one preparing texture jobs, three running
the model: the two-queue layout) on a real redis-server, one worker SIGKILLed every few seconds and
started again (``tests/integration/reliability.py``; the benchmark
``bench/bench_reliability.py`` runs the same code and prints the figures)."""

from __future__ import annotations

import os
import shutil

import pytest

from tests.integration.reliability import run_reliability

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_200_jobs_over_two_queues_with_kills_end_once_each_with_their_artifacts(tmp_path):
    if shutil.which("redis-server") is None:
        if os.environ.get("CI"):
            pytest.fail("redis-server is not installed (scripts/bootstrap.sh --dev installs it)")
        pytest.skip("redis-server is not installed")
    result = run_reliability(
        jobs=200, workers=3, prep_workers=1, kill_every=5.0, texture_every=10, workdir=tmp_path
    )
    summary = result.as_dict()
    assert result.kills >= 10, summary  # the kills really happened, and often
    assert result.lost == 0 and result.terminal == 200, summary
    assert result.duplicates == 0, summary
    assert result.bad_handoffs == 0, summary  # each texture job prepared, and handed on, once
    assert result.failed == 0, summary  # a kill costs an attempt, never the job
    assert result.incomplete_artifacts == 0 and result.succeeded == 200, summary
    assert result.jobs_retried >= 1, summary  # some kill landed on a running job, which ran again
