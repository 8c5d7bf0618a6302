"""The reliability run, shared by the integration test and ``bench/bench_reliability.py``: N jobs over W
worker processes on a real redis-server, one worker SIGKILLed every few seconds and started again.

Two kill policies: ``random`` (the benchmark: any worker, whatever it does) and ``running`` (the test:
workers held in the middle of a job by ``MESHTEX_HOLD_FILE``: one in an images job and one in a
preparation, then one in a texture job's model step), so that a short run lands every kind of fault.

Every job must end in a terminal state, none twice (one terminal event, one finishing attempt), and
every succeeded job's artifacts must be listed in full and download whole. The jobs are the service's
own cheapest real work: tiny images jobs, with every ``texture_every``-th one a draft-sized tiny
texturing job (mesh upload, unwrap, render, bake, export).
"""

from __future__ import annotations

import io
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import httpx

from engine.params import ALWAYS_WRITTEN, OUTPUT_ARTIFACTS
from engine.registry import IMAGES, quick_model
from service.testing.harness import Hold, free_port

ROOT = Path(__file__).resolve().parents[2]
TERMINAL = ("succeeded", "failed", "canceled")
EXPECTED = {  # the artifacts of TEXTURE_PARAMS's formats and of an images job
    "texture": {OUTPUT_ARTIFACTS[f] for f in ("glb", "png")} | set(ALWAYS_WRITTEN),
    "images": {"grid.png", "manifest.json"},
}
TEXTURE_PARAMS = {
    "prompt": "a painted torus",
    "model": quick_model(),
    "quality": "draft",
    "steps": 2,
    "views": 2,
    "resolution": 64,
    "texture_size": 512,
    "invert": True,  # one inversion step: a stage only texture jobs reach (the running policy's hold)
    "invert_steps": 1,
    "invert_texture_size": 64,
    "latent_texture_size": 64,
    "outputs": ["glb", "png"],
}
IMAGES_PARAMS = {"prompts": ["a", "b"], "model": quick_model(IMAGES), "steps": 2, "resolution": 64}


@dataclass(frozen=True)
class ReliabilityResult:
    jobs: int
    workers: int
    kills: int
    seconds: float
    terminal: int
    lost: int
    duplicates: int
    succeeded: int
    failed: int
    incomplete_artifacts: int
    jobs_retried: int
    max_attempts_seen: int
    failures: dict[str, int]
    prep_workers: int = 0
    # texture jobs whose preparation was not handed on exactly once (two-queue layout)
    bad_handoffs: int = 0
    prep_retried: int = 0
    # kills of a worker caught mid-job, by what it ran: "prep" (a texture job's preparation), "texture"
    # (a texture job's model step), "images"
    mid_job_kills: dict[str, int] | None = None

    @property
    def ok(self) -> bool:
        return (
            not self.lost
            and not self.duplicates
            and not self.incomplete_artifacts
            and not self.failed
            and not self.bad_handoffs
        )

    def as_dict(self) -> dict:
        return {**asdict(self), "ok": self.ok}


def _mesh_bytes() -> bytes:
    lines = []
    n = 12
    import math

    for i in range(n):  # a coarse torus: 12 x 6 quads, as OBJ text
        for j in range(6):
            a, b = 2 * math.pi * i / n, 2 * math.pi * j / 6
            r = 1 + 0.35 * math.cos(b)
            lines.append(f"v {r * math.cos(a):.5f} {0.35 * math.sin(b):.5f} {r * math.sin(a):.5f}")
    for i in range(n):
        for j in range(6):
            q = [(i * 6 + j), ((i + 1) % n) * 6 + j, ((i + 1) % n) * 6 + (j + 1) % 6, i * 6 + (j + 1) % 6]
            lines.append("f " + " ".join(str(k + 1) for k in q))
    return ("\n".join(lines) + "\n").encode()


# the running policy's phases: hold these stages, then kill a worker held in each of these kinds of work
# (an images job's diffusion is "diffuse"; a preparation ends in "uv"; only a texture job's model step
# inverts)
RUNNING_PHASES = [("diffuse,uv", ["images", "prep"]), ("invert", ["texture"])]


def _running_kind(store, kinds: dict, finals: dict, worker: str) -> str | None:
    """What the worker named ``worker`` runs now: "prep", "texture", "images" or None."""
    for job_id in kinds.keys() - finals.keys():
        rec = store.get(job_id) or {}
        if rec.get("status") == "running" and rec.get("worker") == worker:
            return "prep" if kinds[job_id] == "texture" and rec.get("step") == "prep" else kinds[job_id]
    return None


def _held_slot(store, kinds: dict, finals: dict, names: dict, kind: str, stages: list[str]) -> str | None:
    """The slot whose worker holds a job of ``kind`` at one of ``stages`` now, if one does."""
    for job_id in kinds.keys() - finals.keys():
        rec = store.get(job_id) or {}
        if rec.get("status") != "running" or (rec.get("progress") or {}).get("stage") not in stages:
            continue
        running = "prep" if kinds[job_id] == "texture" and rec.get("step") == "prep" else kinds[job_id]
        for slot, name in names.items():
            if running == kind and rec.get("worker") == name:
                return slot
    return None


def _worker_env(tmp: Path, rport: int, jobs: int, prep_workers: int, hold: Hold) -> dict[str, str]:
    """The environment of the API and worker processes: this run's Redis, storage and hold file, fast
    heartbeats and reaping, and one thread per process."""
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "MESHTEX_REDIS_URL": f"redis://127.0.0.1:{rport}/0",
        "MESHTEX_STORAGE_URL": f"file://{tmp / 'data'}",
        "MESHTEX_ALLOW_INSECURE": "1",
        "MESHTEX_MAX_ACTIVE_JOBS_PER_KEY": str(jobs + 10),
        "MESHTEX_RATE_LIMIT_PER_MINUTE": "100000",
        "MESHTEX_WORKER_HEARTBEAT_S": "0.5",
        "MESHTEX_WORKER_TTL_S": "3",
        "MESHTEX_REAP_STALE_S": "3",  # a killed worker's job is requeued soon
        "MESHTEX_MAX_ATTEMPTS": "10",
        "MESHTEX_DEFAULT_MODEL": quick_model(),
        "MESHTEX_DEVICE": "cpu",
        # workers share two cores here: one thread each, so that four do not thrash
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
    }
    if prep_workers:  # the two-queue layout: texture jobs prepare on their own workers first
        env["MESHTEX_PREP_QUEUE_NAME"] = "meshtex-prep"
    env["MESHTEX_HOLD_FILE"] = str(hold.path)
    return env


def _start_redis(redis_bin: str, port: int) -> subprocess.Popen:
    """A throwaway redis-server on 127.0.0.1:``port`` (no snapshots, no append-only file)."""
    return subprocess.Popen(
        [redis_bin, "--port", str(port), "--save", "", "--appendonly", "no", "--bind", "127.0.0.1"],
        stdout=subprocess.DEVNULL,
    )


def _spawn(procs: list[subprocess.Popen], env: dict[str, str], log_path: Path, *cmd: str) -> subprocess.Popen:
    """Start ``meshtex CMD...`` with ``env``, its output appended to ``log_path``; it joins ``procs``."""
    with open(log_path, "ab") as fh:
        p = subprocess.Popen(
            [sys.executable, "-m", "cli.main", *cmd],
            env=env,
            cwd=ROOT,
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
    procs.append(p)
    return p


def _wait_for_api(c: httpx.Client, limit_s: float = 120) -> None:
    """Wait until the API answers /healthz; RuntimeError after ``limit_s``."""
    deadline = time.time() + limit_s
    while True:
        try:
            if c.get("/healthz").status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if time.time() > deadline:
            raise RuntimeError("the API did not start")
        time.sleep(0.2)


def _submit_jobs(c: httpx.Client, jobs: int, texture_every: int, mesh: bytes) -> dict[str, str]:
    """Submit the run's jobs (every ``texture_every``-th a texture job, the rest images jobs): {id: kind}."""
    kinds: dict[str, str] = {}
    for i in range(jobs):
        if texture_every and i % texture_every == 0:
            files = {"file": ("torus.obj", mesh), "params": (None, json.dumps(TEXTURE_PARAMS))}
            kind = "texture"
        else:
            params = {**IMAGES_PARAMS, "seed": i}
            files = {"params": (None, json.dumps(params)), "kind": (None, "images")}
            kind = "images"
        resp = c.post("/v1/jobs", files=files)
        if resp.status_code != 202:
            raise RuntimeError(f"submit {i}: {resp.status_code} {resp.text[:300]}")
        kinds[resp.json()["id"]] = kind
    return kinds


def _running_victims(
    store, kinds: dict, finals: dict, names: dict, phases: list, phase_since: float, hold: Hold
) -> tuple[dict[str, str | None], float]:
    """The running policy's victims: the slots held in each kind of work of the current phase, once
    every kind is (or the phase waited 120 s); then the next phase's stages are held (or none). Returns
    the victims and when the phase now in force began."""
    victims: dict[str, str | None] = {}
    stages, wanted = phases[0]
    for kind in wanted:
        slot = _held_slot(store, kinds, finals, names, kind, stages.split(","))
        if slot is not None and slot not in victims:
            victims[slot] = kind
    if len(victims) < len(wanted) and time.time() - phase_since < 120:
        return {}, phase_since  # wait until every kind of the phase is held (never: the test says so)
    phases.pop(0)
    if phases:
        hold.on(phases[0][0])
    else:
        hold.off()
    return victims, time.time()


def _kill_victims(
    victims: dict[str, str | None],
    pool: dict[str, subprocess.Popen],
    names: dict[str, str],
    mid_job: dict[str, int],
    generation: int,
    respawn: Callable[[str, str], subprocess.Popen],
    log: Callable[[str], object],
    t0: float,
) -> int:
    """SIGKILL each victim's worker and start its slot again under a new name (counting the kills of a
    worker caught mid-job by what it ran). Returns the generation of the last name given."""
    for slot, running in victims.items():
        if running is not None:
            mid_job[running] += 1
        log(f"kill {names[slot]} ({running or 'idle'}) at {time.time() - t0:.1f} s")
        pool[slot].send_signal(signal.SIGKILL)
        pool[slot].wait()
        generation += 1
        names[slot] = f"{slot}-{generation}"
        pool[slot] = respawn(slot, names[slot])
    return generation


def _collect_finals(c: httpx.Client, finals: dict[str, dict]) -> None:
    """Page through the job list and put every job in a terminal state into ``finals``."""
    cursor = None
    while True:
        page = c.get("/v1/jobs", params={"limit": 100, **({"cursor": cursor} if cursor else {})}).json()
        for rec in page["items"]:
            if rec["status"] in TERMINAL:
                finals[rec["id"]] = rec
        cursor = page.get("next_cursor")
        if not cursor:
            break


def _event_faults(
    store, kinds: dict[str, str], finals: dict[str, dict], prep_workers: int
) -> tuple[int, int, int]:
    """From the jobs' event streams: (jobs with more than one terminal event, texture jobs not handed
    on exactly once, texture jobs whose preparation ran more than once); the last two only with
    preparation workers."""
    duplicates = bad_handoffs = prep_retried = 0
    for job_id in kinds:
        events = store.read_events(job_id, count=10_000)
        terminal_events = sum(1 for _, kind, _ in events if kind == "terminal")
        duplicates += terminal_events > 1
        if prep_workers and kinds[job_id] == "texture":
            handoffs = sum(1 for _, kind, d in events if kind == "status" and d.get("prepared_by"))
            bad_handoffs += handoffs != 1
            prep_retried += ((finals.get(job_id) or {}).get("prep_attempts") or 1) > 1
    return duplicates, bad_handoffs, prep_retried


def _incomplete_artifacts(c: httpx.Client, kinds: dict[str, str], finals: dict[str, dict]) -> int:
    """Succeeded jobs whose artifacts are not the expected set or do not all download whole (a PNG
    that does not verify raises)."""
    incomplete = 0
    for job_id, rec in finals.items():
        if rec["status"] != "succeeded":
            continue
        want = EXPECTED[kinds[job_id]]
        if set(rec["artifacts"]) != want:
            incomplete += 1
            continue
        for name, href in rec["artifacts"].items():
            got = c.get(href)
            if got.status_code != 200 or not got.content:
                incomplete += 1
                break
            if name.endswith(".png"):
                from PIL import Image

                Image.open(io.BytesIO(got.content)).verify()
    return incomplete


def _result(
    c: httpx.Client,
    store,
    kinds: dict[str, str],
    finals: dict[str, dict],
    *,
    jobs: int,
    workers: int,
    prep_workers: int,
    kills: int,
    seconds: float,
    mid_job: dict[str, int],
) -> ReliabilityResult:
    """The final checks of a run (events, artifacts, attempts, failure codes) as its result."""
    duplicates, bad_handoffs, prep_retried = _event_faults(store, kinds, finals, prep_workers)
    incomplete = _incomplete_artifacts(c, kinds, finals)
    attempts = [r["attempts"] for r in finals.values()]
    failures: dict[str, int] = {}
    for r in finals.values():
        if r["status"] != "succeeded":
            code = (r.get("error") or {}).get("code", r["status"])
            failures[code] = failures.get(code, 0) + 1
    return ReliabilityResult(
        jobs=jobs,
        workers=workers,
        kills=kills,
        seconds=round(seconds, 1),
        terminal=len(finals),
        lost=len(kinds) - len(finals),
        duplicates=duplicates,
        succeeded=sum(1 for r in finals.values() if r["status"] == "succeeded"),
        failed=sum(1 for r in finals.values() if r["status"] != "succeeded"),
        incomplete_artifacts=incomplete,
        jobs_retried=sum(1 for a in attempts if a > 1),
        max_attempts_seen=max(attempts or [0]),
        failures=failures,
        prep_workers=prep_workers,
        bad_handoffs=bad_handoffs,
        prep_retried=prep_retried,
        mid_job_kills=mid_job,
    )


def run_reliability(
    *,
    jobs: int = 200,
    workers: int = 4,
    prep_workers: int = 0,
    kill_every: float = 4.0,
    texture_every: int = 10,
    timeout: float = 900.0,
    seed: int = 0,
    workdir: Path | None = None,
    kill_policy: str = "random",
    log=print,
) -> ReliabilityResult:
    if kill_policy not in ("random", "running"):
        raise ValueError(f"kill_policy must be random or running, not {kill_policy!r}")
    redis_bin = shutil.which("redis-server")
    if redis_bin is None:
        raise RuntimeError("redis-server is not installed (scripts/bootstrap.sh --dev installs it)")
    tmp = Path(workdir or tempfile.mkdtemp(prefix="meshtex-reliability-"))
    rport, port = free_port(), free_port()
    procs: list[subprocess.Popen] = []
    redis = _start_redis(redis_bin, rport)
    hold = Hold(tmp / "hold")  # the running policy's known points
    env = _worker_env(tmp, rport, jobs, prep_workers, hold)
    try:
        _spawn(procs, env, tmp / "api.log", "serve", "--host", "127.0.0.1", "--port", str(port))
        role = {f"w{i}": ("--queues", "gpu") for i in range(workers)}
        role.update({f"p{i}": ("--queues", "prep", "--device", "cpu") for i in range(prep_workers)})

        def spawn_worker(slot: str, name: str) -> subprocess.Popen:
            return _spawn(procs, env, tmp / f"{slot}.log", "worker", *role[slot], "--name", name)

        pool = {slot: spawn_worker(slot, f"{slot}-0") for slot in role}
        c = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)
        _wait_for_api(c)
        mesh = _mesh_bytes()
        if kill_policy == "running":  # the first phase's stages, held before the first job
            hold.on(RUNNING_PHASES[0][0])
        t0 = time.time()
        kinds = _submit_jobs(c, jobs, texture_every, mesh)
        log(f"{jobs} jobs submitted in {time.time() - t0:.1f} s")
        import redis as redis_lib

        from service.domain.store import JobStore

        store = JobStore(redis_lib.Redis(port=rport))
        rng, kills, generation = random.Random(seed), 0, 0
        names = {slot: f"{slot}-0" for slot in pool}
        mid_job: dict[str, int] = {"prep": 0, "texture": 0, "images": 0}
        two_queues = prep_workers and texture_every
        phases = [
            (stages, [k for k in wanted if k != "prep" or two_queues]) for stages, wanted in RUNNING_PHASES
        ]
        phase_since = time.time()
        next_kill = time.time() + kill_every
        finals: dict[str, dict] = {}
        while len(finals) < len(kinds) and time.time() - t0 < timeout:
            victims: dict[str, str | None] = {}  # slot -> what it runs
            if kill_policy == "random" and time.time() >= next_kill:
                slot = rng.choice(sorted(pool))
                victims[slot] = _running_kind(store, kinds, finals, names[slot])
            elif kill_policy == "running" and phases:
                victims, phase_since = _running_victims(
                    store, kinds, finals, names, phases, phase_since, hold
                )
            generation = _kill_victims(victims, pool, names, mid_job, generation, spawn_worker, log, t0)
            kills += len(victims)
            if victims:
                next_kill = time.time() + kill_every
            _collect_finals(c, finals)
            time.sleep(0.1 if time.time() >= next_kill else 0.3)
        seconds = time.time() - t0
        log(f"{len(finals)} of {jobs} terminal after {seconds:.1f} s and {kills} kills ({mid_job} mid-job)")
        return _result(
            c,
            store,
            kinds,
            finals,
            jobs=jobs,
            workers=workers,
            prep_workers=prep_workers,
            kills=kills,
            seconds=seconds,
            mid_job=mid_job,
        )
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        redis.kill()
        redis.wait()
