"""The CLI's fixtures: the app over fakeredis for ``meshtex submit`` to post to
(``service/testing/stack.py``)."""

from __future__ import annotations

import pytest

from service.testing.stack import make_stack


@pytest.fixture
def stack(tmp_path):
    s = make_stack(tmp_path)
    yield s
    s.close()
