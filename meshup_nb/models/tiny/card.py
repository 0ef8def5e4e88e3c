"""Write the bundled model's card: ``python -m meshup_nb.models.tiny.card --metrics bench.json``.

Makes samples.png (DDIM samples per caption) and sds.png (SDS on free images from a sphere render)
and MODEL_CARD.md with the training record and the benchmark figures as measured.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from meshup_nb.models.tiny import PACKAGE_DIR, TinyModelConfig
from meshup_nb.models.tiny.evaluate import ddim_sample, forward_slice, sds_free_images
from meshup_nb.models.tiny.shapes import MODIFIER_WORDS, OBJECT_WORDS, shape_mesh
from meshup_nb.registry import load_denoiser
from meshup_nb.render import RenderConfig, render, sample_cameras


def image_grid(images: torch.Tensor, rows: int, scale: int = 3) -> Image.Image:
    B, _, H, W = images.shape
    cols = B // rows
    g = images[: rows * cols].clamp(0, 1).view(rows, cols, 3, H, W).permute(0, 3, 1, 4, 2).reshape(rows * H, cols * W, 3)
    img = Image.fromarray((g.numpy() * 255 + 0.5).astype(np.uint8))
    return img.resize((img.width * scale, img.height * scale), Image.NEAREST)


def make_figures(denoiser, sample_guidance: float, sds_guidance: float, per_word: int = 6) -> None:
    prompts = [f"a {w}" for w in OBJECT_WORDS for _ in range(per_word)]
    image_grid(ddim_sample(denoiser, prompts, sample_guidance, seed=1), len(OBJECT_WORDS)).save(PACKAGE_DIR / "samples.png")
    mods = [f"a {m} {w}" for w in ("cube", "cone", "star") for m in MODIFIER_WORDS]
    image_grid(ddim_sample(denoiser, mods, sample_guidance, seed=2), 3).save(PACKAGE_DIR / "samples_modifiers.png")
    V, F = shape_mesh("sphere")
    Vt = torch.tensor(V, dtype=torch.float32)
    cams = sample_cameras(len(OBJECT_WORDS) * 2, Vt, denoiser.camera_config(), generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        start = render(Vt, torch.tensor(F), cams, RenderConfig(raster_res=128, out_res=denoiser.resolution)).images
    sds_prompts = [f"a {w}" for w in OBJECT_WORDS for _ in range(2)]
    out = sds_free_images(denoiser, start, sds_prompts, sds_guidance, steps=300)
    image_grid(torch.cat([start.view(len(OBJECT_WORDS), 2, 3, 32, 32), out.view(len(OBJECT_WORDS), 2, 3, 32, 32)], 1)
          .view(-1, 3, 32, 32), len(OBJECT_WORDS)).save(PACKAGE_DIR / "sds.png")


def write_card(metrics: dict, training: dict, config: TinyModelConfig) -> str:
    m = metrics
    lines = [
        "# The first-generation bundled meshup_nb model (`load_denoiser(\"tiny-v1\")`)",
        "",
        "The default bundled model is now the second generation (models/tiny2/MODEL_CARD.md). These",
        "weights stay in the source repository for comparison; the wheel ships only the default's.",
        "",
        "A small text-conditioned pixel diffusion model of a procedural shape world, so that meshup_nb",
        "runs offline on a CPU. It is a stand-in for DeepFloyd IF, not a replacement: it knows only the",
        "words below.",
        "",
        "## Shape world",
        f"- Object words: {', '.join(OBJECT_WORDS)}; modifiers: {', '.join(MODIFIER_WORDS)}; captions",
        "  `a [modifier] word`, optionally with the suffix `, a 3d rendering` (the official code's).",
        "- Every shape is an icosphere (5120 faces) pushed out radially to a star-shaped surface, with",
        "  random per-axis proportions (0.85-1.15) and modifier strength (0.7-1).",
        "- Renders by meshup_nb's own renderer (grey 0.5 Lambert, headlight, white background), 128 px",
        f"  area-averaged to {config.resolution} px; cameras elevation {config.elevation}, azimuth {config.azimuth},",
        f"  distance {config.distance} x bbox half-extent, fov {config.fov} degrees (the Deformer starts with the same, below).",
        "- Reserved tokens `<concept0>` ... `<concept15>` for textual inversion and DreamBooth.",
        "",
        "## Model and training",
        f"- diffusers `UNet2DConditionModel`, block channels {list(config.block_out_channels)}, one layer per",
        "  block, cross-attention at 16x16 and 8x8 (and the 8x8 mid block); a 2-layer transformer text",
        f"  encoder, width {config.cross_attention_dim}, trained jointly. Cosine noise schedule, epsilon prediction.",
        f"- AdamW lr {training.get('lr')}, 200 warm-up steps then cosine decay, batch {training.get('batch')},",
        f"  gradient clip 1, EMA {training.get('ema')}, condition dropout {training.get('cond_dropout')}",
        f"  (classifier-free guidance), {training.get('images')} training renders, horizontal flips.",
        f"- Trained for **{training.get('steps')} steps** in {training.get('train_seconds', 0) / 3600:.2f} CPU hours",
        f"  (2 cores, shared), final training loss {training.get('loss_recent')}. Weights: EMA, fp16 safetensors.",
        *([f"- Schedule of the shipped weights: {training['history']}."] if training.get("history") else []),
        "- Reproduce: `python -m meshup_nb.models.tiny.train --steps N` (seeded; `--resume` continues).",
        "",
        "## Measured (`meshup-nb bench tiny-model --json`)",
        "",
        "| metric | value | target |",
        "|---|---|---|",
        f"| classifier_acc (augmented classifier on fresh renders) | {m.get('classifier_acc')} | >= 0.95 |",
        f"| sample_consistency (DDIM 50 steps, guidance {m.get('sample_guidance')}) | {m.get('sample_consistency')} | >= 0.9 |",
        f"| sds_image_consistency (free 32 px image from a sphere render, SDS guidance {m.get('sds_guidance')}) "
        f"| {m.get('sds_image_consistency')} | >= 0.95 |",
        f"| mesh_sds_own_closest ({', '.join(m.get('mesh_sds_words', []))}) | {m.get('mesh_sds_own_closest')} / 3 | 3 |",
        "",
        f"Sample consistency by guidance: {m.get('sample_consistency_by_guidance')}.",
        "",
        "## Guidance defaults",
        f"- SDS guidance scale {config.guidance_scale} (IF's 100 saturates this model); DDIM sampling guidance",
        f"  {config.sample_guidance_scale}. A cube from a sphere needs views from above (below).",
        "- Guidance above 1 mostly makes the sampled object larger, not more typical: with the 10000-step",
        "  weights the mean sample brightness fell from 0.753 to 0.605 and 0.533 at guidance 1.5, 3 and 6",
        "  while the object's own brightness stayed at 0.43, 0.42 and 0.46, and frame-filling samples",
        "  read as cubes. So the sampling guidance is swept finely near 1.",
        "",
        "## How mesh distances are measured",
        "- The model is trained on shapes at random turns about the vertical axis, so it has no",
        "  preferred turn for a cube or a pyramid. `mesh_sds_own_closest` and `bench deform` therefore",
        "  compare a result with 36 turns of the reference shape and keep the nearest, after centring",
        "  both point sets and scaling them to an RMS radius of 0.5 (a bounding box would change size",
        "  as the shape turns).",
        "",
        "## Mesh SDS towards \"a cube\" from a sphere: the view curriculum",
        "- The Deformer's default for this model: 450 steps, views from the training range (elevation",
        "  0-60) for the first third, then only from above (30-60) (`DeformConfig.late_camera`,",
        "  `late_camera_from`). Views from above reach the cube and side views the cone; this order",
        "  reaches both. Relative (turn-aligned) Chamfer distance, 12500-step weights, guidance 10,",
        "  8 views, 1280-face icosphere, seed 0 unless noted:",
        "",
        "| views | cube | cone | capsule |",
        "|---|---|---|---|",
        "| (0, 60), 300 steps (the earlier default) | 1.119 | 0.644 (seed 1: 0.701) | |",
        "| (30, 60), 300 steps | 0.527 (5120 faces: 0.536; seed 1: 0.621) | 0.757 (seed 1: 0.824) | 0.201 |",
        "| (25, 60), 300 steps | 0.569 | 0.801 | |",
        "| (20, 60), 300 steps | 0.651 | 0.82 | 0.157 |",
        "| (0, 30) / (0, 15), 300 steps | 1.664 / 1.725 | | |",
        "| (30, 60) then (0, 60) from step 150, 300 steps | 0.729 | 1.078 | |",
        "| (0, 60) then (30, 60) from step 150, 300 steps | 0.848 | 0.617 | |",
        "| (0, 60) then (30, 60) from step 150, 450 steps (the default) | 0.523 | 0.586 | 0.025 |",
        "",
        "- Without views from above the mesh tapers into a wedge or a bucket. The denoised prediction",
        "  for a noised sphere render under \"a cube\" at guidance 10 is a darker sphere up to t = 600",
        "  and a dark square only near t = 950: guidance this high darkens the image, and under a",
        "  headlight a mesh darkens by turning its sides away from the camera.",
        "- Guidance variants with the training views only (10000-step weights, 1280 faces, 300 steps):",
        "  guidance 30: 1.69; 10: 1.25; 5: 1.02; 3: 0.87; 5 with 16 views: 0.83. With 16 views and 600",
        "  steps: guidance 3: cube 0.455 (cone 0.637); 5: cube 0.70; 10: cube 0.773, cone 0.196. No help",
        "  at guidance 10: t in (0.5, 0.98) 1.26 or (0.7, 0.98) 1.08; removing the guidance difference's",
        "  mean 1.32; rescaling the guided prediction's std to the conditional one's (phi 0.7) 1.27.",
        "  `bench deform` at guidance 3, 16 views, 600 steps (5120 faces): cube 0.4347, cone 0.6384,",
        "  capsule 0.3888, but own-closest 1 of 3.",
        "- Neither a weaker regulariser nor plainer captions help (12500-step weights, training views):",
        "  reg_weight 100 gives cube 1.251 (500: 1.119). A 2500-step fine-tune with `--modifier-drop 0.05`",
        "  (87% of the images captioned \"a cube\" are plain cubes, against 53% at 0.3) gave cube 1.165",
        "  at 300 steps and 0.742 at guidance 3 x 16 views x 600 steps; it was not shipped.",
        "",
        "## Figures",
        "- `samples.png`: one row per object word (DDIM samples). `samples_modifiers.png`: tall / flat /",
        "  twisted cube, cone and star. `sds.png`: per word, two sphere renders and their SDS results.",
        "",
        "![samples](samples.png) ![sds](sds.png)",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--metrics", help="JSON printed by `meshup-nb bench tiny-model --json`")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--print-slice", action="store_true", help="print the output slice tests/models store")
    args = p.parse_args(argv)
    if args.print_slice:
        print(forward_slice(load_denoiser("tiny-v1")))
        return
    if not args.metrics:
        p.error("--metrics is required unless --print-slice")

    metrics = json.loads(Path(args.metrics).read_text().strip().splitlines()[-1])
    training = json.loads((PACKAGE_DIR / "training.json").read_text())
    config = TinyModelConfig.load()
    if not args.no_figures:
        den = load_denoiser("tiny-v1")
        make_figures(den, metrics.get("sample_guidance", config.sample_guidance_scale), config.guidance_scale)
    (PACKAGE_DIR / "MODEL_CARD.md").write_text(write_card(metrics, training, config))


if __name__ == "__main__":
    main()
