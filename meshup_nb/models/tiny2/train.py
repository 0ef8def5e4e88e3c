"""Train the second-generation bundled model: ``python -m meshup_nb.models.tiny2.train --out DIR``.

Three stages, all in one seeded, resumable run: render the shape world (cached in DIR), train the
autoencoder for ``--vae-steps``, encode every render to a latent once, then train the UNet and text
encoder on the latents for ``--steps``. A full checkpoint (DIR/checkpoint.pt, written atomically)
every ``--ckpt-every`` steps; ``--resume`` continues from it exactly (same batches, same noise), and
``--steps`` can be raised on a resume because the learning rate is constant after warm-up.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from meshup_nb.fileio import atomic_path
from meshup_nb.models.tiny import alphas_cumprod
from meshup_nb.models.tiny.train import caption_batch, render_shape_views
from meshup_nb.models.tiny2 import PACKAGE_DIR, Tiny2Config, build_text_encoder, build_unet, build_vae
from meshup_nb.models.tiny2.shapes import ATTACHMENT_PLACES, ATTACHMENT_WORDS, Shape2Spec, all_specs, shape_mesh

DEFAULT_OUT = Path(os.environ.get("MESHUP_TINY2_OUT", "runs/tiny2"))  # relative to the working folder
BARE_SHARE = 0.4  # share of meshes with no attachment, so that "a cube" mostly means the bare body


# ----------------------------------------------------------------------------------------- data
def sample_spec(rng: np.random.Generator) -> Shape2Spec:
    """A random shape: uniform word and modifier (as today), bare with probability BARE_SHARE, else
    one of the attachments at one of its places, uniformly."""
    specs = all_specs()
    word = specs[int(rng.integers(len(specs)))].word
    modifier = [None, "tall", "flat", "twisted"][int(rng.integers(4))]
    if rng.random() < BARE_SHARE:
        return Shape2Spec(word, modifier)
    options = [(a, p) for a in ATTACHMENT_WORDS for p in ATTACHMENT_PLACES[a]]
    attachment, place = options[int(rng.integers(len(options)))]
    return Shape2Spec(word, modifier, attachment, place)


def generate_dataset(config: Tiny2Config, meshes: int, views_per_mesh: int, seed: int, workdir: Path,
                     progress: bool = True) -> dict[str, np.ndarray]:
    """Render `meshes` random shapes from `views_per_mesh` cameras each; cached in `workdir` by a
    fingerprint of the shape code and every input.

    Returns images (N,3,R,R) uint8 and spec (N,) int index into all_specs().
    """
    src = b"".join((PACKAGE_DIR / f).read_bytes() for f in ("shapes.py",))
    src += (PACKAGE_DIR.parent / "tiny" / "shapes.py").read_bytes()
    key = hashlib.sha256(src + json.dumps([config.resolution, config.fov, config.distance, config.elevation,
                                           config.azimuth, meshes, views_per_mesh, seed]).encode()).hexdigest()[:16]
    path = workdir / f"data_{key}.npz"
    if path.is_file():
        data = np.load(path)
        return {"images": data["images"], "spec": data["spec"]}
    specs = all_specs()
    index = {s: i for i, s in enumerate(specs)}
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    images, spec_ids = [], []
    t0 = time.perf_counter()
    for m in range(meshes):
        spec = sample_spec(rng)
        jitter = rng.uniform(0.85, 1.15, size=3)  # today's proportions
        strength = rng.uniform(0.7, 1.0)
        V, Fc = shape_mesh(spec, jitter=jitter, strength=strength, rng=rng)
        a = rng.uniform(0, 2 * np.pi)  # a turn about the vertical axis: the camera azimuth covers the rest
        rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        imgs = render_shape_views(V @ rot.T, Fc, views_per_mesh, config, generator)
        images.append((imgs.clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy())
        spec_ids.append(np.full(views_per_mesh, index[spec], dtype=np.int64))
        if progress and (m + 1) % 500 == 0:
            print(f"rendered {m + 1}/{meshes} meshes ({time.perf_counter() - t0:.0f} s)", flush=True)
    # C order: the renders come channels-last, and a cached copy loads C-ordered, so without this a
    # resumed run would take another convolution path and drift from an uninterrupted one
    data = {"images": np.ascontiguousarray(np.concatenate(images)), "spec": np.concatenate(spec_ids)}
    workdir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **data)
    tmp.replace(path)
    return data


def sample_captions(spec_ids: np.ndarray, rng: np.random.Generator, dropout: float, modifier_drop: float,
                    attachment_drop: float) -> list[str]:
    """Training captions: `modifier_drop` of the modified bodies lose their modifier and
    `attachment_drop` of the attachments go unmentioned (a cube with a bump is still "a cube"), the
    official suffix is present half the time, and `dropout` of them are the null prompt (CFG)."""
    def describe(spec: Shape2Spec, rng: np.random.Generator) -> str:
        modifier = spec.modifier if (spec.modifier and rng.random() >= modifier_drop) else None
        attachment, place = spec.attachment, spec.place
        if attachment is not None and rng.random() < attachment_drop:
            attachment, place = None, None
        return Shape2Spec(spec.word, modifier, attachment, place).caption()

    return caption_batch(spec_ids, all_specs(), rng, dropout, describe)


# ------------------------------------------------------------------------------------ training
def _lr(step: int, base: float, warmup: int) -> float:
    """Linear warm-up, then constant: the schedule does not depend on the total, so a resumed run
    can be extended (a decay for the last steps can be added on a resume with a lower --lr)."""
    return base * min(1.0, (step + 1) / max(1, warmup))


def _ema_decay(step: int, ceiling: float) -> float:
    """EMA decay ramped up from 0 (the usual (1 + n) / (10 + n) warm-up), so a short run's EMA is
    not dominated by its initialisation."""
    return min(ceiling, (1.0 + step) / (10.0 + step))


def encode_latents(vae, images: torch.Tensor, batch: int = 64) -> torch.Tensor:
    """Posterior means (N,C,h,w) float32 of uint8 renders (N,3,R,R), unscaled."""
    out = []
    with torch.no_grad():
        for i in range(0, len(images), batch):
            x = images[i:i + batch].float() / 127.5 - 1.0
            out.append(vae.encode(x).latent_dist.mean)
    return torch.cat(out)


class Trainer:
    """The whole run's state; ``run()`` advances it to the requested steps, checkpointing."""

    def __init__(self, args: argparse.Namespace, config: Tiny2Config | None = None):
        self.args = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ckpt_path = self.out / "checkpoint.pt"
        torch.manual_seed(args.seed)
        state = None
        if args.resume and self.ckpt_path.is_file():
            state = torch.load(self.ckpt_path, map_location="cpu", weights_only=False)
            config = Tiny2Config.from_dict(state["config"])  # the run's own architecture
        elif args.resume:
            print(f"no checkpoint at {self.ckpt_path}; starting from scratch", flush=True)
        self.config = config or Tiny2Config()
        t0 = time.perf_counter()
        data = generate_dataset(self.config, args.meshes, args.views_per_mesh, args.seed, self.out)
        data_seconds = time.perf_counter() - t0
        self.images = torch.from_numpy(data["images"])
        self.spec_ids = data["spec"]
        self.vae = build_vae(self.config)
        self.vae_opt = torch.optim.AdamW(self.vae.parameters(), lr=args.vae_lr, weight_decay=0.0)
        self.unet, self.text = build_unet(self.config), build_text_encoder(self.config)
        self.ema_unet, self.ema_text = build_unet(self.config), build_text_encoder(self.config)
        self.ema_unet.load_state_dict(self.unet.state_dict())
        self.ema_text.load_state_dict(self.text.state_dict())
        for m in (self.ema_unet, self.ema_text):
            m.requires_grad_(False).eval()
        self.params = list(self.unet.parameters()) + list(self.text.parameters())
        self.opt = torch.optim.AdamW(self.params, lr=args.lr, weight_decay=1e-2)
        self.acp = alphas_cumprod(self.config)
        self.rng = np.random.default_rng(args.seed)
        self.noise_gen = torch.Generator().manual_seed(args.seed + 1)
        self.stage, self.vae_step, self.step = "vae", 0, 0
        self.elapsed = {"data": 0.0, "vae": 0.0, "latents": 0.0, "unet": 0.0}
        self.losses = {"vae": [], "unet": []}
        self.latents: torch.Tensor | None = None
        self.elapsed["data"] += data_seconds
        if state is not None:
            self._load(state)
            print(f"resumed from {self.ckpt_path}: stage {self.stage}, vae step {self.vae_step}, "
                  f"unet step {self.step}", flush=True)
        elif getattr(args, "from_autoencoder", None):
            self._adopt_autoencoder(Path(args.from_autoencoder))

    def _adopt_autoencoder(self, run: Path) -> None:
        """Start the UNet stage on another run's trained autoencoder and latents, so a new UNet
        architecture does not pay the autoencoder's training and encoding again."""
        source = run / "checkpoint.pt"
        state = torch.load(source, map_location="cpu", weights_only=False, mmap=True)
        if state.get("stage") != "unet":
            raise ValueError(f"--from-autoencoder {run}: that run is at stage {state.get('stage')!r}; "
                             f"its autoencoder is not frozen yet, so train it past --vae-steps first")
        theirs = Tiny2Config.from_dict(state["config"])
        for key in ("resolution", "vae_block_out_channels", "vae_layers_per_block", "latent_channels",
                    "vae_norm_num_groups"):
            if getattr(theirs, key) != getattr(self.config, key):
                raise ValueError(f"--from-autoencoder {run}: its {key} is {getattr(theirs, key)}, this run's "
                                 f"{getattr(self.config, key)}; the autoencoders must match")
        if (state["args"]["seed"], state["args"]["meshes"], state["args"]["views_per_mesh"]) != (
                self.args.seed, self.args.meshes, self.args.views_per_mesh):
            raise ValueError(f"--from-autoencoder {run}: its latents encode another data set; use the same "
                             f"--seed, --meshes and --views-per-mesh")
        self.vae.load_state_dict(state["vae"])
        self.config.scaling_factor = theirs.scaling_factor
        self.vae.register_to_config(scaling_factor=theirs.scaling_factor)
        self.vae.eval().requires_grad_(False)
        self.latents = torch.load(run / "latents.pt", weights_only=True)
        shutil.copyfile(run / "latents.pt", self.out / "latents.pt")
        self.stage, self.vae_step = "unet", state["vae_step"]
        for key in ("vae", "latents"):
            self.elapsed[key] = state["elapsed"][key]
        self.losses["vae"] = list(state["losses"]["vae"])
        print(f"adopted the autoencoder of {source} (vae step {self.vae_step}, scaling factor "
              f"{theirs.scaling_factor:.4f})", flush=True)
        self.checkpoint()

    # ---- state ----------------------------------------------------------------------------------
    def _load(self, s: dict) -> None:
        self.vae.load_state_dict(s["vae"])
        self.vae_opt.load_state_dict(s["vae_opt"])
        for name in ("unet", "text", "ema_unet", "ema_text"):
            getattr(self, name).load_state_dict(s[name])
        self.opt.load_state_dict(s["opt"])
        self.rng.bit_generator.state = s["numpy_rng"]
        torch.set_rng_state(s["torch_rng"])
        self.noise_gen.set_state(s["noise_rng"])
        self.stage, self.vae_step, self.step = s["stage"], s["vae_step"], s["step"]
        self.elapsed, self.losses = s["elapsed"], s["losses"]
        if self.stage == "unet":
            self.latents = torch.load(self.out / "latents.pt", weights_only=True)

    def checkpoint(self) -> None:
        state = dict(
            config=self.config.to_dict(), stage=self.stage, vae_step=self.vae_step, step=self.step,
            vae=self.vae.state_dict(), vae_opt=self.vae_opt.state_dict(), unet=self.unet.state_dict(),
            text=self.text.state_dict(), ema_unet=self.ema_unet.state_dict(), ema_text=self.ema_text.state_dict(),
            opt=self.opt.state_dict(), numpy_rng=self.rng.bit_generator.state, torch_rng=torch.get_rng_state(),
            noise_rng=self.noise_gen.get_state(), elapsed=self.elapsed, losses=self.losses,
            args={k: v for k, v in vars(self.args).items()},
        )
        with atomic_path(self.ckpt_path) as tmp:
            torch.save(state, tmp)
        recent = self.losses["unet"][-200:] or self.losses["vae"][-200:]
        log = dict(stage=self.stage, vae_step=self.vae_step, step=self.step,
                   seconds={k: round(v, 1) for k, v in self.elapsed.items()},
                   loss_recent=round(float(np.mean(recent)), 5) if recent else None,
                   scaling_factor=self.config.scaling_factor)
        (self.out / "progress.json").write_text(json.dumps(log, indent=2) + "\n")

    def _finish_step(self, stage: str, step: int, total: int, loss: torch.Tensor, t0: float) -> None:
        """Book a finished step of ``stage`` ("vae" | "unet"): its seconds since ``t0`` and loss, the
        log line every ``log_every`` steps, and the checkpoint every ``ckpt_every`` and at the end."""
        self.elapsed[stage] += time.perf_counter() - t0
        self.losses[stage].append(loss.item())
        if step % self.args.log_every == 0 or step == total:
            print(f"{stage} step {step}/{total} loss {np.mean(self.losses[stage][-self.args.log_every:]):.5f} "
                  f"({self.elapsed[stage] / max(1, step):.2f} s/step)", flush=True)
        if step % self.args.ckpt_every == 0 or step == total:
            self.checkpoint()

    # ---- stages ---------------------------------------------------------------------------------
    def train_vae(self) -> None:
        a = self.args
        self.vae.train()
        n = len(self.spec_ids)
        while self.vae_step < a.vae_steps:
            t0 = time.perf_counter()
            idx = self.rng.integers(0, n, size=a.vae_batch)
            x = self.images[idx].float() / 127.5 - 1.0
            for group in self.vae_opt.param_groups:
                group["lr"] = _lr(self.vae_step, a.vae_lr, a.vae_warmup)
            posterior = self.vae.encode(x).latent_dist
            z = posterior.mean + posterior.std * torch.randn(posterior.mean.shape, generator=self.noise_gen)
            recon = self.vae.decode(z).sample
            # L1 keeps edges sharper than L2; the KL weight is Stable Diffusion's KL-f8 autoencoder's
            loss = F.l1_loss(recon, x) + a.kl_weight * posterior.kl().mean()
            self.vae_opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.vae.parameters(), 1.0)
            self.vae_opt.step()
            self.vae_step += 1
            self._finish_step("vae", self.vae_step, a.vae_steps, loss, t0)

    def to_unet_stage(self) -> None:
        """Freeze the autoencoder, encode every render once and fix the latent scale."""
        t0 = time.perf_counter()
        self.vae.eval().requires_grad_(False)
        latents = encode_latents(self.vae, self.images)
        scale = float(1.0 / latents.std())
        self.config.scaling_factor = scale
        self.vae.register_to_config(scaling_factor=scale)
        self.latents = latents * scale
        tmp = self.out / "latents.pt.tmp"
        torch.save(self.latents, tmp)
        os.replace(tmp, self.out / "latents.pt")
        self.stage = "unet"
        self.elapsed["latents"] += time.perf_counter() - t0
        print(f"encoded {len(latents)} renders to latents {tuple(latents.shape[1:])}, scaling factor "
              f"{scale:.4f}", flush=True)
        self.checkpoint()

    def train_unet(self) -> None:
        a = self.args
        self.vae.eval().requires_grad_(False)
        self.unet.train()
        self.text.train()
        n = len(self.spec_ids)
        while self.step < a.steps:
            t0 = time.perf_counter()
            idx = self.rng.integers(0, n, size=a.batch)
            x0 = self.latents[idx]
            captions = sample_captions(self.spec_ids[idx], self.rng, a.dropout, a.modifier_drop, a.attachment_drop)
            t = torch.from_numpy(self.rng.integers(0, self.config.num_train_timesteps, size=a.batch))
            noise = torch.randn(x0.shape, generator=self.noise_gen)
            abar = self.acp[t].view(-1, 1, 1, 1)
            x_t = abar.sqrt() * x0 + (1 - abar).sqrt() * noise
            for group in self.opt.param_groups:
                group["lr"] = _lr(self.step, a.lr, a.warmup)
            pred = self.unet(x_t, t, encoder_hidden_states=self.text(captions)).sample
            loss = F.mse_loss(pred, noise)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.params, 1.0)
            self.opt.step()
            decay = _ema_decay(self.step, a.ema)
            with torch.no_grad():
                for ema, live in ((self.ema_unet, self.unet), (self.ema_text, self.text)):
                    for pe, pl in zip(ema.parameters(), live.parameters()):
                        pe.lerp_(pl, 1.0 - decay)
            self.step += 1
            self._finish_step("unet", self.step, a.steps, loss, t0)

    def run(self) -> None:
        if self.stage == "vae":
            self.train_vae()
            if self.args.steps > 0:
                self.to_unet_stage()
        elif self.args.vae_steps != self.vae_step:
            print(f"the autoencoder is frozen at step {self.vae_step}; --vae-steps {self.args.vae_steps} "
                  f"is ignored", flush=True)
        if self.stage == "unet":
            self.train_unet()


# Training settings: on --resume, any not given on the command line come from the checkpoint, so
# `--out DIR --resume` alone continues a run exactly. Each default's source is in the comment.
DEFAULTS = dict(
    seed=0,
    meshes=3000,  # 12,000 renders at 4 views: today's model had 15,360 at 32 px
    views_per_mesh=4,
    vae_steps=600,  # the probe's share of one CPU hour (MODEL_CARD.md)
    vae_batch=16,
    vae_lr=1e-3,
    vae_warmup=50,
    kl_weight=1e-6,  # Stable Diffusion's KL-f8 autoencoder
    steps=20000,  # total UNet steps; can be raised on --resume
    batch=32,  # today's model
    lr=4e-4,  # today's model
    warmup=200,  # today's model
    ema=0.999,  # today's model
    dropout=0.12,  # today's model (CFG condition dropout)
    # every modified body's caption names its modifier: with tiny-v1's 0.3, "a capsule" also covered
    # flat capsules and mesh SDS from a sphere stalled; the shipped weights trained their last
    # 5,400 steps at 0 and reached the capsule (MODEL_CARD.md, "Third run")
    modifier_drop=0.0,
    attachment_drop=0.05,  # as rare as possible while "a cube" stays robust to a small bump
    ckpt_every=50,  # ~2 minutes of UNet steps on one thread
    log_every=25,
)
DATA_KEYS = ("seed", "meshes", "views_per_mesh")  # what the rendered data set depends on


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", default=str(DEFAULT_OUT), help="checkpoint, data cache and log directory")
    p.add_argument("--resume", action="store_true",
                   help="continue DIR/checkpoint.pt; settings not given come from the checkpoint")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--from-autoencoder", default=None, metavar="RUN_DIR",
                   help="start the UNet stage on RUN_DIR's frozen autoencoder and latents (same data settings)")
    p.add_argument("--unet-channels", default=None,
                   help="UNet block channels for a new run, comma-separated (default: Tiny2Config's)")
    p.add_argument("--unet-heads", default=None,
                   help="attention heads per UNet level for a new run, comma-separated (default: Tiny2Config's)")
    help_text = dict(meshes="random shapes rendered for the data set", steps="total UNet steps",
                     attachment_drop="share of attachments left out of the caption")
    for key, value in DEFAULTS.items():
        p.add_argument("--" + key.replace("_", "-"), type=type(value), default=None,
                       help=f"{help_text.get(key, '')} (default {value})".strip())
    return p


def resolve_settings(args: argparse.Namespace, saved: dict | None) -> argparse.Namespace:
    """Fill unset settings from the checkpoint's (`saved`, on resume) or DEFAULTS; refuse a change of
    the data set's settings on resume, since that would silently train on other renders."""
    out = argparse.Namespace(**vars(args))
    for key, value in DEFAULTS.items():
        given = getattr(args, key)
        old = saved.get(key, value) if saved is not None else None
        if saved is not None and key in DATA_KEYS and given is not None and given != old:
            raise ValueError(
                f"--{key.replace('_', '-')} {given}: the run in {args.out} was rendered with {old}; "
                f"resume without it, or start a new run in another --out directory")
        setattr(out, key, given if given is not None else (old if saved is not None else value))
    return out


def main(argv: list[str] | None = None, config: Tiny2Config | None = None) -> Trainer:
    p = parser()
    args = p.parse_args(argv)
    ckpt = Path(args.out) / "checkpoint.pt"
    saved = None
    if args.resume and ckpt.is_file():
        saved = torch.load(ckpt, map_location="cpu", weights_only=False, mmap=True)["args"]
    try:
        args = resolve_settings(args, saved)
    except ValueError as exc:
        p.error(str(exc))
    for name in ("modifier_drop", "attachment_drop", "dropout"):
        value = getattr(args, name)
        if not 0.0 <= value <= 1.0:
            p.error(f"--{name.replace('_', '-')} {value}: must be a probability in [0, 1]")
    if args.threads:
        torch.set_num_threads(args.threads)
    if not (args.resume and ckpt.is_file()):
        changes = {}
        if args.unet_channels:
            changes["unet_block_out_channels"] = tuple(int(c) for c in args.unet_channels.split(","))
        if args.unet_heads:
            changes["attention_head_dim"] = tuple(int(h) for h in args.unet_heads.split(","))
        if changes:
            config = dataclasses.replace(config or Tiny2Config(), **changes)
    trainer = Trainer(args, config)
    trainer.run()
    return trainer


if __name__ == "__main__":
    main()
