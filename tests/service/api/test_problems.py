"""Redis error replies that mean "not now" (out of memory under noeviction, a read-only replica during a
failover) are a 503 with Retry-After, like a Redis that is down; other error replies stay a 500."""

from __future__ import annotations

import pytest
from redis.exceptions import OutOfMemoryError, ReadOnlyError, ResponseError

from service.api.problems import install_redis_refusals, redis_transient
from service.testing.stack import FAST, auth, make_stack
from tests.service.helpers import assert_problem, post

WRITES = {"INCR", "HSET", "EVALSHA", "EVAL", "RPUSH", "SET", "XADD", "SADD", "ZADD", "MULTI", "EXEC"}


@pytest.fixture
def refusing(tmp_path, monkeypatch):
    """A stack whose Redis refuses writes with the error that ``refusing.error`` holds."""
    stack = make_stack(tmp_path)
    install_redis_refusals(stack.app)  # what create_app registers
    stack.app.middleware_stack = None  # the handlers are read when the stack is built: build it again
    state = {"error": None}
    r = stack.app.state.redis
    inner = r.execute_command

    def execute(*args, **kwargs):
        if state["error"] is not None and str(args[0]).upper() in WRITES:
            raise state["error"]
        return inner(*args, **kwargs)

    monkeypatch.setattr(r, "execute_command", execute)
    stack.refuse = state
    yield stack
    stack.close()


@pytest.mark.parametrize(
    "error",
    [
        OutOfMemoryError("command not allowed when used memory > 'maxmemory'."),
        ReadOnlyError("You can't write against a read only replica."),
        ResponseError("MISCONF Redis is configured to save RDB snapshots, but it is unable to persist"),
    ],
    ids=["oom", "readonly", "misconf"],
)
def test_a_redis_that_refuses_writes_is_a_503_with_retry_after(refusing, glb, error):
    refusing.refuse["error"] = error
    resp = post(refusing.client, glb, {"prompt": "x", **FAST})
    body = assert_problem(resp, 503, "redis_unavailable")
    assert resp.headers["retry-after"] == "5" and "maxmemory" not in body["detail"]
    refusing.refuse["error"] = None
    assert post(refusing.client, glb, {"prompt": "x", **FAST}).status_code == 202
    assert refusing.client.get("/v1/jobs", headers=auth("alice")).status_code == 200


def test_other_error_replies_stay_internal_errors(refusing, glb):
    refusing.refuse["error"] = ResponseError(
        "WRONGTYPE Operation against a key holding the wrong kind of value"
    )
    resp = post(refusing.client, glb, {"prompt": "x", **FAST})
    assert_problem(resp, 500, "internal_error")


def test_which_replies_are_transient():
    assert redis_transient(OutOfMemoryError("command not allowed"))
    assert redis_transient(ReadOnlyError("You can't write against a read only replica."))
    assert redis_transient(ResponseError("LOADING Redis is loading the dataset in memory"))
    assert not redis_transient(ResponseError("ERR unknown command"))
