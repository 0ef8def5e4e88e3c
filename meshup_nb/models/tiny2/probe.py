"""Measure a tiny2 training checkpoint beside today's bundled model:
``python -m meshup_nb.models.tiny2.probe --checkpoint runs/tiny2/checkpoint.pt --json``.

Both models get the same figures, computed the same way: attention_locality (issue 18), free-image
SDS consistency and DDIM sample consistency scored by today's shape classifier (64 px images are
area-averaged to its 32 px), and for tiny2 the autoencoder's reconstruction error on held-out
renders. ``--figures DIR`` writes the SDS images of both models and tiny2's samples as PNGs.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def autoencoder_error(denoiser, n: int = 64, seed: int = 303) -> tuple[float, torch.Tensor]:
    """Mean absolute reconstruction error in [0,1] units of `n` fresh shape-world renders, and the
    renders beside their reconstructions (2n,3,R,R), pairs interleaved."""
    import tempfile

    from meshup_nb.models.tiny2 import Tiny2Config
    from meshup_nb.models.tiny2.train import generate_dataset

    config = Tiny2Config(resolution=denoiser.resolution)
    with tempfile.TemporaryDirectory() as tmp:
        data = generate_dataset(config, max(1, n // 4), 4, seed, Path(tmp), progress=False)
    x = torch.from_numpy(data["images"]).float() / 255.0
    with torch.no_grad():
        z = denoiser.prepare(x)
        vae = denoiser.vae
        recon = (vae.decode(z / vae.config.scaling_factor).sample + 1) / 2
    recon = recon.clamp(0, 1)
    return float((recon - x).abs().mean()), torch.stack([x, recon], 1).flatten(0, 1)


def measure(denoiser, clf, *, sds_per_word: int, sds_steps: int, sample_guidance: float | None,
            timesteps=(200, 500, 800), n_views: int = 8) -> tuple[dict, dict]:
    """(figures, images) of one Denoiser; sample_guidance None skips the DDIM samples."""
    from meshup_nb.models.tiny.evaluate import ddim_sample
    from meshup_nb.models.tiny2.evaluate import attention_locality, sample_consistency, sds_consistency

    out, images = {}, {}
    t0 = time.perf_counter()
    out.update(attention_locality(denoiser, timesteps=timesteps, n_views=n_views))
    out["locality_seconds"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    out["sds_image_consistency"], images["sds"] = sds_consistency(denoiser, clf, per_word=sds_per_word, steps=sds_steps)
    out["sds_guidance"] = denoiser.default_guidance_scale
    out["sds_seconds"] = round(time.perf_counter() - t0, 1)
    if sample_guidance is not None:
        out["sample_consistency"] = sample_consistency(denoiser, clf, sample_guidance, per_word=4)
        out["sample_guidance"] = sample_guidance
        from meshup_nb.models.tiny.shapes import OBJECT_WORDS

        images["samples"] = ddim_sample(denoiser, [f"a {w}" for w in OBJECT_WORDS], sample_guidance, seed=1)
    if denoiser.latent:
        err, images["autoencoder"] = autoencoder_error(denoiser)
        out["autoencoder_l1"] = round(err, 4)
    return out, images


def _save(images: torch.Tensor, path: Path, cols: int) -> None:
    from meshup_nb.models.tiny.card import image_grid

    rows = len(images) // cols
    image_grid(images[: rows * cols], rows).save(path)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--quick", action="store_true", help="a smoke run: tiny settings, meaningless figures")
    p.add_argument("--sds-per-word", type=int, default=2)
    p.add_argument("--sds-steps", type=int, default=150)
    p.add_argument("--no-today", action="store_true", help="measure the checkpoint only")
    p.add_argument("--figures", default=None, help="directory for the PNGs")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    from meshup_nb.guidance import load_denoiser
    from meshup_nb.models.tiny.train import TRAINING_LOG
    from meshup_nb.models.tiny2 import Tiny2Config, load_checkpoint_denoiser
    from meshup_nb.models.tiny2.evaluate import classifier

    t0 = time.perf_counter()
    clf, acc = classifier(quick=args.quick)
    kw = dict(sds_per_word=1 if args.quick else args.sds_per_word, sds_steps=5 if args.quick else args.sds_steps)
    if args.quick:
        kw.update(timesteps=(500,), n_views=2)
    new = load_checkpoint_denoiser(args.checkpoint)
    result = dict(classifier_acc=round(acc, 4), settings=dict(kw, quick=args.quick))
    result["tiny2"], new_images = measure(new, clf, sample_guidance=Tiny2Config().sample_guidance_scale, **kw)
    result["tiny2"]["step"] = new.step
    if not args.no_today:
        today = load_denoiser("tiny-v1")
        result["tiny"], today_images = measure(today, clf, sample_guidance=None, **kw)
        result["tiny"]["step"] = json.loads(TRAINING_LOG.read_text())["steps"]
    result["seconds"] = round(time.perf_counter() - t0, 1)
    if args.figures:
        out = Path(args.figures)
        out.mkdir(parents=True, exist_ok=True)
        _save(new_images["sds"], out / "tiny2_sds.png", cols=len(new_images["sds"]) // 8 * 4 or 1)
        _save(new_images["samples"], out / "tiny2_samples.png", cols=len(new_images["samples"]))
        _save(new_images["autoencoder"][:32], out / "tiny2_autoencoder.png", cols=8)
        if not args.no_today:
            _save(today_images["sds"], out / "tiny_sds.png", cols=len(today_images["sds"]) // 8 * 4 or 1)
    print(json.dumps(result, indent=2) if args.json else result)
    return result


if __name__ == "__main__":
    main()
