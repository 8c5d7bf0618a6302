"""How each stage of ``meshtex rebake --uv unwrap`` grows with the face count: load, render (the source
views), uv, rasterize, bake, export, with the peak memory of each, on generated jittered tori of 10k,
40k, 160k and 500k faces (textured, so that there is something to rebake) plus the ogre (124k faces,
44 parts) when ../shared/meshes is there. Prints a table and the fitted exponent of each stage
(seconds ~ faces^k over the generated meshes) and draws a log-log plot.

    .venv/bin/python bench/bench_scaling.py [--faces 10000 40000 160000 500000] [--plot docs/scaling.png]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from _common import machine  # noqa: E402

STAGES = ("load", "render", "uv", "rasterize", "bake", "export")
OGRE = ROOT.parent / "shared" / "meshes" / "ogre" / "ogre.obj"


class PeakRSS:
    """Samples this process's resident memory every 5 ms; ``peak[stage]`` is the most seen in each."""

    def __init__(self) -> None:
        self.stage = "idle"
        self.peak: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @staticmethod
    def rss_mb() -> float:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * 4096 / 2**20

    def _run(self) -> None:
        while not self._stop.is_set():
            rss = self.rss_mb()
            self.peak[self.stage] = max(self.peak.get(self.stage, 0.0), rss)
            time.sleep(0.005)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def run_one(glctx, mesh, name: str, peak: PeakRSS, budget_s: float) -> dict:
    from engine.geometry.render import image_to_tensor
    from engine.io.glb import mesh_glb_bytes
    from engine.io.mesh import load_mesh
    from engine.pipeline.rebake import RebakeOptions, rebake

    with tempfile.TemporaryDirectory() as tmp:
        if isinstance(mesh, Path):  # a file on disk
            path = mesh
        else:
            path = Path(tmp) / f"{name}.glb"
            path.write_bytes(mesh_glb_bytes(mesh, image_to_tensor(mesh.materials[0].image)))
        peak.peak.clear()
        base = peak.rss_mb()
        peak.stage = "load"
        t = time.perf_counter()
        source = load_mesh(path)
        seconds = {"load": time.perf_counter() - t}
        if not source.textured:  # something to rebake: a colour
            colour = (0.7, 0.4, 0.2, 1.0)
            source = replace(source, materials=tuple(replace(m, base_color=colour) for m in source.materials))

        def progress(stage: str, step: int, total: int) -> None:
            peak.stage = {"measure": "bake"}.get(stage, stage)

        opts = RebakeOptions(uv="unwrap", views=8, resolution=512, texture_size=1024, uv_budget_s=budget_s)
        result = rebake(glctx, source, opts, progress=progress)
        timings = result.metrics["seconds"]
        seconds.update({k: timings[k] for k in ("render", "uv", "rasterize", "bake")})
        peak.stage = "export"
        t = time.perf_counter()
        glb = mesh_glb_bytes(result.mesh, result.texture)
        seconds["export"] = time.perf_counter() - t
        peak.stage = "idle"
    uv = result.uv_report
    return {
        "mesh": name,
        "faces": source.num_faces,
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "total_s": round(sum(seconds.values()), 2),
        "peak_mb_over_start": {k: round(peak.peak.get(k, base) - base, 1) for k in STAGES},
        "uv": {
            "method": uv.method,
            "charts": uv.charts,
            "utilization": round(uv.utilization, 3),
            "overlap": round(uv.overlap, 4),
            "fallback": uv.fallback[:120],
        },
        "psnr_db": round(result.metrics["psnr_db"], 2),
        "glb_mb": round(len(glb) / 2**20, 1),
    }


def exponents(rows: list[dict]) -> dict[str, float]:
    faces = np.log([r["faces"] for r in rows])
    out = {}
    for stage in STAGES:
        secs = np.log([max(r["seconds"][stage], 1e-4) for r in rows])
        out[stage] = round(float(np.polyfit(faces, secs, 1)[0]), 2)
    return out


def plot(rows: list[dict], path: Path, extra: list[dict] = ()) -> None:
    """A log-log plot of seconds against faces per stage (Pillow only): lines through the generated
    meshes, open circles for the ``extra`` ones (real meshes)."""
    from PIL import Image, ImageDraw

    w, h, m = 900, 560, 70
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    fx = [math.log10(r["faces"]) for r in [*rows, *extra]]
    ys = [math.log10(max(r["seconds"][s], 1e-3)) for r in [*rows, *extra] for s in STAGES]
    x0, x1 = math.floor(min(fx) * 2) / 2, math.ceil(max(fx) * 2) / 2
    y0, y1 = math.floor(min(ys)), math.ceil(max(ys))

    def px(lx: float, ly: float) -> tuple[float, float]:
        return m + (lx - x0) / (x1 - x0) * (w - 2 * m), h - m - (ly - y0) / (y1 - y0) * (h - 2 * m)

    d.rectangle([m, m, w - m, h - m], outline="black")
    for k in np.arange(x0, x1 + 1e-9, 0.5):
        x, _ = px(k, y0)
        d.line([x, h - m, x, h - m + 5], fill="black")
        d.text((x - 18, h - m + 8), f"{10**k:,.0f}", fill="black")
    for k in range(y0, y1 + 1):
        _, y = px(x0, k)
        d.line([m - 5, y, m, y], fill="black")
        d.text((8, y - 6), f"{10.0**k:g} s", fill="black")
    d.text((w // 2 - 40, h - 25), "faces (log)", fill="black")
    colours = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]
    for i, stage in enumerate(STAGES):
        pts = [px(math.log10(r["faces"]), math.log10(max(r["seconds"][stage], 1e-3))) for r in rows]
        d.line(pts, fill=colours[i], width=3)
        for x, y in pts:
            d.ellipse([x - 4, y - 4, x + 4, y + 4], fill=colours[i])
        for r in extra:
            x, y = px(math.log10(r["faces"]), math.log10(max(r["seconds"][stage], 1e-3)))
            d.ellipse([x - 6, y - 6, x + 6, y + 6], outline=colours[i], width=2)
        d.text((w - m + 8, m + 18 * i), stage, fill=colours[i])
    title = "meshtex rebake --uv unwrap: seconds per stage against faces (log-log); circles: "
    d.text((m, 20), title + ", ".join(r["mesh"] for r in extra), fill="black")
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--faces", type=int, nargs="+", default=[10_000, 40_000, 160_000, 500_000])
    ap.add_argument("--budget", type=float, default=60.0, help="the unwrap's time budget, seconds")
    ap.add_argument("--plot", type=Path, default=None)
    args = ap.parse_args()
    from engine.geometry.raster import GLContext
    from engine.io.samples import rough_torus

    glctx = GLContext.create()
    peak = PeakRSS()
    rows = []
    for n in args.faces:
        row = run_one(glctx, rough_torus(n), f"torus-{n}", peak, args.budget)
        print(json.dumps(row), file=sys.stderr)
        rows.append(row)
    extra = []
    if OGRE.exists():
        extra.append(run_one(glctx, OGRE, "ogre", peak, args.budget))
        print(json.dumps(extra[-1]), file=sys.stderr)
    peak.close()
    result = {
        "machine": machine(),
        "rows": rows + extra,
        "exponents": exponents(rows) if len(rows) > 1 else {},
    }
    if args.plot:
        plot(rows, args.plot, extra)
        result["plot"] = str(args.plot)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
