"""The reliability suite: jobs over four worker processes (one preparing texture jobs, two running the
model: the two-queue layout) on a real redis-server, a worker SIGKILLed every few seconds in the middle
of a job (each kind of work in turn: a preparation, a texture job's model step, an images job) and
started again (``service/testing/reliability.py``; ``bench/bench_reliability.py`` runs the same code
at 200 jobs with random kills and prints the figures)."""

from __future__ import annotations

import pytest

from service.testing.reliability import run_reliability
from tests.integration.conftest import need_redis

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_jobs_over_two_queues_with_kills_mid_job_end_once_each_with_their_artifacts(tmp_path):
    need_redis()
    result = run_reliability(
        jobs=18,
        workers=2,
        prep_workers=1,
        kill_every=2.0,
        texture_every=3,
        kill_policy="running",
        workdir=tmp_path,
    )
    summary = result.as_dict()
    # every kind of work had its worker killed under it, at least once
    assert all(n >= 1 for n in result.mid_job_kills.values()), summary
    assert result.lost == 0 and result.terminal == 18, summary
    assert result.duplicates == 0, summary
    assert result.bad_handoffs == 0, summary  # each texture job prepared, and handed on, once
    assert result.failed == 0, summary  # a kill costs an attempt, never the job
    assert result.incomplete_artifacts == 0 and result.succeeded == 18, summary
    assert result.jobs_retried >= 1, summary  # the killed model steps ran again
