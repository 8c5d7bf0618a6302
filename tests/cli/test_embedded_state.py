"""The embedded mode's Redis outlives a restart: every kind of key with its TTL round-trips through
the state file, and a job submitted before a restart is there after it."""

from __future__ import annotations

import json

import fakeredis

from cli.embedded_state import restore, save


def test_every_kind_of_key_and_its_ttl_round_trips(tmp_path):
    r = fakeredis.FakeStrictRedis()
    r.set("s", b"\x00\xffbytes", px=60_000)
    r.hset("h", mapping={"a": "1", "b": b"\x01"})
    r.rpush("l", "x", "y", "x")
    r.sadd("set", "p", "q")
    r.zadd("z", {"m": 1.5, "n": -2.0})
    first = r.xadd("events", {"type": "status", "data": "{}"})
    r.xadd("events", {"type": "progress", "data": '{"step": 1}'})
    path = tmp_path / ".embedded" / "redis.json"
    save(r, path)
    again = fakeredis.FakeStrictRedis(server=fakeredis.FakeServer())
    assert restore(again, path) == 6
    assert again.get("s") == b"\x00\xffbytes" and 0 < again.pttl("s") <= 60_000
    assert again.hgetall("h") == {b"a": b"1", b"b": b"\x01"}
    assert again.lrange("l", 0, -1) == [b"x", b"y", b"x"]
    assert again.smembers("set") == {b"p", b"q"}
    assert again.zrange("z", 0, -1, withscores=True) == [(b"n", -2.0), (b"m", 1.5)]
    assert [i for i, _ in again.xrange("events")] == [i for i, _ in r.xrange("events")]
    assert again.xrange("events")[0][0] == first  # the ids a client resumes from are the same
    assert again.ttl("h") == -1


def test_an_unreadable_state_file_is_set_aside_not_fatal(tmp_path):
    path = tmp_path / "redis.json"
    path.write_text(json.dumps({"version": 99, "keys": []}))
    assert restore(fakeredis.FakeStrictRedis(server=fakeredis.FakeServer()), path) == 0
    assert not path.exists() and (tmp_path / "redis.bad").exists()


def test_a_job_submitted_before_a_restart_is_there_after_it(tmp_path):
    from fastapi.testclient import TestClient

    from cli.serve import build
    from service.domain.settings import Settings

    settings = Settings(storage_url=f"file://{tmp_path / 'data'}", embedded_state_s=60)
    obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    app, threads, _ = build(settings, start_worker=False)
    with TestClient(app) as client:
        params = {"params": (None, json.dumps({"prompt": "kept", "steps": 2}))}
        job = client.post("/v1/jobs", files={**params, "file": ("t.obj", obj)}).json()
    threads.join()  # the shutdown's save
    assert (tmp_path / "data" / ".embedded" / "redis.json").is_file()
    app, threads, _ = build(settings, start_worker=False)
    try:
        with TestClient(app) as client:
            back = client.get(f"/v1/jobs/{job['id']}")
            assert back.status_code == 200 and back.json()["params"]["prompt"] == "kept"
            assert back.json()["status"] == "queued" and back.json()["input_name"] == "t.obj"
            assert [j["id"] for j in client.get("/v1/jobs").json()["items"]] == [job["id"]]
    finally:
        threads.join()
