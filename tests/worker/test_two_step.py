"""A texture job in two steps (MESHTEX_PREP_QUEUE_NAME): a preparation worker loads, validates and
unwraps, stores the result and hands the job to the model queue, where a model worker takes it as is."""

from __future__ import annotations

import fakeredis
import pytest

from service.domain.queue import enqueue_or_fail, reap_lost_jobs, rq_queue
from service.domain.settings import Settings
from service.domain.store import JobStore, now
from service.testing.harness import wait_until
from service.testing.stack import FAST, auth, make_stack
from tests.service.helpers import post, wait_for, wait_gone
from worker import tasks

PREP = "meshtex-prep"
PARAMS = {"prompt": "a ring", **FAST, "uv": "unwrap", "views": 2, "steps": 2, "invert": False}


@pytest.fixture
def farm(tmp_path):
    s = make_stack(tmp_path, prep_queue_name=PREP)
    yield s
    s.close()


def _events(client, job_id: str) -> list[tuple[str, dict]]:
    from tests.sse import parse_sse

    with client.stream("GET", f"/v1/jobs/{job_id}/events", headers=auth("alice")) as resp:
        return [(e["event"], e["data"]) for e in parse_sse(resp.iter_lines())]


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_a_texture_job_is_prepared_on_one_worker_and_textured_on_another(farm, glb, monkeypatch):
    from engine.io.obj import DecodedImages

    decoded, decode = [], DecodedImages.decode
    monkeypatch.setattr(
        DecodedImages, "decode", lambda self, *a, **k: (decoded.append(1), decode(self, *a, **k))[1]
    )
    farm.start_worker(queues=(PREP,), name="prep-1", wait=False)
    farm.start_worker(queues=("meshtex",), name="gpu-1")
    store = farm.app.state.store
    job = post(farm.client, glb, PARAMS).json()
    assert job["step"] == "prep"
    done = wait_for(farm.client, job["id"])
    assert done["status"] == "succeeded", done
    assert done["step"] == "gpu" and done["prep_attempts"] == 1 and done["attempts"] == 1
    assert len(decoded) == 1  # its base colour image was decoded once, by the model step
    prepared = done["metrics"]["prepared"]
    assert prepared["by"] == "prep-1" and prepared["reused"] is True and prepared["seconds"] > 0
    rec = store.get(job["id"])
    assert rec["prep_worker"] == "prep-1" and rec["worker"] == "gpu-1" and rec["queue"] == "meshtex"
    # one handoff, a running step on each worker
    events = _events(farm.client, job["id"])
    statuses = [d for e, d in events if e == "status"]
    assert [(d["status"], d.get("step")) for d in statuses] == [
        ("queued", "prep"),
        ("running", "prep"),
        ("queued", "gpu"),
        ("running", "gpu"),
    ]
    assert statuses[1]["worker"] == "prep-1" and statuses[3]["worker"] == "gpu-1"
    assert statuses[2]["prepared_by"] == "prep-1"
    # the uv stage ran on the preparation worker only; the progress never went back
    fractions = [d["fraction"] for e, d in events if e == "progress"]
    assert fractions == sorted(fractions) and fractions[-1] > 0.9
    # the prepared file went with the job's end (just after the record's); the outputs stay
    storage = farm.app.state.storage
    wait_gone(lambda: storage.exists(tasks.prepared_key(job["id"])))
    assert storage.exists(f"jobs/{job['id']}/out/model.glb")
    # the preparation worker offers no model and loaded none
    workers = {w["name"]: w for w in store.live_workers()}
    assert workers["prep-1"]["role"] == "prep" and not any(workers["prep-1"]["models"].values())
    assert workers["gpu-1"]["model_loaded"] and workers["gpu-1"]["models"]["tiny"]
    assert farm.client.get("/readyz").status_code == 200


def test_a_job_stays_prepared_until_a_model_worker_takes_it_and_is_not_prepared_again(farm, glb):
    farm.start_worker(queues=(PREP,), name="prep-1", wait=False)
    store, storage = farm.app.state.store, farm.app.state.storage
    job = post(farm.client, glb, PARAMS).json()
    wait_until(lambda: rq_queue(farm.app.state.redis, "meshtex").count == 1, 60, "the job on the model queue")
    rec = store.get(job["id"])
    assert rec["status"] == "queued" and rec["queue"] == "meshtex" and rec["attempts"] == 0
    assert rec["step"] == "gpu"
    assert storage.exists(tasks.prepared_key(job["id"]))
    queued = farm.client.get(f"/v1/jobs/{job['id']}", headers=auth("alice")).json()
    assert queued["queue_position"] == 0 and queued["step"] == "gpu"
    # no model worker yet: /readyz says so
    assert farm.client.get("/readyz").status_code == 503
    farm.start_worker(queues=("meshtex",), name="gpu-1")
    done = wait_for(farm.client, job["id"])
    assert done["status"] == "succeeded" and done["metrics"]["prepared"]["reused"] is True
    events = _events(farm.client, job["id"])
    assert sum(1 for e, d in events if e == "stage" and d["stage"] == "uv") == 1


def test_a_cancel_between_the_steps_removes_the_queue_entry_and_the_prepared_file(farm, glb):
    farm.start_worker(queues=(PREP,), name="prep-1", wait=False)
    store, storage = farm.app.state.store, farm.app.state.storage
    job = post(farm.client, glb, PARAMS).json()
    # the handoff's transition, then its queue entry
    wait_until(lambda: rq_queue(farm.app.state.redis, "meshtex").count == 1, 60, "the job on the model queue")
    assert (store.get(job["id"]) or {}).get("step") == "gpu"
    resp = farm.client.post(f"/v1/jobs/{job['id']}/cancel", headers=auth("alice"))
    assert resp.json()["status"] == "canceled"
    assert rq_queue(farm.app.state.redis, "meshtex").count == 0
    assert not storage.exists(tasks.prepared_key(job["id"]))


def test_images_jobs_skip_the_preparation_queue(farm):
    resp = post(farm.client, None, {"prompts": ["a cat"], "model": "tiny", "steps": 1}, kind="images")
    assert resp.status_code == 202, resp.text
    rec = farm.app.state.store.get(resp.json()["id"])
    assert rec["queue"] == "meshtex" and not rec.get("step")
    assert rq_queue(farm.app.state.redis, PREP).count == 0


def test_a_stale_queue_entry_is_skipped_and_the_reaper_requeues_a_step_where_it_waits(monkeypatch):
    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    job_id = "5b0f1c3e-0000-4000-8000-0000000000aa"
    store.create(
        {"id": job_id, "owner": "o", "kind": "texture", "status": "queued", "created_at": now(), "params": {}}
    )
    assert enqueue_or_fail(store, PREP, job_id)
    rid = store.get(job_id)["rq_id"]
    # a claim by another RQ entry of the same job (one the reaper or the handoff replaced) does nothing
    assert not store.transition(job_id, ["queued"], "running", guard=("rq_id", "old-entry"), worker="w")
    assert store.transition(job_id, ["queued"], "running", guard=("rq_id", rid), worker="w", attempts=1)
    # the worker died in the preparation step: back on the preparation queue
    assert reap_lost_jobs(store, "meshtex", max_attempts=3, stale_s=0.0) == [job_id]
    assert rq_queue(r, PREP).count == 2 and rq_queue(r, "meshtex").count == 0
    # after the handoff the model step waits (and is requeued) on the model queue
    store.transition(job_id, ["queued"], "running", worker="w", attempts=2)
    store.update(job_id, step="gpu", queue="meshtex")
    assert reap_lost_jobs(store, "meshtex", max_attempts=3, stale_s=0.0) == [job_id]
    assert rq_queue(r, "meshtex").count == 1 and store.get(job_id)["queue"] == "meshtex"


def test_worker_queue_options():
    from cli.main import worker_queues
    from worker.runner import default_queues

    plain = Settings()
    assert worker_queues(plain, None) is None and default_queues(plain) == ("meshtex",)
    with pytest.raises(ValueError, match="MESHTEX_PREP_QUEUE_NAME"):
        worker_queues(plain, "prep")
    farm = Settings(prep_queue_name=PREP)
    assert worker_queues(farm, "prep") == (PREP,)
    assert worker_queues(farm, "gpu,prep") == ("meshtex", PREP)
    with pytest.raises(ValueError, match="gpu, prep or gpu,prep"):
        worker_queues(farm, "cpu")
    assert default_queues(farm) == ("meshtex",)
    with pytest.raises(ValueError, match="must differ"):
        Settings(prep_queue_name="meshtex")
    assert default_queues(Settings(prep_queue_name=PREP, gpu_prepares_when_idle=True)) == ("meshtex", PREP)


def test_embedded_serve_runs_a_preparation_and_a_model_thread(tmp_path):
    from cli.serve import build

    settings = Settings(storage_url=f"file://{tmp_path / 'data'}", worker_heartbeat_s=0.2)
    app, threads, stop = build(settings, device="cpu")
    try:
        assert app.state.settings.prep_queue_name == "meshtex-prep"
        assert [t.name for t in threads.threads] == ["meshtex-prep", "meshtex-worker"]
        wait_until(lambda: len(app.state.store.live_workers()) == 2, 60, "both threads live")
        roles = sorted(w["role"] for w in app.state.store.live_workers())
        assert roles == ["gpu", "prep"]
    finally:
        stop.set()
        threads.join(timeout=60)
    assert not threads.is_alive()
