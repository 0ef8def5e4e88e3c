"""Blend-space interpolation, exports read back, and keyframe grids that resume."""
import json

import numpy as np
import pytest

from meshup_nb.keyframes import (
    BlendSpace,
    KeyframeSet,
    closed_path,
    export_glb_morph,
    render_morph_animation,
    simplex_grid,
)
from meshup_nb.mesh import Mesh, icosphere


def test_simplex_grid_corners_and_midpoints():
    g = simplex_grid(3, 2)
    assert len(g) == 6 and np.allclose(g.sum(1), 1)
    assert any(np.allclose(p, [1, 0, 0]) for p in g) and any(np.allclose(p, [0.5, 0.5, 0]) for p in g)
    assert len(simplex_grid(2, 4)) == 5
    partial = simplex_grid(2, 2, full=False)
    assert any(np.allclose(p, [0, 0]) for p in partial) and (partial.sum(1) <= 1 + 1e-12).all()


def _space(weights, n=50, seed=0):
    rng = np.random.default_rng(seed)
    return BlendSpace(weights, rng.normal(size=(len(weights), n, 3)).astype(np.float32), source=np.zeros((n, 3)))


@pytest.mark.parametrize("weights", [simplex_grid(2, 4), simplex_grid(3, 2), simplex_grid(3, 2, full=False)])
def test_interpolation_is_exact_at_keyframes(weights):
    space = _space(weights)
    for w, V in zip(space.weights, space.vertices):
        np.testing.assert_allclose(space.interpolate(w), V, atol=1e-6)


def test_interpolation_is_linear_inside_a_cell_and_continuous_across_cells():
    space = _space(simplex_grid(3, 2))
    a, b = space.weights[0], space.weights[1]  # a corner and an edge midpoint: a boundary edge
    lam = space.coefficients((a + b) / 2)
    assert np.isclose(lam.sum(), 1) and (lam >= -1e-12).all()
    np.testing.assert_allclose(space.interpolate((a + b) / 2), (space.vertices[0] + space.vertices[1]) / 2, atol=1e-6)
    # crossing a cell border: tiny steps give tiny changes
    w0 = np.array([0.5, 0.25, 0.25])
    eps = np.array([1e-6, -1e-6, 0.0])
    assert np.abs(space.interpolate(w0 + eps) - space.interpolate(w0 - eps)).max() < 1e-4


def test_outside_the_hull_errors_or_clamps():
    space = _space(simplex_grid(2, 2))
    with pytest.raises(ValueError, match="off the keyframes' plane"):
        space.interpolate([0.2, 0.2])
    inner = _space(np.array([[0.25, 0.75], [0.75, 0.25]]))
    with pytest.raises(ValueError, match="outside the hull"):
        inner.interpolate([1.0, 0.0])
    np.testing.assert_allclose(inner.interpolate([1.0, 0.0], clamp=True), inner.vertices[1], atol=1e-6)
    # the weights a clamped interpolation shows: the nearest keyframe's outside, w itself inside
    np.testing.assert_allclose(inner.reached([1.0, 0.0]), [0.75, 0.25], atol=1e-12)
    np.testing.assert_allclose(inner.reached([0.4, 0.6]), [0.4, 0.6], atol=1e-12)


def test_the_closed_path_visits_every_keyframe_and_returns():
    W = simplex_grid(3, 1)
    path = closed_path(W, frames_per_leg=2)
    np.testing.assert_allclose(path, [W[0], (W[0] + W[1]) / 2, W[1], (W[1] + W[2]) / 2, W[2], (W[2] + W[0]) / 2],
                               atol=1e-12)


def test_naive_baseline_blends_corner_results():
    space = _space(simplex_grid(2, 2))
    np.testing.assert_allclose(space.naive([0.3, 0.7]), 0.3 * space.vertices[0] + 0.7 * space.vertices[2], atol=1e-6)


def test_wrong_inputs_are_named():
    with pytest.raises(ValueError, match="same weight vector"):
        _space(np.array([[1.0, 0.0], [1.0, 0.0]]))
    with pytest.raises(ValueError, match="entries"):
        _space(simplex_grid(2, 2)).interpolate([1.0, 0.0, 0.0])


def _textured_source():
    from PIL import Image

    m = icosphere(1)
    uv = (m.vertices[:, :2] + 1) / 2
    tex = Image.fromarray((np.random.default_rng(0).random((8, 8, 3)) * 255).astype(np.uint8))
    return Mesh.from_arrays(m.vertices, m.faces, uv=uv, texture=tex)


def test_glb_morph_targets_reproduce_keyframes(tmp_path):
    import pygltflib

    src = _textured_source()
    rng = np.random.default_rng(1)
    keyframes = src.vertices[None] + rng.normal(scale=0.1, size=(3, src.n_vertices, 3))
    path = export_glb_morph(src, keyframes, tmp_path / "b.glb", target_names=["a", "b", "c"])
    gltf = pygltflib.GLTF2().load(str(path))
    blob = gltf.binary_blob()

    def read(index, width):
        acc = gltf.accessors[index]
        view = gltf.bufferViews[acc.bufferView]
        return np.frombuffer(blob[view.byteOffset: view.byteOffset + view.byteLength], dtype=np.float32).reshape(-1, width)

    prim = gltf.meshes[0].primitives[0]
    base = read(prim.attributes.POSITION, 3)
    assert gltf.meshes[0].extras["targetNames"] == ["a", "b", "c"]
    for k, target in enumerate(prim.targets):
        position = target["POSITION"] if isinstance(target, dict) else target.POSITION
        np.testing.assert_allclose(base + read(position, 3), src.file_layout(keyframes[k])[0], atol=1e-5)
    uv = read(prim.attributes.TEXCOORD_0, 2)
    np.testing.assert_allclose(uv[:, 1], 1 - src.uv[:, 1], atol=1e-6)
    assert len(gltf.images) == 1
    import trimesh

    assert len(trimesh.load(str(path), force="mesh").vertices) == len(base)


def test_morph_animation_gif_and_mp4(tmp_path):
    import imageio.v2 as imageio

    src = icosphere(1)
    space = BlendSpace(simplex_grid(2, 1), np.stack([src.vertices, src.vertices * [1, 2, 1]]), source=src.vertices)
    path = np.array([[1, 0], [0.5, 0.5], [0, 1]], dtype=float)
    gif = render_morph_animation(src, space, path, tmp_path / "a.gif", labels=["A", "B"], resolution=64)
    frames = imageio.mimread(gif)
    assert len(frames) == 3 and not np.array_equal(frames[0], frames[2])
    from PIL import Image

    with Image.open(gif) as im:  # GIF frame durations are stored in milliseconds
        durations = []
        for i in range(im.n_frames):
            im.seek(i)
            durations.append(im.info["duration"])
    # GIF stores centiseconds: 1000/12 ms is written as 80 ms
    assert all(abs(d - 1000 / 12) <= 10 for d in durations), durations
    mp4 = render_morph_animation(src, space, path, tmp_path / "a.mp4", labels=["A", "B"], resolution=64)
    assert mp4.stat().st_size > 0


def test_keyframe_set_runs_resumes_and_exports(tmp_path):
    from meshup_nb.deform import DeformConfig

    cfg = DeformConfig(iterations=2, views=2, raster_res=64)
    src = icosphere(1)
    ks = KeyframeSet(src, ["a cube", "a cone"], simplex_grid(2, 1), tmp_path / "kf", config=cfg)
    assert ks.pending() == [0, 1]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:
        ks.run(pool, progress=False)
    assert ks.pending() == []
    manifest = json.loads((tmp_path / "kf" / "manifest.json").read_text())
    assert [k["status"] for k in manifest["keyframes"]] == ["done", "done"]
    # a damaged keyframe file is not taken as done
    np.save(tmp_path / "kf" / "keyframe_001.npy", np.zeros((3, 3), np.float32))
    assert ks.pending() == [1]
    with ThreadPoolExecutor(1) as pool:
        ks.run(pool, progress=False)
    reopened = KeyframeSet.open(tmp_path / "kf", source=src)
    space = reopened.blend_space()
    assert space.vertices.shape == (2, src.n_vertices, 3)
    paths = reopened.export(tmp_path / "export")
    assert paths["glb"].is_file() and paths["gif"].is_file() and paths["keyframe_1"].is_file()
    with pytest.raises(ValueError, match="different run"):
        KeyframeSet(src, ["a cube", "a star"], simplex_grid(2, 1), tmp_path / "kf", config=cfg).manifest()


def test_dask_local_cluster_runs_a_keyframe_grid(tmp_path):
    from dask.distributed import Client, LocalCluster

    from meshup_nb.deform import DeformConfig

    weights = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5], [0.25, 0.75]])
    ks = KeyframeSet(icosphere(1), ["a cube", "a cone"], weights, tmp_path / "kf",
                     config=DeformConfig(iterations=1, views=1, raster_res=32))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        ks.run(client, threads=1, progress=False)
    assert ks.pending() == []
    assert ks.blend_space().vertices.shape == (4, icosphere(1).n_vertices, 3)
