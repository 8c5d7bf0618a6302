"""Peak host memory of GAN inversion (Alg. 2) as the view count grows, with the ``tiny`` model on the CPU.

Each configuration runs in its own process: rasterize N views of the generated torus at 512², decode the
views once, then reset the kernel's peak-RSS mark (``/proc/self/clear_refs`` 5) and run
``gan_inversion``; the figure is VmHWM - VmRSS at the reset (the inversion's own peak above what was
already resident: the G-buffers, the latents and the decoded views, which grow with N and are not the
inversion's). ``view_chunk`` fixed (2 by default) shows the memory bounded by the chunk; ``all``
(one chunk of every view, the unchunked inversion) shows what chunking saves.

Target: the chunked peak with 16 views within 1.3x of 4 views.

Usage: .venv/bin/python bench/bench_invert_memory.py [--views 4 16] [--chunk 2] [--resolution 512]
       [--invert-steps 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from _common import ROOT, machine

TARGET_RATIO = 1.3


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def measure(views: int, chunk: str, resolution: int, steps: int) -> dict:
    """In this process: the inversion's peak RSS growth in MiB."""
    import time

    import torch

    from engine.backends.tiny import load_tiny
    from engine.chunks import Chunker
    from engine.geometry.cameras import make_cameras
    from engine.geometry.project import view_weights
    from engine.geometry.raster import GLContext, rasterize
    from engine.io.samples import torus
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.inversion import gan_inversion
    from engine.pipeline.views import ViewTexels, decode_views

    torch.set_num_threads(2)
    backend = load_tiny(seed=0)
    mesh = torus()
    glctx = GLContext.create()
    buf = rasterize(
        glctx, mesh.normalized_vertices(), mesh.faces, make_cameras(views), resolution, uv=mesh.uv
    )
    weights = view_weights(buf.normal, buf.mask, buf.view_dirs)
    texels = ViewTexels(buf.uv, weights, 512, torch.device("cpu"))
    h = resolution // backend.vae_scale_factor
    latents = torch.randn(views, 4, h, h, generator=torch.Generator().manual_seed(0))
    initial = decode_views(backend, latents, Chunker(views, 1, torch.device("cpu")))
    params = TextureParams(
        prompt="x",
        views=views,
        resolution=resolution,
        invert_steps=steps,
        invert_tol=0.0,
        view_chunk=views if chunk == "all" else int(chunk),
    )
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")
    base = _status_kib("VmRSS")
    t0 = time.perf_counter()
    _, info = gan_inversion(JobContext(backend, None, params), latents, texels, initial=initial)
    seconds = time.perf_counter() - t0
    peak = _status_kib("VmHWM")
    return {
        "views": views,
        "chunk": chunk,
        "view_chunk_used": info["view_chunk"],
        "resident_before_mib": round(base / 1024, 1),
        "inversion_peak_mib": round((peak - base) / 1024, 1),
        "seconds": round(seconds, 2),
        "seconds_per_view_step": round(seconds / (views * steps), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--chunk", default="2", help="views per chunk for the chunked runs")
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--invert-steps", type=int, default=3)
    ap.add_argument("--no-unchunked", action="store_true", help="skip the one-chunk comparison runs")
    ap.add_argument("--child", nargs=2, metavar=("VIEWS", "CHUNK"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        row = measure(int(args.child[0]), args.child[1], args.resolution, args.invert_steps)
        print(json.dumps(row))
        return

    rows = []
    for chunk in [args.chunk] + ([] if args.no_unchunked else ["all"]):
        for views in args.views:
            cmd = [sys.executable, __file__, "--child", str(views), chunk]
            cmd += ["--resolution", str(args.resolution), "--invert-steps", str(args.invert_steps)]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT)
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(json.dumps(rows[-1]), flush=True)

    def ratio(chunk: str) -> float | None:
        peaks = {r["views"]: r["inversion_peak_mib"] for r in rows if r["chunk"] == chunk}
        lo, hi = min(args.views), max(args.views)
        return round(peaks[hi] / peaks[lo], 3) if lo in peaks and hi in peaks and peaks[lo] > 0 else None

    chunked = ratio(args.chunk)
    verdict = "n/a" if chunked is None else ("pass" if chunked <= TARGET_RATIO else "FAIL")
    print(f"# invert_memory at {args.resolution}², tiny, {args.invert_steps} inversion steps")
    print(f"{'views':>6} {'chunk':>6} {'peak MiB':>9} {'resident MiB':>13} {'s/view/step':>12}")
    for r in rows:
        print(
            f"{r['views']:>6} {r['chunk']:>6} {r['inversion_peak_mib']:>9.1f} "
            f"{r['resident_before_mib']:>13.1f} {r['seconds_per_view_step']:>12.3f}"
        )
    print(
        f"peak ratio {max(args.views)} / {min(args.views)} views, chunk {args.chunk}: {chunked} ({verdict}, "
        f"target <= {TARGET_RATIO}); one chunk of all views: {ratio('all')}"
    )
    print(
        json.dumps(
            {
                "benchmark": "invert_memory",
                "machine": machine(),
                "rows": rows,
                "ratio_chunked": chunked,
                "ratio_unchunked": ratio("all"),
                "target_ratio": TARGET_RATIO,
                "verdict": verdict,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
