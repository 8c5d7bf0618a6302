"""Event streams: the per-key and total caps, checked before any header; a slot is freed when its
stream ends."""

from __future__ import annotations

from service.testing.stack import FAST, auth, make_stack
from tests.service.helpers import OBJ, assert_problem, post


def test_event_streams_are_capped_per_key_and_a_closed_stream_frees_its_slot(tmp_path):
    stack = make_stack(tmp_path, max_event_streams_per_key=1, max_event_streams=2)
    try:
        job = post(stack.client, OBJ, {"prompt": "x", **FAST}, name="m.obj").json()
        url = f"/v1/jobs/{job['id']}/events"
        with stack.client.stream("GET", url, headers=auth("alice")) as first:
            assert first.status_code == 200
            second = stack.client.get(url, headers=auth("alice"))
            assert_problem(second, 503, "too_many_streams")
            assert stack.client.get(url, headers=auth("bob")).status_code == 404  # not his: no slot taken
            stack.client.post(f"/v1/jobs/{job['id']}/cancel", headers=auth("alice"))
            body = "".join(first.iter_text())  # the terminal event ends the stream
        assert "event: terminal" in body
        slots = stack.app.state.streams
        assert slots.open == 0 and slots.by_key == {}
        again = stack.client.get(url, headers=auth("alice"))
        assert again.status_code == 200 and "event: terminal" in again.text
    finally:
        stack.close()


def test_concurrent_opens_cannot_all_pass_the_check():
    from service.api.slots import Slots as StreamSlots

    slots = StreamSlots(total=3, per_key=2)
    got = [slots.acquire("alice") for _ in range(5)]
    assert sum(g is not None for g in got) == 2 and slots.acquire("bob") is not None
    assert slots.acquire("carol") is None  # the total is reached
    for release in filter(None, got):
        release()
        release()  # twice is harmless
    assert slots.open == 1 and slots.by_key == {"bob": 1}
