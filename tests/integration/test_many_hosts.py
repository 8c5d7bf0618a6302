"""Many hosts, shaped as a farm: the API, one preparation worker and two "GPU" workers (CPU, ``tiny``) as
separate processes, each in its own working directory and with its own temporary directory, sharing
nothing but a redis-server and an S3 server. Texture jobs prepare on the preparation host and go on to
either GPU host. The preparation worker is killed with SIGKILL while it unwraps (a second one takes
over), then a GPU worker in the middle of its diffusion; every job finishes, none is prepared twice.
The kills land at known points: a hold file (``MESHTEX_HOLD_FILE``) keeps the jobs in the unwrap, then
in the diffusion, until the victim is killed.

The processes run the commands and the environment that docker/compose.yml gives its ``api``, ``prep``
and ``worker`` services (with the test's Redis and S3 endpoint in place of the containers', and
``--device cpu``)."""

from __future__ import annotations

import json
import os
import time

import pytest
import yaml

from engine.io.glb import mesh_glb_bytes
from engine.io.samples import rough_torus
from service.domain.settings import hash_key
from service.testing.harness import ROOT, Hold, Proc, free_port, wait_http
from service.testing.s3server import s3_server
from service.testing.stack import FAST
from tests.integration.conftest import KEYS, client

pytestmark = [pytest.mark.integration, pytest.mark.slow]
COMPOSE = yaml.safe_load((ROOT / "docker" / "compose.yml").read_text())
STORAGE_URL = COMPOSE["x-meshtex-env"]["MESHTEX_STORAGE_URL"]
BUCKET = STORAGE_URL[len("s3://") :].split("/")[0]


def compose_command(service: str, **replace: str) -> list[str]:
    """A compose service's command, with some option values replaced (``port="8123"``)."""
    args = list(COMPOSE["services"][service]["command"])
    for option, value in replace.items():
        args[args.index(f"--{option}") + 1] = value
    return args


@pytest.fixture(scope="module")
def farm(redis_url, tmp_path_factory):
    with s3_server(BUCKET) as s3:
        hosts = {}
        for name in ("api", "prep", "prep-2", "gpu-a", "gpu-b"):
            root = tmp_path_factory.mktemp(name)
            (root / "work").mkdir()
            (root / "tmp").mkdir()
            hosts[name] = root
        base_env = {
            **os.environ,
            **s3.env,
            "PYTHONPATH": str(ROOT),
            "MESHTEX_REDIS_URL": redis_url,
            "MESHTEX_STORAGE_URL": STORAGE_URL,
            "MESHTEX_API_KEYS": ",".join(f"{n}={hash_key(k)}" for n, k in KEYS.items()),
            "MESHTEX_WORKER_HEARTBEAT_S": "0.5",
            "MESHTEX_WORKER_TTL_S": "3",
            "MESHTEX_REAP_STALE_S": "3",  # a killed worker's job is requeued soon
            "MESHTEX_DEFAULT_MODEL": "tiny",
            "MESHTEX_DEVICE": "cpu",
            "MESHTEX_KEY_PREFIX": "farm",
            "MESHTEX_QUEUE_NAME": "farm",
            "MESHTEX_MAX_ACTIVE_JOBS_PER_KEY": "16",
            "MESHTEX_PREP_QUEUE_NAME": "farm-" + COMPOSE["x-meshtex-env"]["MESHTEX_PREP_QUEUE_NAME"],
            # the test's hook, seen by every host: jobs wait at a known point for the kills
            "MESHTEX_HOLD_FILE": str(tmp_path_factory.mktemp("hold") / "hold"),
        }

        def env_of(host: str) -> dict:
            return {**base_env, "TMPDIR": str(hosts[host] / "tmp")}

        port = free_port()
        logs = tmp_path_factory.mktemp("farm-logs")
        api_args = compose_command("api", host="127.0.0.1", port=str(port))
        api = Proc(api_args, env_of("api"), logs / "api.log", hosts["api"] / "work").start()
        base = f"http://127.0.0.1:{port}"
        wait_http(base, "/healthz", 60)

        def start(host: str) -> Proc:
            service = "prep" if host.startswith("prep") else "worker"
            return Proc(
                [*compose_command(service, device="cpu"), "--name", host],
                env_of(host),
                logs / f"{host}.log",
                hosts[host] / "work",
            ).start()

        workers = {host: start(host) for host in ("prep", "gpu-a", "gpu-b")}
        try:
            import redis

            from service.domain.store import JobStore

            store = JobStore(redis.Redis.from_url(redis_url), prefix="farm")
            yield base, store, workers, hosts, start, Hold(base_env["MESHTEX_HOLD_FILE"])
        finally:
            for p in (api, *workers.values()):
                p.stop()


def _leftovers(root) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def test_jobs_flow_through_both_queues_and_survive_a_killed_worker_of_each_kind(farm):
    base, store, workers, hosts, start, hold = farm
    c = client(base)
    mesh = rough_torus(8_000)  # xatlas takes seconds: its child is polled, so the hold reaches the unwrap
    glb = mesh_glb_bytes(mesh, mesh.materials[0].image[..., :3])
    wait_http(base, "/readyz", 120)
    hold.on("uv")  # the preparation waits in its unwrap
    ids = []
    for i in range(4):
        params = {"prompt": f"job {i}", **FAST, "uv": "unwrap"}
        resp = c.post("/v1/jobs", files={"file": ("m.glb", glb), "params": (None, json.dumps(params))})
        assert resp.status_code == 202, resp.text
        assert resp.json()["step"] == "prep"
        ids.append(resp.json()["id"])

    # kill the preparation worker while it unwraps; a second one takes over its queue
    prep_victim = None
    deadline = time.time() + 120
    while prep_victim is None and time.time() < deadline:
        for job_id in ids:
            rec = store.get(job_id) or {}
            running = rec.get("status") == "running" and rec.get("step") == "prep"
            if running and rec.get("worker") == "prep" and rec["progress"].get("stage") == "uv":
                prep_victim = job_id
                break
        time.sleep(0.05)
    assert prep_victim is not None, "the preparation worker never unwrapped"
    workers["prep"].kill9()
    hold.on("diffuse")  # now the GPU workers wait in their diffusion
    workers["prep-2"] = start("prep-2")

    # kill a GPU worker in the middle of one of its jobs (not the one prepared twice)
    victim_job = victim = None
    deadline = time.time() + 120
    while victim_job is None and time.time() < deadline:
        for job_id in ids:
            rec = c.get(f"/v1/jobs/{job_id}").json()
            running = rec["status"] == "running" and rec["progress"].get("stage") == "diffuse"
            host = (store.get(job_id) or {}).get("worker")
            if running and host in ("gpu-a", "gpu-b") and job_id != prep_victim:
                victim_job, victim = job_id, host
                break
        time.sleep(0.1)
    assert victim_job is not None, "no GPU worker ran a job"
    survivor = "gpu-b" if victim == "gpu-a" else "gpu-a"
    workers[victim].kill9()
    hold.off()

    finals = {}
    deadline = time.time() + 600
    while len(finals) < len(ids) and time.time() < deadline:
        for job_id in ids:
            if job_id not in finals:
                rec = c.get(f"/v1/jobs/{job_id}").json()
                if rec["status"] in ("succeeded", "failed", "canceled"):
                    finals[job_id] = rec
        time.sleep(0.2)
    assert {r["status"] for r in finals.values()} == {"succeeded"}, finals
    assert len(finals) == len(ids)
    assert finals[victim_job]["attempts"] == 2 and _attempts(store, victim_job, "gpu") == [victim, survivor]
    assert _attempts(store, victim_job, "prep") == [finals[victim_job]["metrics"]["prepared"]["by"]]
    assert finals[prep_victim]["prep_attempts"] == 2 and _attempts(store, prep_victim, "prep") == [
        "prep",
        "prep-2",
    ]
    for job_id in ids:  # every job went through both steps, one handoff each
        handoffs = [
            d for _, k, d in store.read_events(job_id, count=10_000) if k == "status" and d.get("prepared_by")
        ]
        assert len(handoffs) == 1 and finals[job_id]["metrics"]["prepared"]["reused"] is True
        assert set(_attempts(store, job_id, "prep")) <= {"prep", "prep-2"}
        assert set(_attempts(store, job_id, "gpu")) <= {"gpu-a", "gpu-b"}
    finished_on = {_attempts(store, job_id, "gpu")[-1] for job_id in ids}
    assert survivor in finished_on and len(finished_on | {victim}) == 2  # both hosts took jobs
    for job_id in ids:  # artifacts come through the API from the shared store
        art = c.get(finals[job_id]["artifacts"]["model.glb"])
        assert art.status_code == 200 and art.content[:4] == b"glTF"
    # nothing of a job stays on the API's disk or the surviving worker's (the killed one's scratch
    # directory is what SIGKILL leaves; its host's tmp is wiped on reboot)
    assert _leftovers(hosts["api"]) == []
    assert _leftovers(hosts[survivor]) == []
    assert _leftovers(hosts["prep-2"]) == []
    # and no prepared file stays in the object store once its job is done
    from service.domain.storage import open_storage

    storage = open_storage(STORAGE_URL)
    for job_id in ids:
        assert not storage.exists(f"jobs/{job_id}/prep/prepared.npz")
        assert storage.exists(f"jobs/{job_id}/out/model.glb")


def _attempts(store, job_id: str, step: str) -> list[str]:
    """The workers that ran a step of the job, in order (from its status events)."""
    events = store.read_events(job_id, count=10_000)
    return [
        data["worker"]
        for _, kind, data in events
        if kind == "status" and data.get("worker") and data.get("step") == step
    ]
