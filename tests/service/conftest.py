"""Service fixtures: the app over fakeredis with a real worker thread running ``tiny``
(``service/testing/stack.py``; the bare ``stack`` is in tests/conftest.py)."""

from __future__ import annotations

import pytest

from service.testing.stack import make_stack


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """One stack with a worker thread for the module (loading the model once)."""
    s = make_stack(tmp_path_factory.mktemp("live"))
    s.start_worker()
    yield s
    s.close()
