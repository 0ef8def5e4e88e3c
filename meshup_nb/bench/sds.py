"""One BSD guidance step (renders -> gradient on the renders), batched vs one UNet call per branch.

A random UNet shaped like the bundled model (block_out_channels (32,64,128), one layer per block,
cross-attention dim 64, 32x32 pixels) and a random token-table text encoder are built here, so the
figures depend on nothing but the code.  For N targets a step runs N + 2 branches (targets, blend,
plain) on batch 8: in one UNet call of 8 (N + 2) images, or in N + 2 calls of 8 (max_batch=8).

``processor_overhead``: the controlled attention processor, blending 3 targets with no mask and no
capture, against diffusers' stock ``AttnProcessor2_0`` on the same recorded inputs of every
attention layer of one 40-row UNet call (``ratio`` = controlled / stock, per row as both see the
same rows), and the same for the whole UNet call (``unet_ratio``).

Why one call of 40 rows is not faster than five of 8 here (torch profiler, one thread, shared
machine): per row, the element-wise ops run 2-3.7x slower in the big call (gelu 3.68x, mul 2.77x,
group_norm 2.39x, silu 2.07x, copies 1.61x) and the convolutions 1.22x; the activations of 8 rows
stay in cache, those of 40 do not.  ``torch.inference_mode`` instead of ``no_grad`` changed a call
by 1.005x (40 rows) / 0.998x (8 rows); ``channels_last`` by 0.930x / 1.069x.  Neither is kept.

``roofline``: the bundled model ("tiny") against this process's dense GEMM speed, on
``resolve_device("auto")``. ``unet``: one single-word UNet call (8 views x 2 branches, target and
null prompt), its FLOPs as ``FlopCounterMode`` counts them (forward, no_grad), median seconds and
GFLOP/s, in float32 and in the low precision the device has natively (bfloat16 on a CPU with
AVX512-BF16/AMX, float16 on CUDA); ``encoder``: the VAE encoder's forward + backward for 8 64 px
views; ``gemm``: a square float32 (and low-precision) matmul's GFLOP/s; ``ratio``: UNet GFLOP/s
over GEMM GFLOP/s; ``step_ratio``: a whole single-word Deformer step's counted FLOPs at GEMM speed
over its measured seconds (1.0: the step runs at GEMM speed, every FLOP in a matmul and nothing
else costs time).
"""
from __future__ import annotations

import statistics
import time

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from meshup_nb.deform import Deformer
from meshup_nb.guidance import (
    AttentionControl,
    BlendedScoreDistillation,
    ControlledAttnProcessor2_0,
    Denoiser,
    GuidanceConfig,
    attention_layers,
    controlled_attention,
)
from meshup_nb.guidance.attention import Segment
from meshup_nb.mesh import icosphere
from meshup_nb.registry import dtype_name, dtype_reason, load_denoiser, native_bfloat16, resolve_device

BATCH = 8
RESOLUTION = 32
TEXT_DIM = 64
TOKENS = 8
PROMPTS = ["a dog", "a turtle", "a cat"]


class _TokenTableEncoder:
    """Text encoder protocol on a random embedding table: one token per word, zero-id padding."""

    def __init__(self, words: list[str], dim: int, length: int):
        self.tokenizer = {w: i + 1 for i, w in enumerate(words)}
        self.embedding = nn.Embedding(len(words) + 1, dim)
        self.length = length

    def __call__(self, prompts: list[str]) -> torch.Tensor:
        ids = torch.zeros(len(prompts), self.length, dtype=torch.long)
        for row, prompt in enumerate(prompts):
            tokens = [self.tokenizer[w] for w in prompt.replace(",", " ").split()][: self.length]
            ids[row, : len(tokens)] = torch.tensor(tokens, dtype=torch.long)
        return self.embedding(ids)


def _denoiser() -> Denoiser:
    from diffusers import DDPMScheduler, UNet2DConditionModel

    torch.manual_seed(0)
    unet = UNet2DConditionModel(
        sample_size=RESOLUTION,
        in_channels=3,
        out_channels=3,
        block_out_channels=(32, 64, 128),
        layers_per_block=1,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "UpBlock2D"),
        cross_attention_dim=TEXT_DIM,
        attention_head_dim=8,
        norm_num_groups=8,
    ).eval().requires_grad_(False)
    words = sorted({w for p in PROMPTS + ["a 3d rendering"] for w in p.split()})
    encoder = _TokenTableEncoder(words, TEXT_DIM, TOKENS)
    encoder.embedding.requires_grad_(False)
    schedule = DDPMScheduler(num_train_timesteps=1000, beta_schedule="squaredcos_cap_v2").alphas_cumprod
    return Denoiser(unet, encoder, schedule, resolution=RESOLUTION, suffix=", a 3d rendering", default_guidance_scale=10.0)


def _step(bsd: BlendedScoreDistillation, images: torch.Tensor, n_targets: int) -> torch.Tensor:
    x = images.clone().requires_grad_(True)
    weights = [0.9 / (n_targets + 1)] * n_targets
    out = bsd(x, PROMPTS[:n_targets], weights, generator=torch.Generator().manual_seed(1))
    out.loss.backward()
    return x.grad


def _time_pair(fns, repeats: int) -> list[float]:
    """Median seconds of each fn; the fns alternate within every repeat so that load changes on a
    shared machine hit both alike (the ratio is the figure that matters)."""
    times = [[] for _ in fns]
    for _ in range(repeats):
        for fn, bucket in zip(fns, times):
            start = time.perf_counter()
            fn()
            bucket.append(time.perf_counter() - start)
    return [statistics.median(bucket) for bucket in times]


def _processor_overhead(den: Denoiser, repeats: int, n_targets: int = 3) -> dict:
    from diffusers.models.attention_processor import AttnProcessor2_0

    unet, rows = den.unet, (n_targets + 2) * BATCH
    g = torch.Generator().manual_seed(2)
    x = torch.randn(rows, 3, RESOLUTION, RESOLUTION, generator=g)
    emb = torch.randn(rows, TOKENS, TEXT_DIM, generator=g)
    branches = [("target", j) for j in range(n_targets)] + [("blend", -1), ("plain", -1)]
    segments = [Segment(role, j, 0, BATCH, i * BATCH) for i, (role, j) in enumerate(branches)]
    control = AttentionControl(n_images=BATCH, weights={j: 0.9 / (n_targets + 1) for j in range(n_targets)})
    modules, kinds = dict(unet.named_modules()), attention_layers(unet)
    inputs, hooks = {}, []
    for name in kinds:
        def record(module, args, kwargs, name=name):
            inputs[name] = (args[0] if args else kwargs["hidden_states"], kwargs.get("encoder_hidden_states"))

        hooks.append(modules[name].register_forward_pre_hook(record, with_kwargs=True))
    if not all(isinstance(p, AttnProcessor2_0) for p in unet.attn_processors.values()):
        raise RuntimeError("the benchmark UNet should run diffusers' stock AttnProcessor2_0 everywhere")
    try:
        with torch.no_grad():
            unet(x, 500, encoder_hidden_states=emb)
    finally:
        for h in hooks:
            h.remove()
    stock, controlled = AttnProcessor2_0(), {n: ControlledAttnProcessor2_0(control, n, k) for n, k in kinds.items()}

    def layers_stock():
        for name, (hs, enc) in inputs.items():
            stock(modules[name], hs, encoder_hidden_states=enc)

    def layers_controlled():
        with control.call(segments, (RESOLUTION, RESOLUTION), persist=False):
            for name, (hs, enc) in inputs.items():
                controlled[name](modules[name], hs, encoder_hidden_states=enc)
        control.finish()

    def unet_stock():
        unet(x, 500, encoder_hidden_states=emb)

    def unet_controlled():
        with controlled_attention(unet, control), control.call(segments, (RESOLUTION, RESOLUTION), persist=False):
            unet(x, 500, encoder_hidden_states=emb)
        control.finish()

    with torch.no_grad():
        layers_stock(), layers_controlled()  # warm-up
        t_stock, t_controlled = _time_pair([layers_stock, layers_controlled], 3 * repeats)
        u_stock, u_controlled = _time_pair([unet_stock, unet_controlled], repeats)
    return {
        "rows": rows,
        "layers": len(inputs),
        "stock_s_per_row": float(f"{t_stock / rows:.4g}"),
        "controlled_s_per_row": float(f"{t_controlled / rows:.4g}"),
        "ratio": round(t_controlled / t_stock, 3),
        "unet_ratio": round(u_controlled / u_stock, 3),
    }


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    elif device.type == "mps":
        torch.mps.synchronize()


def _median_s(fn, repeats: int, device: torch.device) -> float:
    """Median seconds of ``repeats`` calls of fn after one warm-up call."""
    fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _counted_flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def _gflops(flops: int, seconds: float) -> float:
    return float(f"{flops / seconds / 1e9:.4g}")


def _low_precision(device: torch.device) -> torch.dtype | None:
    """The half-width dtype this device computes natively, else None (an emulated one says nothing
    about the hardware)."""
    if device.type == "cuda":
        return torch.float16
    return torch.bfloat16 if device.type == "cpu" and native_bfloat16() else None


def _gemm(n: int, dtype: torch.dtype, repeats: int, device: torch.device) -> float:
    """GFLOP/s of an (n,n) @ (n,n) matmul in ``dtype``."""
    g = torch.Generator().manual_seed(3)
    a, b = (torch.randn(n, n, generator=g).to(device, dtype) for _ in range(2))
    return _gflops(2 * n**3, _median_s(lambda: a @ b, repeats, device))


def _unet_call(den: Denoiser, prompt: str):
    """The UNet call of one single-word guidance step: BATCH views x (target, null prompt), at the
    model's latent size, the embeddings as BSD builds them (``Denoiser.encode``, expanded)."""
    side = den.model_resolution
    x = torch.randn(2 * BATCH, den.unet.config.in_channels, side, side, generator=torch.Generator().manual_seed(4))
    emb = torch.cat([den.encode([prompt]).expand(BATCH, -1, -1), den.encode([""]).expand(BATCH, -1, -1)])

    def call():
        with torch.no_grad():
            den.predict_noise(x, 500, emb)

    return call


def _roofline(quick: bool, repeats: int) -> dict:
    device = resolve_device("auto")
    low = _low_precision(device)
    dtypes = [torch.float32] + ([low] if low is not None else [])
    n = 512 if quick else 2048
    gemm = {dtype_name(d): _gemm(n, d, 3 * repeats, device) for d in dtypes}
    unet, dens = {}, {}
    for d in dtypes:
        dens[d] = load_denoiser("tiny", device=device, dtype=d)
        call = _unet_call(dens[d], "a cube")
        flops = _counted_flops(call)
        seconds = _median_s(call, repeats, device)
        unet[dtype_name(d)] = {"gflop": float(f"{flops / 1e9:.4g}"), "s": float(f"{seconds:.4g}"),
                               "gflops": _gflops(flops, seconds)}
    den = dens[torch.float32]
    images = torch.rand(BATCH, 3, den.resolution, den.resolution, generator=torch.Generator().manual_seed(5))

    def encode_fwd_bwd():
        x = images.to(device).requires_grad_(True)
        den.prepare(x).sum().backward()

    enc_flops = _counted_flops(encode_fwd_bwd)
    enc_s = _median_s(encode_fwd_bwd, repeats, device)
    deformer = Deformer(icosphere(3), ["a cube"], denoiser=den, device=device)
    step_flops = _counted_flops(deformer.step)
    step_s = _median_s(deformer.step, max(2, repeats // 2), device)
    f32 = dtype_name(torch.float32)
    result = {
        "device": str(device),
        "threads": torch.get_num_threads(),
        "cpu": dtype_reason("auto", "cpu"),
        "unet": {"images": 2 * BATCH, "latent_side": den.model_resolution, **unet},
        "encoder": {"views": BATCH, "resolution": den.resolution, "gflop": float(f"{enc_flops / 1e9:.4g}"),
                    "s": float(f"{enc_s:.4g}"), "gflops": _gflops(enc_flops, enc_s)},
        "gemm": {"n": n, **gemm},
        "ratio": float(f"{unet[f32]['gflops'] / gemm[f32]:.4g}"),
        "step": {"gflop": float(f"{step_flops / 1e9:.4g}"), "s": float(f"{step_s:.4g}")},
        "step_ratio": float(f"{step_flops / (gemm[f32] * 1e9) / step_s:.4g}"),
    }
    if low is not None:
        key = {torch.bfloat16: "ratio_bf16", torch.float16: "ratio_fp16"}[low]
        result[key] = float(f"{unet[dtype_name(low)]['gflops'] / gemm[dtype_name(low)]:.4g}")
    return result


def run(quick: bool = False) -> dict:
    repeats = 3 if quick else 7
    den = _denoiser()
    images = torch.rand(BATCH, 3, RESOLUTION, RESOLUTION, generator=torch.Generator().manual_seed(0))
    batched = BlendedScoreDistillation(den, GuidanceConfig())
    per_branch = BlendedScoreDistillation(den, GuidanceConfig(max_batch=BATCH))
    result, worst = {}, 0.0
    for n in (1, 2, 3):
        # warm-up, and a check that both paths compute the same non-zero gradient
        g_batched, g_split = _step(batched, images, n), _step(per_branch, images, n)
        if not g_batched.abs().max() > 0:
            raise RuntimeError(f"BSD gradient is zero for {n} targets; the benchmark would time nothing useful")
        worst = max(worst, float((g_batched - g_split).abs().max() / g_batched.abs().max()))
        t_batched, t_split = _time_pair(
            [lambda n=n: _step(batched, images, n), lambda n=n: _step(per_branch, images, n)], repeats
        )
        result[str(n)] = {
            "batched_s": round(t_batched, 4),
            "per_branch_s": round(t_split, 4),
            "ratio": round(t_split / t_batched, 3),
        }
    return {
        "targets": result,
        "batch": BATCH,
        "resolution": RESOLUTION,
        "repeats": repeats,
        "threads": torch.get_num_threads(),
        "max_rel_grad_diff_batched_vs_split": float(f"{worst:.3g}"),
        "processor_overhead": _processor_overhead(den, repeats),
        "roofline": _roofline(quick, repeats),
    }
