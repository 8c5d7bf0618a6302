"""``meshtex submit`` of many meshes: a batch with ``--concurrency`` jobs in flight, a folder of outputs per
mesh, and ``batch.json`` (mesh, job id, status, error code, outputs, seconds), which a re-run resumes
from: meshes done are skipped, jobs in flight are followed by their id, and a mesh is never submitted
twice (its Idempotency-Key comes from its bytes and the parameters)."""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from cli.client import (
    MARKER,
    POST_ATTEMPTS,
    TERMINAL,
    OutInUse,
    Unavailable,
    connect,
    fetch_artifacts,
    job_params,
    problem_text,
    reference_files,
    retrying,
)

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".zip", ".ply", ".stl", ".off")
MANIFEST = "batch.json"
POLL_S = 1.0
FAILED = ("failed", "canceled", "rejected")  # rejected: refused at the POST (4xx), no job made
MAX_EXIT = 100  # the exit status is the count of meshes that failed, up to this


def expand(items: list[str]) -> list[Path]:
    """The meshes that paths, folders (searched recursively for mesh files) and globs name, in order,
    each once."""
    found: list[Path] = []
    for item in items:
        path = Path(item)
        if path.is_dir():
            found += sorted(p for p in path.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
        elif any(c in item for c in "*?[") and not path.exists():
            found += sorted(Path(p) for p in glob.glob(item, recursive=True) if Path(p).is_file())
        else:
            found.append(path)
    seen, out = set(), []
    for p in found:
        key = str(p.resolve())
        if key not in seen:
            seen.add(key)
            out.append(p)
    return out


def idempotency_key(mesh: Path, params: dict, references: list[Path], attempt: int = 0) -> str:
    """The same mesh bytes, parameters and reference images give the same key: a re-run (or a retry
    after a lost answer) finds the job the first POST made. ``attempt`` > 0 (``--retry-failed``)
    asks for a new job."""
    h = hashlib.sha256(b"meshtex-batch-1\0")
    h.update(json.dumps(params, sort_keys=True, separators=(",", ":")).encode())
    for path in (mesh, *references):
        h.update(b"\0" + path.name.encode() + b"\0")
        with open(path, "rb") as fh:
            for chunk in iter(lambda f=fh: f.read(1 << 20), b""):
                h.update(chunk)
    h.update(f"\0{attempt}".encode())
    return "batch-" + h.hexdigest()[:48]


def out_names(meshes: list[Path]) -> dict[str, str]:
    """A folder name per mesh: its stem, or with a hash of its path where two stems meet."""
    stems: dict[str, int] = {}
    for m in meshes:
        stems[m.stem] = stems.get(m.stem, 0) + 1
    names = {}
    for m in meshes:
        tag = hashlib.sha256(str(m.resolve()).encode()).hexdigest()[:8]
        names[str(m.resolve())] = m.stem if stems[m.stem] == 1 else f"{m.stem}-{tag}"
    return names


class Manifest:
    """``batch.json``: an entry per mesh, rewritten whole (atomically) after every change."""

    def __init__(self, path: Path) -> None:
        self.path, self.lock = path, threading.Lock()
        self.entries: dict[str, dict] = {}
        if path.is_file():
            with contextlib.suppress(ValueError, KeyError):
                self.entries = {e["mesh"]: e for e in json.loads(path.read_text())["meshes"]}

    def get(self, mesh: str) -> dict:
        with self.lock:
            return dict(self.entries.get(mesh, {}))

    def update(self, mesh: str, **fields) -> None:
        with self.lock:
            self.entries[mesh] = {**self.entries.get(mesh, {"mesh": mesh}), **fields}
            tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"meshes": list(self.entries.values())}, indent=2) + "\n")
            os.replace(tmp, self.path)


class Bars:
    """On a terminal a bar over the batch and one per job in flight (tqdm); elsewhere a line a job."""

    def __init__(self, total: int, slots: int, stream=sys.stderr) -> None:
        self.stream, self.lock, self.tty = stream, threading.Lock(), stream.isatty()
        self.free = list(range(1, slots + 1))
        self.overall = None
        if self.tty:
            from tqdm import tqdm

            self.overall = tqdm(total=total, desc="batch", file=stream, position=0, ncols=80)

    def slot(self, name: str):
        """A job's bar (None off a terminal): ``bar(stage, step, total)``; ``bar.close()``."""
        if not self.tty:
            return None
        from tqdm import tqdm

        with self.lock:
            position = self.free.pop(0) if self.free else len(self.free) + 1
        bar = tqdm(total=1, desc=name[:24], file=self.stream, position=position, leave=False, ncols=80)
        bar.position_taken, bar.mesh_name = position, name[:20]
        return bar

    def release(self, bar) -> None:
        if bar is not None:
            bar.close()
            with self.lock:
                self.free.append(bar.position_taken)

    def ended(self, name: str, status: str, detail: str = "") -> None:
        if self.overall is not None:
            self.overall.update(1)
            if status != "succeeded":
                self.overall.write(f"{name}: {status} {detail}".rstrip())
        else:
            print(f"{name}: {status} {detail}".rstrip(), file=self.stream, flush=True)

    def close(self) -> None:
        if self.overall is not None:
            self.overall.close()


def run_batch(args, meshes: list[Path], *, transport=None, sleep=None) -> int:
    """Texture every mesh; the exit status is how many failed (0: all succeeded)."""
    missing = [str(m) for m in meshes if not m.is_file()]
    if missing or not meshes:
        print(f"error [mesh_missing]: no such mesh: {', '.join(missing) or 'none matched'}", file=sys.stderr)
        return 2
    params = job_params(args)
    references = reference_files(params)
    root = Path(args.out) if args.out is not None else Path("out")
    root.mkdir(parents=True, exist_ok=True)
    manifest = Manifest(Path(args.manifest) if args.manifest else root / MANIFEST)
    names = out_names(meshes)
    bars = Bars(len(meshes), args.concurrency)
    sleep = sleep or time.sleep
    with connect(args, transport) as client, ThreadPoolExecutor(max_workers=args.concurrency) as pool:
        jobs = []
        for m in meshes:
            out = root / names[str(m.resolve())]
            jobs.append(pool.submit(safely, client, args, m, params, references, out, manifest, bars, sleep))
        try:
            statuses = [j.result() for j in jobs]
        except KeyboardInterrupt:
            # the manifest is whole after every change: a re-run of the same command resumes
            print(
                "\ninterrupted: the jobs go on on the server; run the same command to resume", file=sys.stderr
            )
            os._exit(130)
    bars.close()
    failed = sum(s != "succeeded" for s in statuses)
    summary = {"meshes": len(meshes), "succeeded": len(meshes) - failed, "failed": failed}
    print(json.dumps({**summary, "manifest": str(manifest.path)}))
    return min(failed, MAX_EXIT)


def safely(client, args, mesh: Path, params, references, out: Path, manifest: Manifest, bars, sleep) -> str:
    """:func:`one_mesh`; a mesh that the client itself cannot finish (an unreadable file, an answer
    it cannot use) fails alone, in the manifest, and the batch goes on."""
    import httpx

    try:
        return one_mesh(client, args, mesh, params, references, out, manifest, bars, sleep)
    except (httpx.HTTPError, OSError, ValueError, KeyError) as exc:
        why = f"{type(exc).__name__}: {exc}"
        manifest.update(str(mesh.resolve()), status="failed", error_code="client_error", error=why)
        bars.ended(mesh.name, "failed", f"[client_error] {why}")
        return "failed"


def one_mesh(client, args, mesh: Path, params, references, out: Path, manifest: Manifest, bars, sleep) -> str:
    """One mesh of the batch, from where the manifest left it; its final status."""
    name, key = mesh.name, str(mesh.resolve())
    entry = manifest.get(key)
    status = entry.get("status")
    if status == "succeeded" and (out / MARKER).is_file():
        bars.ended(name, "succeeded", "(done before)")
        return "succeeded"
    if status in FAILED and not args.retry_failed:
        bars.ended(name, status, f"[{entry.get('error_code')}] (before; --retry-failed submits it again)")
        return status
    started = time.monotonic() - float(entry.get("seconds") or 0)
    job_id = entry.get("job_id") if status not in FAILED else None
    if job_id is None:
        attempt = int(entry.get("attempt", -1)) + 1 if status in FAILED else int(entry.get("attempt", 0))
        job_id = post_mesh(client, mesh, params, references, attempt, manifest, key, out, sleep)
        if job_id is None:
            entry = manifest.get(key)
            bars.ended(name, "rejected", f"[{entry.get('error_code')}] {entry.get('error', '')}")
            return "rejected"
    bar = bars.slot(name)
    try:
        job = poll(client, job_id, bar, sleep)
    finally:
        bars.release(bar)
    seconds = round(time.monotonic() - started, 1)
    if job["status"] != "succeeded":
        err = job.get("error") or {}
        manifest.update(key, status=job["status"], error_code=err.get("code", job["status"]), seconds=seconds)
        manifest.update(key, error=err.get("message", ""))
        bars.ended(name, job["status"], f"[{err.get('code', job['status'])}] {err.get('message', '')}")
        return job["status"]
    try:
        outputs = fetch_artifacts(client, job, out, sleep=sleep)
    except (OutInUse, OSError) as exc:
        manifest.update(key, status="failed", error_code="out_in_use", error=str(exc), seconds=seconds)
        bars.ended(name, "failed", f"[out_in_use] {exc}")
        return "failed"
    manifest.update(key, status="succeeded", outputs=outputs, error_code=None, seconds=seconds)
    bars.ended(name, "succeeded")
    return "succeeded"


def post_mesh(client, mesh: Path, params, references, attempt: int, manifest, key, out, sleep) -> str | None:
    """POST one mesh (retrying a lost answer or a 5xx, and waiting out 429s as long as the server asks:
    the key's cap frees as the batch's own jobs end); its job id, or None when it was refused."""
    import httpx

    idem = idempotency_key(mesh, params, references, attempt)
    manifest.update(key, out=str(out), status="submitting", attempt=attempt, idempotency_key=idem)

    def post():
        with contextlib.ExitStack() as stack:
            files = [("file", (mesh.name, stack.enter_context(open(mesh, "rb"))))]
            files += [("reference", (p.name, stack.enter_context(open(p, "rb")))) for p in references]
            data = {"params": json.dumps(params)}
            return client.post("/v1/jobs", files=files, data=data, headers={"Idempotency-Key": idem})

    failures = 0
    while True:
        try:
            resp = post()
        except httpx.TransportError as exc:
            resp = exc
        if isinstance(resp, httpx.Response) and resp.status_code == 429:
            sleep(wait_asked(resp))  # the key's cap: as long as it takes, as the server asks
            continue
        if isinstance(resp, httpx.Response) and resp.status_code < 500:
            break
        failures += 1  # no answer, or a 5xx: a few times, backing off
        if failures >= POST_ATTEMPTS:
            why = str(resp) if isinstance(resp, Exception) else f"HTTP {resp.status_code}"
            manifest.update(key, status="rejected", error_code="unavailable", error=why)
            return None
        sleep(min(30.0, 0.5 * 2 ** (failures - 1)))
    if resp.status_code != 202:
        body = {}
        with contextlib.suppress(ValueError):
            body = resp.json() if isinstance(resp.json(), dict) else {}
        code = body.get("code") or f"http_{resp.status_code}"
        manifest.update(key, status="rejected", error_code=code, error=problem_text(resp).split("]: ", 1)[-1])
        return None
    job_id = resp.json()["id"]
    manifest.update(key, job_id=job_id, status="submitted")
    return job_id


def wait_asked(resp) -> float:
    """The seconds a 429's Retry-After asks for (1 to 60; 5 when it gives none)."""
    try:
        return max(1.0, min(60.0, float(resp.headers.get("retry-after", "5"))))
    except ValueError:
        return 5.0


def poll(client, job_id: str, bar, sleep) -> dict:
    """The job's record once it has ended, its stage and steps shown on ``bar`` meanwhile."""

    def get() -> dict:
        resp = client.get(f"/v1/jobs/{job_id}")
        if resp.status_code == 429 or resp.status_code >= 500:
            raise Unavailable(resp)
        if resp.status_code == 404:  # expired or deleted since the manifest named it
            return {"status": "failed", "error": {"code": "job_not_found", "message": f"no job {job_id}"}}
        resp.raise_for_status()
        return resp.json()

    while True:
        job = retrying(sleep=sleep)(get)
        if job["status"] in TERMINAL:
            return job
        if bar is not None:
            p = job.get("progress") or {}
            bar.set_description_str(f"{bar.mesh_name}: {p.get('stage') or job['status']}"[:32])
            bar.total, bar.n = max(1, int(p.get("total") or 1)), int(p.get("step") or 0)
            bar.refresh()
        sleep(POLL_S)
