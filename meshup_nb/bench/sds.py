"""One BSD guidance step (renders -> gradient on the renders), batched vs one UNet call per branch.

A random UNet shaped like the bundled model (block_out_channels (32,64,128), one layer per block,
cross-attention dim 64, 32x32 pixels) and a random token-table text encoder are built here, so the
figures depend on nothing but the code.  For N targets a step runs N + 2 branches (targets, blend,
plain) on batch 8: in one UNet call of 8 (N + 2) images, or in N + 2 calls of 8 (max_batch=8).
"""
from __future__ import annotations

import statistics
import time

import torch
from torch import nn

from meshup_nb.guidance import BlendedScoreDistillation, Denoiser, GuidanceConfig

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
            [lambda: _step(batched, images, n), lambda: _step(per_branch, images, n)], repeats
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
    }
