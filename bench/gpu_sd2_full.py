"""End-to-end seconds and peak GPU memory of texturing jobs with the FULL-SIZE Stable Diffusion 2 depth
architecture (UNet, VAE, 23-layer OpenCLIP-H-sized text encoder) with random weights and epsilon
prediction, as SD2-depth: the same FLOPs and memory as the real model, no download. The output is
noise; this is a timing and memory benchmark only.

Runs (``--runs``, default ``standard:8,standard:16,draft``), each on the generated torus after one warm-up
job, with ``view_chunk`` auto (sized from free GPU memory) unless ``--view-chunk`` is given:
- ``standard:8``, the paper's defaults (8 views, 50 DDIM steps, 512, texture 1024, SH order 1, alpha 0.9,
  GAN inversion 40 steps at a 512 texture). Target on one H100: <= 30 s end to end (aim: 15 s) and
  <= 12 GiB peak (``max_memory_allocated``). The paper reports about 5 minutes on an RTX 3090.
- ``standard:16``, 16 views: must fit in 16 GiB.
- ``draft``: the draft preset, <= 3 s.

``--smoke`` exercises the same code path on the CPU with scaled-down widths, 2 steps, resolution 128 and
1 inversion step (seconds, not a measurement).

Usage (GPU host):  python bench/gpu_sd2_full.py [--device cuda] [--runs standard:8,standard:16,draft]
Smoke (here):      .venv/bin/python bench/gpu_sd2_full.py --smoke
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

from _common import machine

# run name -> (seconds, GiB) targets on one H100
TARGETS = {"standard:8": (30.0, 12.0), "standard:16": (None, 16.0), "draft": (3.0, None)}


def build_backend(device, dtype, seed: int, smoke: bool):
    """A DepthUNetBackend with SD2-depth's architecture (or a scaled-down one for ``--smoke``)."""
    import torch
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    from engine.backends.sd2 import DepthUNetBackend, make_scheduler, tiny_tokenizer

    tokenizer = tiny_tokenizer()  # character-level, 514 ids (< vocab_size); text encoding is negligible
    if smoke:
        unet_kw = dict(
            block_out_channels=(32, 64, 64, 64), attention_head_dim=(2, 4, 4, 4), norm_num_groups=8
        )
        vae_kw = dict(block_out_channels=(16, 32, 32, 32), norm_num_groups=8)
        text_kw = dict(hidden_size=32, intermediate_size=64, num_attention_heads=4, num_hidden_layers=2)
    else:
        unet_kw = dict(block_out_channels=(320, 640, 1280, 1280), attention_head_dim=(5, 10, 20, 20))
        vae_kw = dict(block_out_channels=(128, 256, 512, 512))
        text_kw = dict(hidden_size=1024, intermediate_size=4096, num_attention_heads=16, num_hidden_layers=23)
    torch.manual_seed(seed)
    with torch.device(device):  # parameters are created on the device (fp32), then cast once
        unet = UNet2DConditionModel(
            sample_size=96,
            in_channels=5,
            out_channels=4,
            layers_per_block=2,
            down_block_types=(
                "CrossAttnDownBlock2D",
                "CrossAttnDownBlock2D",
                "CrossAttnDownBlock2D",
                "DownBlock2D",
            ),
            up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
            cross_attention_dim=text_kw["hidden_size"],
            use_linear_projection=True,
            **unet_kw,
        )
        vae = AutoencoderKL(
            in_channels=3,
            out_channels=3,
            down_block_types=("DownEncoderBlock2D",) * 4,
            up_block_types=("UpDecoderBlock2D",) * 4,
            latent_channels=4,
            layers_per_block=2,
            sample_size=768,
            **vae_kw,
        )
        text_encoder = CLIPTextModel(
            CLIPTextConfig(
                vocab_size=49408,
                max_position_embeddings=77,
                hidden_act="gelu",
                projection_dim=512,
                bos_token_id=tokenizer.bos_token_id,
                eos_token_id=tokenizer.eos_token_id,
                pad_token_id=tokenizer.pad_token_id,
                **text_kw,
            )
        )
    if len(tokenizer) > text_encoder.config.vocab_size:
        raise SystemExit(f"tokenizer has {len(tokenizer)} ids, more than the vocab size")
    sched = DDIMScheduler(
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        clip_sample=False,
        set_alpha_to_one=False,
        steps_offset=1,
        prediction_type="epsilon",  # as stabilityai/stable-diffusion-2-depth
    )
    params = {
        name: sum(p.numel() for p in m.parameters())
        for name, m in (("unet", unet), ("vae", vae), ("text_encoder", text_encoder))
    }
    backend = DepthUNetBackend(
        unet=unet,
        vae=vae,
        text_encoder=text_encoder,
        tokenizer=tokenizer,
        scheduler=make_scheduler("ddim", sched.config),
        name="sd2-depth-random" + ("-smoke" if smoke else ""),
        model_id="random-init",
        device=device,
        dtype=dtype,
        weights_hash="random",
    )
    return backend, params


def run_params(name: str, smoke: bool, args):
    """The TextureParams of a run named QUALITY[:VIEWS]."""
    from engine.texture import TextureParams

    quality, _, views = name.partition(":")
    kw: dict = {"quality": quality, "view_chunk": args.view_chunk}
    if views:
        kw["views"] = int(views)
    if smoke:
        kw.update(steps=2, resolution=128, texture_size=512, invert_steps=1, invert_texture_size=128)
    return TextureParams(prompt="a glazed ceramic donut", **kw)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes on the CPU: exercise the code path only")
    ap.add_argument("--device", default=None, help="default cuda (cpu with --smoke)")
    ap.add_argument("--dtype", choices=("float16", "bfloat16", "float32"), default=None)
    ap.add_argument("--runs", default="standard:8,standard:16,draft", help="QUALITY[:VIEWS],...")
    ap.add_argument("--view-chunk", default="auto", type=lambda t: t if t == "auto" else int(t))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-warmup", action="store_true")
    ap.add_argument("--out", default=None, help="also write the JSON report here")
    args = ap.parse_args()

    import torch

    from engine.raster import GLContext
    from engine.samples import torus
    from engine.texture import STAGES, TextureParams, texture_mesh

    smoke = args.smoke
    device = torch.device(args.device or ("cpu" if smoke else "cuda"))
    cuda = device.type == "cuda"
    if cuda and not torch.cuda.is_available():
        raise SystemExit("no CUDA device: run on a GPU host, or pass --smoke for the CPU code-path check")
    dtype = getattr(torch, args.dtype) if args.dtype else (torch.float16 if cuda else torch.float32)

    def sync() -> None:
        if cuda:
            torch.cuda.synchronize(device)

    sync()
    t0 = time.perf_counter()
    backend, n_params = build_backend(device, dtype, args.seed, smoke)
    sync()
    build_s = time.perf_counter() - t0
    weights_gib = torch.cuda.memory_allocated(device) / 2**30 if cuda else None

    mesh = torus()
    glctx = GLContext.create(device=str(device))
    gpu = torch.cuda.get_device_name(device) if cuda else None
    dtype_name = str(dtype).replace("torch.", "")
    print(f"# gpu_sd2_full{' (smoke)' if smoke else ''} on {gpu or device}, {dtype_name}")
    print(f"GL renderer: {glctx.renderer} (EGL device {glctx.device_index})")
    print("parameters: " + ", ".join(f"{k} {v / 1e6:.1f}M" for k, v in n_params.items()))
    weights = "" if weights_gib is None else f", weights {weights_gib:.2f} GiB"
    print(f"model build: {build_s:.2f} s{weights}")
    runs = []
    try:
        if not args.no_warmup:
            warm = run_params(args.runs.split(",")[0], smoke, args)
            warm = TextureParams(**{**warm.__dict__, "steps": 2, "invert_steps": min(2, warm.invert_steps)})
            sync()
            t0 = time.perf_counter()
            texture_mesh(mesh, warm, backend=backend, glctx=glctx)
            sync()
            print(f"warm-up job: {time.perf_counter() - t0:.2f} s")
        for name in args.runs.split(","):
            params = run_params(name, smoke, args)
            if cuda:
                torch.cuda.empty_cache()
                torch.cuda.reset_peak_memory_stats(device)
            sync()
            t0 = time.perf_counter()
            result = texture_mesh(mesh, params, backend=backend, glctx=glctx, progress=lambda *_: sync())
            sync()
            wall_s = time.perf_counter() - t0
            peak = torch.cuda.max_memory_allocated(device) / 2**30 if cuda else None
            target_s, target_gib = TARGETS.get(name, (None, None))
            checks = []
            if not smoke and cuda:
                if target_s is not None:
                    cmp = "<=" if wall_s <= target_s else ">"
                    checks.append(f"{wall_s:.1f} s {cmp} {target_s:.0f} s")
                if target_gib is not None:
                    cmp = "<=" if peak <= target_gib else ">"
                    checks.append(f"{peak:.2f} GiB {cmp} {target_gib:.0f} GiB")
            ok = all("<=" in c for c in checks)
            verdict = "n/a (smoke or not CUDA)"
            if checks:
                verdict = f"{'pass' if ok else 'FAIL'}: {', '.join(checks)}"
            runs.append(
                {
                    "run": name,
                    "params": dataclasses.asdict(params),
                    "latent_texture_size": result.latent_texture_size,
                    "inversion": result.metrics["inversion"],
                    "seconds": {s: round(result.timings.get(s, 0.0), 3) for s in STAGES},
                    "wall_s": round(wall_s, 3),
                    "diffusion_ms_per_step": round(1000 * result.timings["diffuse"] / params.steps, 1),
                    "peak_gpu_gib": None if peak is None else round(peak, 3),
                    "verdict": verdict,
                }
            )
    finally:
        glctx.release()

    print(f"{'run':<13}" + "".join(f"{s:>10}" for s in STAGES) + f"{'wall':>9}{'peak GiB':>10}  verdict")
    for r in runs:
        peak = "-" if r["peak_gpu_gib"] is None else f"{r['peak_gpu_gib']:.2f}"
        row = "".join(f"{r['seconds'][s]:>10.2f}" for s in STAGES)
        print(f"{r['run']:<13}{row}{r['wall_s']:>9.2f}{peak:>10}  {r['verdict']}")
    report = {
        "benchmark": "gpu_sd2_full",
        "smoke": smoke,
        "machine": machine(),
        "gpu": gpu,
        "gl_renderer": glctx.renderer,
        "device": str(device),
        "dtype": dtype_name,
        "parameters": n_params,
        "build_s": round(build_s, 3),
        "weights_gib": weights_gib,
        "runs": runs,
    }
    text = json.dumps(report, indent=2, default=str)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
