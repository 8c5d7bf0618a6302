"""The cost of reading the crafted uploads of the second hardening round, before and after: each file is
loaded with ``engine.io.mesh.load_mesh`` under the service's default limits (the API's geometry-only check,
or the worker's full load with textures for the shared-texture cases) in a fresh process, with a wall
limit; the table gives the outcome (accepted, the refusal's code, a signal, or the wall limit), the
seconds and the child's peak RSS.

``--tree DIR`` loads with the engine of another checkout (e.g. a ``git worktree`` of an older commit),
so both columns come from one machine in one run:

    git worktree add /tmp/before <commit>
    .venv/bin/python bench/bench_hostile_uploads.py --tree /tmp/before
    .venv/bin/python bench/bench_hostile_uploads.py
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.testing.hostile_corpus import glb_of, triangle_doc  # noqa: E402

LOAD = """
import sys, json
from engine.io.mesh import load_mesh
from engine.meshdata import MeshLimits
kw = json.loads(sys.argv[2])
try:
    limits = MeshLimits(**kw)
except TypeError:  # an older MeshLimits
    kw.pop("max_total_image_pixels", None); kw.pop("max_gltf_entries", None)
    limits = MeshLimits(**kw)
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) // 1024
try:
    mesh = load_mesh(sys.argv[1], limits=limits)
    print(json.dumps({"outcome": "accepted", "faces": mesh.num_faces, "peak_rss_mb": hwm()}))
except Exception as exc:
    print(json.dumps({"outcome": getattr(exc, "code", type(exc).__name__), "peak_rss_mb": hwm()}))
"""


def _png(size: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (size, size), (200, 40, 40)).save(buf, "PNG", optimize=True)
    return buf.getvalue()


def files(folder: Path) -> list[tuple[str, Path, dict]]:
    """(case, path, limits overrides): the issue's repros at the issue's sizes."""
    out = []
    geometry = {"textures": False}

    def put(name: str, data: bytes, limits: dict) -> None:
        path = folder / name
        path.write_bytes(data)
        out.append((name.split(".")[0], path, limits))

    # 1,000 positions at a stride of -13 (-(item + 1) for VEC3 float) from a 36-byte view: 13 kB read
    # from before the buffer when unchecked (stray memory as vertices; the SIGSEGV at other sizes)
    doc, blob = triangle_doc(count=1000)
    doc["bufferViews"][0]["byteStride"] = -13
    blob += b"\x00" * (1 << 20)
    doc["buffers"][0]["byteLength"] = len(blob)
    put("glb_negative_stride.glb", glb_of(doc, blob), geometry)
    doc, blob = triangle_doc(nodes=[{"children": [k + 1, k + 1]} for k in range(20)] + [{"mesh": 0}])
    put("glb_node_reuse_depth20.glb", glb_of(doc, blob), geometry)
    doc, blob = triangle_doc(nodes=[{"mesh": 0}] + [{}] * 20_000)
    put("glb_20k_nodes.glb", glb_of(doc, blob), geometry)
    flood = b"v 0 0 0\nv 1 0 0\nv 0 1 0\n" + b"f 1 2 3\n" * 10_000_000
    put("obj_10M_lines.obj", flood, geometry)
    zbuf = io.BytesIO()
    with zipfile.ZipFile(zbuf, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        zf.writestr("m.obj", flood[: 99 * 2**20])
    put("zip_99MB_of_faces.zip", zbuf.getvalue(), geometry)
    # 24 image entries naming one bufferView of an 8192^2 PNG (a worker's full load, textures on)
    png = _png(8192)
    doc, blob = triangle_doc()
    blob += b"\x00" * (-len(blob) % 4)
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(png)})
    blob += png
    doc["buffers"][0]["byteLength"] = len(blob)
    doc["images"] = [{"bufferView": 2, "mimeType": "image/png"} for _ in range(24)]
    doc["textures"] = [{"source": i} for i in range(24)]
    doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": i}}} for i in range(24)]
    doc["meshes"] = [
        {"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "material": i}]} for i in range(24)
    ]
    doc["nodes"] = [{"mesh": i} for i in range(24)]
    doc["scenes"] = [{"nodes": list(range(24))}]
    put("glb_shared_8192_texture_x24.glb", glb_of(doc, blob), {})
    return out


def run(path: Path, limits: dict, tree: Path, timeout: float) -> dict:
    """Load ``path`` in a fresh interpreter (in ``tree``, so that its engine is the one imported); the
    child reports its own peak RSS (VmHWM), read from /proc when it has to be killed."""
    kw = {"max_bytes": 100 * 2**20, "max_faces": 500_000, **limits}
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = tempfile.TemporaryFile()  # noqa: SIM115 - read after the child ends, closed with the process
    proc = subprocess.Popen(
        [sys.executable, "-c", LOAD, str(path), json.dumps(kw)], env=env, stdout=out, cwd=tree
    )
    start = time.perf_counter()
    while True:
        pid, status = os.waitpid(proc.pid, os.WNOHANG)
        if pid:
            break
        if time.perf_counter() - start > timeout:
            hwm = _hwm_of(proc.pid)
            proc.kill()
            os.waitpid(proc.pid, 0)
            return {"outcome": f"still running at {timeout:.0f} s", "seconds": timeout, "peak_rss_mb": hwm}
        time.sleep(0.02)
    seconds = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode < 0:
        return {"outcome": f"signal {-proc.returncode}", "seconds": round(seconds, 2), "peak_rss_mb": None}
    out.seek(0)
    lines = out.read().decode().strip().splitlines()
    report = json.loads(lines[-1]) if lines else {"outcome": f"exit {proc.returncode}", "peak_rss_mb": None}
    return {"outcome": report["outcome"], "seconds": round(seconds, 2), "peak_rss_mb": report["peak_rss_mb"]}


def _hwm_of(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) // 1024
    except OSError:
        pass
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", type=Path, default=ROOT, help="the checkout whose engine loads the files")
    ap.add_argument("--timeout", type=float, default=120.0)
    ap.add_argument("--only", default="", help="comma-separated case names")
    args = ap.parse_args()
    only = {c for c in args.only.split(",") if c}
    rows = []
    with tempfile.TemporaryDirectory(prefix="meshtex-hostile-") as tmp:
        for case, path, limits in files(Path(tmp)):
            if only and case not in only:
                continue
            row = {
                "case": case,
                "upload_bytes": path.stat().st_size,
                **run(path, limits, args.tree, args.timeout),
            }
            rows.append(row)
            print(
                f"{case:34s} {row['upload_bytes']:>11,d} B  {row['outcome']!s:28s} {row['seconds']:>7} s  "
                f"{row['peak_rss_mb']} MB",
                flush=True,
            )
    print(json.dumps({"tree": str(args.tree), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
