"""Service fixtures: the app over fakeredis, optionally with a real worker thread running ``tiny``
(``service/testing/stack.py``)."""

from __future__ import annotations

import pytest

from service.testing.stack import make_stack


@pytest.fixture
def stack(tmp_path):
    s = make_stack(tmp_path)
    yield s
    s.close()


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """One stack with a worker thread for the module (loading the model once)."""
    s = make_stack(tmp_path_factory.mktemp("live"))
    s.start_worker()
    yield s
    s.close()
