"""`meshup-nb bench tiny-model`: how well the bundled model knows its shape world (issue metrics)."""
from __future__ import annotations

import time

import torch

from meshup_nb.bench.shapes import distances as distances_to
from meshup_nb.bench.shapes import surface_points, word_references
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.mesh import icosphere
from meshup_nb.models.tiny.evaluate import classify, ddim_sample, sds_free_images, train_classifier, word_renders
from meshup_nb.models.tiny.shapes import OBJECT_WORDS, shape_mesh
from meshup_nb.models.tiny2.evaluate import attention_locality
from meshup_nb.registry import load_denoiser
from meshup_nb.render import RenderConfig, render, sample_cameras

MESH_WORDS = ("cube", "cone", "capsule")


def _mesh_sds_own_closest(denoiser, iterations: int) -> dict:

    refs = word_references(MESH_WORDS)  # every turn about the vertical axis: see bench.shapes
    source = icosphere(3)  # 1280 faces
    distances, own = {}, 0
    for w in MESH_WORDS:
        d = Deformer(source, [f"a {w}"], [1.0], denoiser=denoiser, config=DeformConfig(iterations=iterations))
        d.run(progress=False)
        distances[w] = distances_to(surface_points(d.result_vertices(), source.faces), refs)
        own += int(min(distances[w], key=distances[w].get) == w)
    return dict(count=own, distances=distances)


def run(quick: bool = False, model: str | None = None) -> dict:
    """Every figure of ``model`` (None: the default bundled model "tiny"; also "tiny-v1", or a
    folder of exported second-generation weights). Images are scored at the classifier's 32 px."""

    t0 = time.perf_counter()
    den = load_denoiser(model or "tiny")
    train_x, train_y = word_renders(2 if quick else 12, 6, seed=101)
    clf = train_classifier(train_x, train_y, steps=100 if quick else 1500)
    test_x, test_y = word_renders(1 if quick else 4, 6, seed=202)
    classifier_acc = float((classify(clf, test_x) == test_y).float().mean())

    per_word = 2 if quick else 16
    prompts = [f"a {w}" for w in OBJECT_WORDS for _ in range(per_word)]
    labels = torch.tensor([i for i in range(len(OBJECT_WORDS)) for _ in range(per_word)])
    sampling = {}
    # measured best: 5 at 3k steps, 2 at 5.5k, 1.5 at 7k and 10k, 1.25 at 12.5k. Guidance here grows
    # the object until it fills the frame (samples at 3 read as cubes), so the sweep is fine near 1.
    for g in ((3.0,) if quick else (1.0, 1.25, 1.5, 2.0, 3.0)):
        samples = ddim_sample(den, prompts, g, steps=10 if quick else 50, seed=0)
        sampling[g] = float((classify(clf, samples) == labels).float().mean())
    best_g = max(sampling, key=sampling.get)

    sds_per_word = 2 if quick else 8
    prompts = [f"a {w}" for w in OBJECT_WORDS for _ in range(sds_per_word)]
    labels = torch.tensor([i for i in range(len(OBJECT_WORDS)) for _ in range(sds_per_word)])
    V, F = shape_mesh("sphere")
    cams = sample_cameras(len(prompts), torch.tensor(V, dtype=torch.float32), den.camera_config(),
                          generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        start = render(torch.tensor(V, dtype=torch.float32), torch.tensor(F), cams,
                       RenderConfig(raster_res=128, out_res=den.resolution)).images
    sds_scale = den.default_guidance_scale
    images = sds_free_images(den, start, prompts, sds_scale, steps=20 if quick else 300)
    sds_acc = float((classify(clf, images) == labels).float().mean())

    mesh = _mesh_sds_own_closest(den, 5 if quick else 300)
    # issue 18: how local self-attention is on renders of the sphere the deformations start from

    locality = attention_locality(den, timesteps=(500,) if quick else (200, 500, 800), n_views=2 if quick else 8)
    return dict(
        model=den.name,
        resolution=den.resolution,
        classifier_acc=round(classifier_acc, 4),
        sample_consistency=round(sampling[best_g], 4),
        sample_guidance=best_g,
        sample_consistency_by_guidance={str(k): round(v, 4) for k, v in sampling.items()},
        sds_image_consistency=round(sds_acc, 4),
        sds_guidance=sds_scale,
        mesh_sds_own_closest=mesh["count"],
        mesh_sds_words=list(MESH_WORDS),
        mesh_sds_chamfer=mesh["distances"],
        attention_locality=locality["attention_locality"],
        attention_locality_layer=locality["attention_locality_layer"],
        attention_locality_by_layer=locality["attention_locality_by_layer"],
        attention_locality_by_timestep=locality["attention_locality_by_timestep"],
        attention_locality_by_patch=locality["attention_locality_by_patch"],
        attention_locality_by_grid=locality["attention_locality_by_grid"],
        seconds=round(time.perf_counter() - t0, 1),
    )
