"""End-to-end seconds and peak GPU memory of one texturing job with the FULL-SIZE Stable Diffusion 2
depth architecture (UNet, VAE, 23-layer OpenCLIP-H-sized text encoder) with random weights: the same
FLOPs and memory as the real model, no download. The output is noise; this is a timing benchmark only.

Target (one H100, fp16): <= 30 s end to end and <= 12 GiB peak GPU memory (``max_memory_allocated``)
for the paper's defaults on the generated torus: 8 views, 50 DDIM steps, resolution 512, texture 1024,
SH order 1, alpha 0.9, GAN inversion on with its defaults (40 steps, 512 texture). The paper reports
about 5 minutes on an RTX 3090.

One short warm-up job (2 steps, 2 inversion steps; CUDA context, cuDNN / kernel selection) runs first
and is reported separately (``--no-warmup`` skips it). Weights are initialised under
``torch.manual_seed(--seed)``, built directly on the device in fp32 and cast to ``--dtype``.

``--smoke`` exercises the same code path on the CPU with scaled-down widths, 2 views, 2 steps,
resolution 128 and 1 inversion step (seconds, not a measurement).

Usage (GPU host):  python bench/gpu_sd2_full.py [--device cuda] [--steps 50] [--views 8] [--resolution 512]
Smoke (here):      .venv/bin/python bench/gpu_sd2_full.py --smoke
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

from _common import machine

TARGET_S = 30.0
TARGET_GIB = 12.0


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
        prediction_type="v_prediction",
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes on the CPU: exercise the code path only")
    ap.add_argument("--device", default=None, help="default cuda (cpu with --smoke)")
    ap.add_argument("--dtype", choices=("float16", "bfloat16", "float32"), default=None)
    ap.add_argument("--steps", type=int, default=None, help="default 50 (2 with --smoke)")
    ap.add_argument("--views", type=int, default=None, help="default 8 (2 with --smoke)")
    ap.add_argument("--resolution", type=int, default=None, help="default 512 (128 with --smoke)")
    ap.add_argument("--texture-size", type=int, default=1024)
    ap.add_argument("--invert-steps", type=int, default=None, help="default 40 (1 with --smoke)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-warmup", action="store_true")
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

    params = TextureParams(
        prompt="a glazed ceramic donut",
        steps=args.steps or (2 if smoke else 50),
        views=args.views or (2 if smoke else 8),
        resolution=args.resolution or (128 if smoke else 512),
        texture_size=args.texture_size if not smoke else 512,
        sh_order=1,
        alpha=0.9,
        invert=True,
        invert_steps=args.invert_steps if args.invert_steps is not None else (1 if smoke else 40),
        invert_texture_size=128 if smoke else TextureParams.invert_texture_size,
    )

    sync()
    t0 = time.perf_counter()
    backend, n_params = build_backend(device, dtype, args.seed, smoke)
    sync()
    build_s = time.perf_counter() - t0
    build_peak = torch.cuda.max_memory_allocated(device) if cuda else None

    mesh = torus()
    glctx = GLContext.create()
    try:
        warm_s = None
        if not args.no_warmup:
            warm = TextureParams(
                **{**params.__dict__, "steps": 2, "invert_steps": min(2, params.invert_steps)}
            )
            sync()
            t0 = time.perf_counter()
            texture_mesh(mesh, warm, backend=backend, glctx=glctx)
            sync()
            warm_s = time.perf_counter() - t0
        if cuda:
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(device)
        sync()
        t0 = time.perf_counter()
        result = texture_mesh(mesh, params, backend=backend, glctx=glctx, progress=lambda *_: sync())
        sync()
        wall_s = time.perf_counter() - t0
    finally:
        glctx.release()
    peak = torch.cuda.max_memory_allocated(device) if cuda else None
    peak_reserved = torch.cuda.max_memory_reserved(device) if cuda else None

    timings = {s: round(result.timings.get(s, 0.0), 3) for s in STAGES}
    gib = None if peak is None else peak / 2**30
    if smoke:
        verdict = "n/a (smoke run: scaled-down model on the CPU, not a measurement)"
    elif gib is None:
        verdict = "n/a (not on CUDA)"
    else:
        ok_t, ok_m = wall_s <= TARGET_S, gib <= TARGET_GIB
        verdict = (
            f"{'pass' if ok_t and ok_m else 'FAIL'}: {wall_s:.1f} s ({'<=' if ok_t else '>'} "
            f"{TARGET_S:.0f} s), {gib:.2f} GiB ({'<=' if ok_m else '>'} {TARGET_GIB:.0f} GiB)"
        )
    gpu = torch.cuda.get_device_name(device) if cuda else None
    print(
        f"# gpu_sd2_full{' (smoke)' if smoke else ''} on {gpu or device}, {str(dtype).replace('torch.', '')}"
    )
    print("parameters: " + ", ".join(f"{k} {v / 1e6:.1f}M" for k, v in n_params.items()))
    print(f"model build: {build_s:.2f} s" + ("" if warm_s is None else f"; warm-up job: {warm_s:.2f} s"))
    print(f"{'stage':<12} {'seconds':>9}")
    for stage, sec in timings.items():
        print(f"{stage:<12} {sec:>9.3f}")
    print(f"{'total':<12} {sum(result.timings.values()):>9.3f}   (texture_mesh wall {wall_s:.3f} s)")
    print(f"diffusion: {1000 * result.timings['diffuse'] / params.steps:.1f} ms per step")
    if gib is not None:
        print(f"peak GPU memory: {gib:.2f} GiB allocated, {peak_reserved / 2**30:.2f} GiB reserved")
    print(f"verdict: {verdict}")
    print(
        json.dumps(
            {
                "benchmark": "gpu_sd2_full",
                "smoke": smoke,
                "machine": machine(),
                "gpu": gpu,
                "device": str(device),
                "dtype": str(dtype).replace("torch.", ""),
                "parameters": n_params,
                "params": dataclasses.asdict(params),
                "latent_texture_size": result.latent_texture_size,
                "inversion_steps_run": result.metrics["inversion"]["steps_run"],
                "build_s": round(build_s, 3),
                "build_peak_gpu_bytes": build_peak,
                "warmup_s": None if warm_s is None else round(warm_s, 3),
                "seconds": timings,
                "total_s": round(sum(result.timings.values()), 3),
                "wall_s": round(wall_s, 3),
                "peak_gpu_allocated_bytes": peak,
                "peak_gpu_reserved_bytes": peak_reserved,
                "target": {"wall_s": TARGET_S, "peak_gpu_gib": TARGET_GIB},
                "verdict": verdict,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
