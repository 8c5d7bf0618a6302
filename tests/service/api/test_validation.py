"""The full parse of an upload runs in a child process with limits (service/api/validation.py): a
reader that crashes, or a file past the memory, CPU or time limits, is refused with a code, the API
process keeps serving and barely grows, and concurrent parses are bounded in all and per key."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from service.testing.stack import FAST, auth, make_stack
from tests.service.helpers import post

FAULTY = "tests.service.api.faults:faulty_load_mesh"


def obj(fault: str = "", n: int = 4) -> bytes:
    """An n x n grid of quads as triangles, with an optional ``#FAULT:`` comment first."""
    lines = [f"#FAULT:{fault}"] if fault else []
    lines += [f"v {i % (n + 1)} {i // (n + 1)} 0" for i in range((n + 1) ** 2)]
    for y in range(n):
        for x in range(n):
            a = y * (n + 1) + x + 1
            lines += [f"f {a} {a + 1} {a + n + 2}", f"f {a} {a + n + 2} {a + n + 1}"]
    return ("\n".join(lines) + "\n").encode()


def _rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


@pytest.fixture
def faulty(tmp_path):
    s = make_stack(tmp_path, validation_memory="256MiB", validation_cpu_s=2, validation_timeout_s=4)
    s.app.state.parser.target = FAULTY
    yield s
    s.close()


def _post(stack, data: bytes, who: str = "alice"):
    return post(stack.client, data, {"prompt": "x", **FAST}, who=who, name="mesh.obj")


def test_a_reader_that_segfaults_is_a_refusal_and_the_api_keeps_serving(faulty):
    _post(faulty, obj())  # the first parse warms the fork server
    before, start = _rss(), time.perf_counter()
    resp = _post(faulty, obj("segfault"))
    took = time.perf_counter() - start
    assert resp.status_code == 422 and resp.json()["code"] == "parse_error", resp.text
    assert resp.headers["content-type"].startswith("application/problem+json")
    assert took < 3.0 and _rss() - before < 50 * 2**20, (took, _rss() - before)  # room for a loaded runner
    assert faulty.client.get("/v1/jobs", headers=auth("alice")).status_code == 200
    assert _post(faulty, obj()).status_code == 202  # and the next upload is read as ever


def test_an_unexpected_reader_error_is_a_parse_error(faulty):
    resp = _post(faulty, obj("raise"))
    assert resp.status_code == 422 and resp.json()["code"] == "parse_error"
    assert "RuntimeError" not in resp.text  # the reader's own words go to the log, not to the caller


def test_a_parse_past_the_memory_limit_is_413_naming_the_setting(faulty):
    start = time.perf_counter()
    resp = _post(faulty, obj("hog"))
    assert resp.status_code == 413, resp.text
    body = resp.json()
    assert body["code"] == "file_too_large" and "MESHTEX_VALIDATION_MEMORY" in body["detail"]
    assert time.perf_counter() - start < 10.0  # the hog stops at the limit, long before the wall


def test_a_parse_past_the_cpu_limit_is_refused(tmp_path):
    # a wall limit far off: only the CPU limit can end the spin (however busy the machine is)
    stack = make_stack(tmp_path, validation_cpu_s=1, validation_timeout_s=120)
    stack.app.state.parser.target = FAULTY
    try:
        start = time.perf_counter()
        resp = _post(stack, obj("spin"))
        assert resp.status_code == 422 and resp.json()["code"] == "parse_timeout", resp.text
        assert time.perf_counter() - start < 60
    finally:
        stack.close()


def test_a_parse_past_the_wall_clock_limit_is_refused(faulty):
    start = time.perf_counter()
    resp = _post(faulty, obj("sleep 30"))
    assert resp.status_code == 422 and resp.json()["code"] == "parse_timeout"
    assert "MESHTEX_VALIDATION_TIMEOUT_S" in resp.json()["detail"]
    assert time.perf_counter() - start < 20  # the 4 s wall limit cut the 30 s sleep


def test_what_a_killed_reader_unpacked_is_removed_by_its_parent(faulty):
    import tempfile

    resp = _post(faulty, obj("unpack"))
    assert resp.status_code == 422 and resp.json()["code"] == "parse_timeout"
    assert list(Path(tempfile.gettempdir()).glob("meshtex-bundle-p*-faulty-unpack")) == []


def test_a_real_mesh_past_a_low_memory_limit_is_refused(tmp_path):
    stack = make_stack(tmp_path, validation_memory="64MiB")
    try:
        small = _post(stack, obj(n=4))
        assert small.status_code == 202, small.text
        big = _post(stack, obj(n=400))  # 320k faces: the readers take more than 64 MiB
        assert big.status_code == 413 and big.json()["code"] == "file_too_large", big.text
    finally:
        stack.close()


def _concurrently(stack, requests: list[tuple[bytes, str]]) -> list:
    out: list = [None] * len(requests)

    def one(i: int, data: bytes, who: str) -> None:
        out[i] = _post(stack, data, who)

    threads = [threading.Thread(target=one, args=(i, *r)) for i, r in enumerate(requests)]
    for i, t in enumerate(threads):
        t.start()
        time.sleep(0.8 if i == 0 else 0)  # the first upload is being read when the others arrive
    for t in threads:
        t.join(30)
    return out


def test_a_key_reads_at_most_its_share_of_uploads_at_once(tmp_path):
    stack = make_stack(tmp_path, max_validations=4, max_validations_per_key=1)
    stack.app.state.parser.target = FAULTY
    try:
        slow = obj("sleep 4")  # both of alice's reads overlap, whichever arrives first
        first, again, other = _concurrently(stack, [(slow, "alice"), (slow, "alice"), (obj(), "bob")])
        assert other.status_code == 202, other.text
        refused = [r for r in (first, again) if r.status_code != 202]
        assert len(refused) == 1 and refused[0].status_code == 429, (first.text, again.text)
        assert refused[0].json()["code"] == "too_many_validations"
        assert int(refused[0].headers["Retry-After"]) > 0
        assert _post(stack, obj()).status_code == 202  # the slot is free again
    finally:
        stack.close()


def test_a_busy_process_answers_503_with_retry_after(tmp_path):
    stack = make_stack(tmp_path, max_validations=1, max_validations_per_key=1)
    stack.app.state.parser.target = FAULTY
    try:
        slow = obj("sleep 4")
        answers = _concurrently(stack, [(slow, "alice"), (slow, "bob")])
        assert sorted(r.status_code for r in answers) == [202, 503], [r.text for r in answers]
        busy = next(r for r in answers if r.status_code == 503)
        assert busy.json()["code"] == "validation_busy" and int(busy.headers["Retry-After"]) > 0
    finally:
        stack.close()
