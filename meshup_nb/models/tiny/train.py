"""Regenerate the shape-world data and train the bundled model: ``python -m meshup_nb.models.tiny.train``.

Seeded, with a progress bar, a full checkpoint every ``--ckpt-every`` steps (written atomically) and
``--resume`` to continue, because a good model needs more steps than one sitting. The EMA weights
are exported into the package (fp16 safetensors) every ``--export-every`` steps and at the end.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from meshup_nb.fileio import atomic_path, atomic_write_text
from meshup_nb.models.tiny import (
    CONFIG_PATH,
    PACKAGE_DIR,
    WEIGHTS_PATH,
    TinyModelConfig,
    alphas_cumprod,
    build_text_encoder,
    build_unet,
    read_weights,
)
from meshup_nb.models.tiny.shapes import OBJECT_WORDS, all_specs, shape_mesh
from meshup_nb.models.tiny.text import SUFFIX
from meshup_nb.render import CameraConfig, RenderConfig, render, sample_cameras

DEFAULT_WORKDIR = Path(os.environ.get("MESHUP_TINY_WORKDIR", Path.home() / ".cache" / "meshup_nb" / "tiny_train"))
TRAINING_LOG = PACKAGE_DIR / "training.json"


# ----------------------------------------------------------------------------------------- data
def render_shape_views(
    vertices: np.ndarray,
    faces: np.ndarray,
    n_views: int,
    config: TinyModelConfig,
    generator: torch.Generator,
    raster_res: int = 128,
) -> torch.Tensor:
    """(n_views,3,res,res) float renders of one mesh from the model's camera distribution."""

    V = torch.as_tensor(vertices, dtype=torch.float32)
    Fc = torch.as_tensor(faces, dtype=torch.long)
    camera_config = CameraConfig(
        elevation=config.elevation, azimuth=config.azimuth, distance=config.distance, fov=config.fov
    )
    cameras = sample_cameras(n_views, V, camera_config, generator=generator)
    with torch.no_grad():
        out = render(V, Fc, cameras, RenderConfig(raster_res=raster_res, out_res=config.resolution))
    return out.images


def generate_dataset(
    config: TinyModelConfig, meshes_per_spec: int, views_per_mesh: int, seed: int, workdir: Path
) -> dict[str, np.ndarray]:
    """Render every caption's shape with random proportions; cached by a fingerprint of the inputs.

    Returns images (N,3,R,R) uint8, spec (N,) int index into all_specs().
    """
    shapes_src = (PACKAGE_DIR / "shapes.py").read_bytes()
    key = hashlib.sha256(
        shapes_src + json.dumps([config.resolution, config.fov, config.distance, config.elevation,
                                 meshes_per_spec, views_per_mesh, seed]).encode()
    ).hexdigest()[:16]
    path = workdir / f"data_{key}.npz"
    if path.is_file():
        data = np.load(path)
        return {"images": data["images"], "spec": data["spec"]}
    from tqdm.auto import tqdm

    specs = all_specs()
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    images, spec_ids = [], []
    for _ in tqdm(range(meshes_per_spec), desc="rendering shape world"):
        for s, spec in enumerate(specs):
            jitter = rng.uniform(0.85, 1.15, size=3)
            strength = rng.uniform(0.7, 1.0)
            V, Fc = shape_mesh(spec.word, spec.modifier, jitter=jitter, strength=strength)
            # random rotation about the vertical axis: the camera azimuth covers the rest
            a = rng.uniform(0, 2 * np.pi)
            rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
            imgs = render_shape_views(V @ rot.T, Fc, views_per_mesh, config, generator)
            images.append((imgs.clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy())
            spec_ids.append(np.full(views_per_mesh, s, dtype=np.int64))
    data = {"images": np.concatenate(images), "spec": np.concatenate(spec_ids)}
    with atomic_path(path) as tmp:
        np.savez(tmp, **data)
    return data


def sample_captions(
    spec_ids: np.ndarray, rng: np.random.Generator, dropout: float, modifier_drop: float = 0.3
) -> list[str]:
    """Training captions: `modifier_drop` of the modified shapes lose their modifier (a tall cube is
    still "a cube"), the official suffix is present half the time, and `dropout` of them are the
    null prompt (CFG).

    Each word has a bare spec and one per modifier, so the share of "a WORD" images that are bare is
    1 / (1 + len(MODIFIER_WORDS) * modifier_drop): 53% at 0.3, 87% at 0.05.
    """
    def describe(spec, rng: np.random.Generator) -> str:
        modifier = spec.modifier if (spec.modifier and rng.random() >= modifier_drop) else None
        return f"a {modifier} {spec.word}" if modifier else f"a {spec.word}"

    return caption_batch(spec_ids, all_specs(), rng, dropout, describe)


def caption_batch(spec_ids: np.ndarray, specs: list, rng: np.random.Generator, dropout: float,
                  describe: Callable[[object, np.random.Generator], str]) -> list[str]:
    """One caption per index into ``specs``: the null prompt (CFG) with probability ``dropout``,
    else ``describe(spec, rng)`` (which draws what it leaves out from ``rng``), with the official
    suffix half the time. The draws come in this order, so a seeded run captions exactly alike."""
    captions = []
    for s in spec_ids:
        spec = specs[int(s)]
        if rng.random() < dropout:
            captions.append("")
            continue
        text = describe(spec, rng)
        captions.append(text + SUFFIX if rng.random() < 0.5 else text)
    return captions


# ------------------------------------------------------------------------------------ training
def parse_oversample(items: list[str]) -> dict[str, float]:
    """``["cone=2", "pyramid=1.5"]`` -> ``{"cone": 2.0, "pyramid": 1.5}``, checked against the words."""
    factors = {}
    for item in items:
        word, sep, value = item.partition("=")
        if not sep or word not in OBJECT_WORDS:
            raise ValueError(f"--oversample {item!r}: expected WORD=FACTOR with WORD one of {list(OBJECT_WORDS)}")
        try:
            factor = float(value)
        except ValueError:
            factor = -1.0
        if not factor > 0:
            raise ValueError(f"--oversample {item!r}: FACTOR must be a positive number, e.g. {word}=2")
        factors[word] = factor
    return factors


def image_probabilities(spec_ids: np.ndarray, factors: dict[str, float]) -> np.ndarray | None:
    """Per-image sampling probabilities (N,) that draw each word's images `factors[word]` times as
    often as the others; None (uniform) when nothing is oversampled."""
    if not factors:
        return None
    specs = all_specs()
    per_spec = np.array([factors.get(spec.word, 1.0) for spec in specs])
    weights = per_spec[spec_ids]
    return weights / weights.sum()


def _lr_at(step: int, base: float, warmup: int, total: int) -> float:
    if step < warmup:
        return base * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return base * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress)))


def export_weights(ema_unet, ema_text, config: TinyModelConfig, meta: dict, path: Path = WEIGHTS_PATH) -> None:
    """Write the EMA weights as fp16 safetensors into the package, atomically."""
    from safetensors.torch import save_file

    state = {f"unet.{k}": v.detach().half().contiguous() for k, v in ema_unet.state_dict().items()}
    state.update({f"text_encoder.{k}": v.detach().half().contiguous() for k, v in ema_text.state_dict().items()})
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata={k: str(v) for k, v in meta.items()})
    config.save(CONFIG_PATH)
    atomic_write_text(TRAINING_LOG, json.dumps(meta, indent=2) + "\n")


def train(args: argparse.Namespace) -> None:
    from tqdm.auto import tqdm

    torch.manual_seed(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    config = TinyModelConfig()
    data = generate_dataset(config, args.meshes_per_spec, args.views_per_mesh, args.seed, workdir)
    images = torch.from_numpy(data["images"])
    spec_ids = data["spec"]
    n = len(spec_ids)
    probabilities = image_probabilities(spec_ids, parse_oversample(args.oversample))

    unet, text = build_unet(config), build_text_encoder(config)
    unet = unet.to(memory_format=torch.channels_last)  # 0.86 vs 1.15 s/step at batch 32 (measured here)
    ema_unet, ema_text = build_unet(config), build_text_encoder(config)
    ema_unet.load_state_dict(unet.state_dict())
    ema_text.load_state_dict(text.state_dict())
    for m in (ema_unet, ema_text):
        m.requires_grad_(False).eval()
    params = list(unet.parameters()) + list(text.parameters())
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=1e-2)
    acp = alphas_cumprod(config)
    rng = np.random.default_rng(args.seed)
    step, elapsed, losses = 0, 0.0, []

    ckpt_path = workdir / "checkpoint.pt"
    if args.resume and ckpt_path.is_file():
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        unet.load_state_dict(state["unet"])
        text.load_state_dict(state["text"])
        ema_unet.load_state_dict(state["ema_unet"])
        ema_text.load_state_dict(state["ema_text"])
        opt.load_state_dict(state["opt"])
        rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"])
        step, elapsed, losses = state["step"], state["elapsed"], state["losses"]
        print(f"resumed from {ckpt_path} at step {step}")
    elif args.resume and WEIGHTS_PATH.is_file() and TRAINING_LOG.is_file():
        # A fresh machine has no checkpoint: warm-start from the shipped EMA weights (the optimiser
        # state is lost, so the first steps after warm-up re-estimate Adam's moments).
        shipped = read_weights(WEIGHTS_PATH)
        for prefix, modules in (("unet.", (unet, ema_unet)), ("text_encoder.", (text, ema_text))):
            part = {k[len(prefix):]: v.float() for k, v in shipped.items() if k.startswith(prefix)}
            for module in modules:
                module.load_state_dict(part)
        log = json.loads(TRAINING_LOG.read_text())
        step, elapsed = int(log["steps"]), float(log["train_seconds"])
        print(f"no checkpoint at {ckpt_path}; warm-started from the shipped weights at step {step}")
    elif args.resume:
        print(f"no checkpoint at {ckpt_path}; starting from scratch")

    def checkpoint() -> None:
        with atomic_path(ckpt_path) as tmp:
            torch.save(dict(unet=unet.state_dict(), text=text.state_dict(), ema_unet=ema_unet.state_dict(),
                            ema_text=ema_text.state_dict(), opt=opt.state_dict(), numpy_rng=rng.bit_generator.state,
                            torch_rng=torch.get_rng_state(), step=step, elapsed=elapsed, losses=losses), tmp)

    def export() -> None:
        recent = losses[-200:]
        meta = dict(steps=step, train_seconds=round(elapsed, 1), batch=args.batch, lr=args.lr,
                    ema=args.ema, cond_dropout=args.dropout, modifier_drop=args.modifier_drop, images=n,
                    oversample=args.oversample,
                    loss_recent=round(float(np.mean(recent)), 5) if recent else None)
        export_weights(ema_unet, ema_text, config, meta)

    unet.train()
    text.train()
    bar = tqdm(total=args.steps, initial=step, desc="training tiny model")
    while step < args.steps:
        t0 = time.perf_counter()
        if probabilities is None:
            idx = rng.integers(0, n, size=args.batch)
        else:
            idx = rng.choice(n, size=args.batch, p=probabilities)
        x0 = images[idx].float() / 127.5 - 1.0
        if rng.random() < 0.5:
            x0 = x0.flip(-1)
        x0 = x0.contiguous(memory_format=torch.channels_last)
        captions = sample_captions(spec_ids[idx], rng, args.dropout, args.modifier_drop)
        t = torch.from_numpy(rng.integers(0, config.num_train_timesteps, size=args.batch))
        noise = torch.randn_like(x0)
        a = acp[t].view(-1, 1, 1, 1)
        x_t = a.sqrt() * x0 + (1 - a).sqrt() * noise
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, args.lr, args.warmup, args.steps)
        emb = text(captions)
        pred = unet(x_t, t, encoder_hidden_states=emb).sample
        loss = F.mse_loss(pred, noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        with torch.no_grad():
            for ema, live in ((ema_unet, unet), (ema_text, text)):
                for pe, pl in zip(ema.parameters(), live.parameters()):
                    pe.lerp_(pl, 1.0 - args.ema)
        step += 1
        elapsed += time.perf_counter() - t0
        losses.append(loss.item())
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(losses[-100:]):.4f}")
        if step % args.ckpt_every == 0 or step == args.steps:
            checkpoint()
        if step % args.export_every == 0 or step == args.steps:
            export()
    bar.close()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--steps", type=int, default=10000, help="total steps (>= 8k recommended)")
    p.add_argument("--batch", type=int, default=32)  # the feasibility run here
    p.add_argument("--lr", type=float, default=4e-4)  # AdamW, the feasibility run here
    p.add_argument("--warmup", type=int, default=200)  # warm-up steps of the feasibility run here
    p.add_argument("--ema", type=float, default=0.999)  # EMA samples clearly better than the raw weights (measured here)
    p.add_argument("--dropout", type=float, default=0.12)  # CFG condition dropout (12%, the feasibility run here)
    p.add_argument("--modifier-drop", type=float, default=0.3,
                   help="share of modified shapes captioned by the bare word; lower makes 'a cube' "
                        "mean the plain cube")
    p.add_argument("--meshes-per-spec", type=int, default=40)
    p.add_argument("--views-per-mesh", type=int, default=12)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--ckpt-every", type=int, default=250)
    p.add_argument("--export-every", type=int, default=500)
    p.add_argument("--workdir", default=str(DEFAULT_WORKDIR))
    p.add_argument("--resume", action="store_true")
    p.add_argument("--oversample", action="append", default=[], metavar="WORD=FACTOR",
                   help="draw WORD's images FACTOR times as often (repeatable), e.g. for words the "
                        "samples confuse")
    args = p.parse_args(argv)
    if not 0.0 <= args.modifier_drop <= 1.0:
        p.error(f"--modifier-drop {args.modifier_drop}: must be a probability in [0, 1], e.g. 0.05")
    train(args)


if __name__ == "__main__":
    main()
