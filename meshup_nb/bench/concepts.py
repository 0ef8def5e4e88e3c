"""`meshup-nb bench concepts`: image concepts (textual inversion) and mesh concepts (DreamBooth-LoRA)
on the bundled model, CPU.

image : invert 4 renders of a capsule (a shape-world object, not an icosphere), deform an icosphere
    towards "a <token>" at weight 1; Chamfer distance to the capsule relative to the start. The
    capsule is the word the bundled model's own SDS deforms towards best (`bench deform`,
    single.rel_chamfer), so the same run towards the word itself is reported beside it for scale
    (image.text_rel_chamfer).
mesh : fit a LoRA to a stretched icosphere, deform the icosphere at weights 0.3 / 0.7 / 1.0
    (self-blending: modified CFG below 1, standard at 1, the Deformer's default); Chamfer to the
    target relative to the start, per weight, averaged over MESH_SEEDS deformation seeds; the
    per-seed figures are reported too. Measured at 10000 steps, reg 3000, with the adapter acting on
    its own target branch only (guidance/adapters.py): 0.5014 / 0.1705 / 0.1639, w = 1 below w = 0.7
    at every seed (0.1709 / 0.1789, 0.1647 / 0.1705, 0.156 / 0.1623). The adapter's earlier extra
    scale-w share on the blending branch gave 0.3996 / 0.1535 / 0.1541.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from meshup_nb.bench.shapes import surface_points
from meshup_nb.concepts import Concept
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.inversion import InversionConfig, invert_images
from meshup_nb.lora import LoRAConfig, fit_mesh_lora, remove_adapters
from meshup_nb.mesh import Mesh, icosphere
from meshup_nb.metrics import chamfer_distance
from meshup_nb.models.tiny.shapes import shape_mesh
from meshup_nb.registry import load_denoiser
from meshup_nb.render import RenderConfig, render, sample_cameras

IMAGE_WORD = "capsule"
IMAGE_VIEWS = 4
MESH_WEIGHTS = (0.3, 0.7, 1.0)
MESH_SEEDS = (0, 1, 2)
STRETCH = (0.75, 1.5, 0.75)  # the mesh target: an icosphere stretched along y
# Self-blending interpolates only where the regulariser binds: Adam normalises the step, so a
# weight-scaled gradient alone barely changes how far the mesh goes. Seed 0, 7000-step weights: at
# the bundled model's default 500 every weight reached the target (0.036 / 0.036 / 0.039); 1500
# gave 0.177 / 0.101 / 0.099, 5000 gave 0.707 at w = 0.3 and 0.446 at w = 1. Full bench, 10000 steps,
# 3000: 0.3996 / 0.1535 / 0.1541 before the adapter fix, 0.5014 / 0.1705 / 0.1639 after it; seed 0,
# 5000, after it: 0.414 at w = 0.7, 0.360 at w = 1 (wider gaps, less movement).
MESH_REG_WEIGHT = 3000.0


def _relative(deformer, source, reference) -> float:

    start = chamfer_distance(surface_points(source.vertices, source.faces), reference)
    return chamfer_distance(surface_points(deformer.result_vertices(), source.faces), reference) / start


def run(quick: bool = False) -> dict:

    den = load_denoiser("tiny")
    deform = DeformConfig(iterations=4 if quick else None)  # None: the bundled model's default
    source = icosphere(2 if quick else 3)

    # ---- image concept ---------------------------------------------------------------------
    V, F = shape_mesh(IMAGE_WORD, subdivisions=3)
    Vt, Ft = torch.as_tensor(V, dtype=torch.float32), torch.as_tensor(F)
    cams = sample_cameras(IMAGE_VIEWS, Vt, den.camera_config(), generator=torch.Generator().manual_seed(11))
    with torch.no_grad():
        images = render(Vt, Ft, cams, RenderConfig(raster_res=128, out_res=den.resolution)).images
    assert float((images[0] - images[1]).abs().max()) > 0.05, "the inversion views do not differ"
    t0 = time.perf_counter()
    emb = invert_images(den, images, name=IMAGE_WORD, config=InversionConfig(steps=5 if quick else None),
                        progress=False)
    inversion_s = time.perf_counter() - t0
    reference = surface_points(V, F)
    d = Deformer(source, [Concept(emb.prompt, kind="image")], [1.0], denoiser=den, config=deform).run(progress=False)
    image_rel = _relative(d, source, reference)
    text = Deformer(source, [f"a {IMAGE_WORD}"], [1.0], denoiser=den, config=deform).run(progress=False)
    text_rel = _relative(text, source, reference)

    # ---- mesh concept ----------------------------------------------------------------------
    target = Mesh.from_arrays(source.vertices * np.asarray(STRETCH), source.faces, name="stretched icosphere")
    reference = surface_points(target.vertices, target.faces)
    lora_config = LoRAConfig(iterations=3, views=4) if quick else LoRAConfig()
    t0 = time.perf_counter()
    adapter = fit_mesh_lora(den, target, config=lora_config, progress=False)
    lora_s = time.perf_counter() - t0
    concept = Concept(adapter.prompt, kind="mesh", name="stretched", extras={"lora": adapter})
    seeds = MESH_SEEDS[:1] if quick else MESH_SEEDS
    per_seed = []  # [weight][seed]
    for w in MESH_WEIGHTS:
        runs = []
        for seed in seeds:
            config = dataclasses.replace(deform, seed=seed, reg_weight=MESH_REG_WEIGHT)
            d = Deformer(source, [concept], [w], denoiser=den, config=config).run(progress=False)
            runs.append(_relative(d, source, reference))
        per_seed.append(runs)
    mesh_rel = [float(np.mean(r)) for r in per_seed]
    remove_adapters(den)
    lora_config = lora_config.resolved(den)

    return {
        "image.rel_chamfer": round(image_rel, 4),
        "image.word": IMAGE_WORD,
        "image.text_rel_chamfer": round(text_rel, 4),  # the same run towards the word itself, for scale
        "image.inversion_s": round(inversion_s, 2),
        "image.inversion_steps": len(emb.losses),
        "image.final_loss": round(float(np.mean(emb.losses[-20:])), 5),
        "mesh.weights": list(MESH_WEIGHTS),
        "mesh.rel_chamfer": [round(r, 4) for r in mesh_rel],
        "mesh.monotone": bool(all(a > b for a, b in zip(mesh_rel, mesh_rel[1:]))),
        "mesh.rel_chamfer_per_seed": [[round(r, 4) for r in runs] for runs in per_seed],
        "mesh.seeds": list(seeds),
        "mesh.reg_weight": MESH_REG_WEIGHT,
        "mesh.lora_s": round(lora_s, 2),
        "mesh.lora_iterations": lora_config.iterations,
        "mesh.lora_views": lora_config.views,
        "mesh.final_loss": round(float(np.mean(adapter.losses[-10:])), 5),
        "deform_iterations": d.config.iterations,
        "source_faces": int(source.n_faces),
        "quick": quick,
    }
