"""The second-generation model's card figures:
``python -m meshup_nb.models.tiny2.card [--model FOLDER_OR_CHECKPOINT] --out DIR`` (default: the shipped weights);
``--print-slice`` prints the fixed-seed output slice the tests store.

Writes into DIR: samples.png (DDIM samples, one row per object word), samples_attachments.png
(bodies with each attachment), sds.png (free-image SDS from sphere renders: each start beside its
result) and locality.png (where the top patch's pixels attend, per self-attention layer).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from meshup_nb.models.tiny.card import image_grid
from meshup_nb.models.tiny.evaluate import ddim_sample, forward_slice, sds_free_images
from meshup_nb.models.tiny.shapes import OBJECT_WORDS
from meshup_nb.models.tiny2 import PACKAGE_DIR, Tiny2Config, load_checkpoint_denoiser, load_exported_denoiser
from meshup_nb.models.tiny2.evaluate import attention_locality, attention_maps, sphere_renders

ATTACHMENT_CAPTIONS = [f"a {body} {tail}" for body in ("sphere", "cube", "cylinder")
                       for tail in ("with a spike on top", "with a bump on the side", "with horns")]


def locality_figure(result: dict, ratios: dict[str, float] | None = None, views: int = 2):
    """A matplotlib Figure: per view, the render with its control patch, then one panel per
    self-attention layer with the patch pixels' mean attention (each panel scaled to its own max;
    empty where the patch covers no pixel of that layer's grid).
    ``result`` is :func:`attention_maps`'s; ``ratios`` ({layer: attention_locality ratio}) titles them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    layers = list(result["maps"])
    # the views whose patch reaches the most layers' grids (a small patch vanishes at 4x4)
    present = {v: sum(result["maps"][n][v] is not None for n in layers) for v in range(len(result["images"]))}
    views = sorted(sorted(present, key=present.get, reverse=True)[:views])
    fig, axes = plt.subplots(len(views), len(layers) + 1, figsize=(1.6 * (len(layers) + 1), 1.8 * len(views)),
                             squeeze=False)
    for row, v in enumerate(views):
        image = result["images"][v].permute(1, 2, 0).numpy()
        tint = image.copy()
        tint[..., 0] = np.maximum(tint[..., 0], result["patch"][v].numpy())  # the patch in red
        axes[row, 0].imshow(tint.clip(0, 1))
        axes[row, 0].set_title("control patch" if row == 0 else "", fontsize=7)
        for col, name in enumerate(layers, start=1):
            attention = result["maps"][name][v]
            if attention is None:
                axes[row, col].text(0.5, 0.5, "patch below\nthis grid", ha="center", va="center", fontsize=6)
            else:
                axes[row, col].imshow(attention.numpy(), cmap="magma")
            if row == 0:
                short = name.replace(".transformer_blocks.0.attn1", "").replace("attentions.", "a").replace("_blocks", "")
                title = short if ratios is None or name not in ratios else f"{short}\n{ratios[name]:.2f}"
                axes[row, col].set_title(title, fontsize=6)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    return fig


def sds_grid(denoiser, sds_guidance: float, per_word: int = 2, steps: int = 300):
    """A PIL image of free-image SDS from sphere renders: one row per object word, its starts then
    their results."""
    start = sphere_renders(denoiser, len(OBJECT_WORDS) * per_word, seed=3)
    prompts = [f"a {w}" for w in OBJECT_WORDS for _ in range(per_word)]
    out = sds_free_images(denoiser, start, prompts, sds_guidance, steps=steps)
    R = denoiser.resolution
    rows = torch.cat([start.view(len(OBJECT_WORDS), per_word, 3, R, R), out.view(len(OBJECT_WORDS), per_word, 3, R, R)], 1)
    return image_grid(rows.view(-1, 3, R, R), len(OBJECT_WORDS), scale=2)


def make_figures(denoiser, out: str | Path, sample_guidance: float, sds_guidance: float, per_word: int = 6,
                 sds_steps: int = 300) -> dict[str, Path]:
    """Write the four figures into ``out``; returns {name: path}."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / f"{k}.png" for k in ("samples", "samples_attachments", "sds", "locality")}
    prompts = [f"a {w}" for w in OBJECT_WORDS for _ in range(per_word)]
    image_grid(ddim_sample(denoiser, prompts, sample_guidance, seed=1), len(OBJECT_WORDS), scale=2).save(paths["samples"])
    image_grid(ddim_sample(denoiser, ATTACHMENT_CAPTIONS, sample_guidance, seed=2), 3, scale=2).save(
        paths["samples_attachments"])
    sds_grid(denoiser, sds_guidance, steps=sds_steps).save(paths["sds"])
    ratios = attention_locality(denoiser)["attention_locality_by_layer"]
    fig = locality_figure(attention_maps(denoiser), ratios)
    fig.savefig(paths["locality"], dpi=130)
    return paths


def load_any(path: str | Path):
    """A Denoiser from an exported weights folder or a training checkpoint file."""
    path = Path(path)
    return load_exported_denoiser(path) if path.is_dir() else load_checkpoint_denoiser(path)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=str(PACKAGE_DIR),
                   help="a folder of exported weights, or a training checkpoint (default: the shipped weights)")
    p.add_argument("--out", default=None, help="folder for the figures")
    p.add_argument("--print-slice", action="store_true",
                   help="print the model's fixed-seed output slice (tests/models store the shipped one's)")
    p.add_argument("--sample-guidance", type=float, default=None,
                   help=f"default: {Tiny2Config.sample_guidance_scale} (Tiny2Config; an export's or checkpoint's own "
                        "config may predate it)")
    p.add_argument("--sds-guidance", type=float, default=None, help="default: the model's SDS guidance")
    args = p.parse_args(argv)
    if args.out is None and not args.print_slice:
        p.error("--out is required unless --print-slice")
    den = load_any(args.model)
    if args.print_slice:
        print(forward_slice(den))
        return
    sample_guidance = args.sample_guidance if args.sample_guidance is not None else Tiny2Config.sample_guidance_scale
    sds_guidance = args.sds_guidance if args.sds_guidance is not None else den.default_guidance_scale
    for name, path in make_figures(den, args.out, sample_guidance, sds_guidance).items():
        print(f"{name}: {path}")


if __name__ == "__main__":
    main()
