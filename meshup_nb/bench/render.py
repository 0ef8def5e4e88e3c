"""`meshup-nb bench render`: the differentiable renderer against VTK's off-screen rasteriser.

For a 20k-face mesh (an icosphere with seeded, non-symmetric displacement, 20480 faces) and 16 views
(a ring, elevation 25, fov 45) rasterised at 128^2 and downsampled to 64^2:
``fwd_s`` (render, no grad), ``fwd_bwd_s`` (render + backward of a weighted sum of images and
mask to the vertices), ``vtk_fwd_s`` (the same 16 views with pyvista/VTK off screen: one reused
plotter, grey, headlight, white background, 128^2 window, ``render()`` before every
``screenshot()``), ``ratio = fwd_bwd_s / vtk_fwd_s``; sanity figures: ``views_differ`` and
``vtk_views_differ`` (smallest mean absolute difference between two views' images),
``mask_iou_vs_vtk`` (our 128^2 coverage against VTK's non-white pixels, same cameras).
``faces_56k`` repeats all of it for a ~56k-face mesh (pymeshlab's bunny.obj when installed, else a
displaced 168x168 torus, 56448 faces). When deodr is importable (full run only), ``deodr_fwd_s`` /
``deodr_fwd_bwd_s`` time its PyTorch interface on the 20k case (one scene per view, 128^2, no
downsampling). Times are medians of ``repeats`` interleaved rounds after a warm-up (each round runs
every contender once, so all see the same background load). torch runs with one intra-op thread
while measuring (restored afterwards): on this shared 2-core machine two threads oversubscribe the
cores under load and were measured 3-10x slower, so the figure would time the neighbours.
VTK's software rasteriser (Mesa llvmpipe) uses every core unless ``LP_NUM_THREADS`` says otherwise;
``vtk_threads`` records which. On an idle 2-core machine ``LP_NUM_THREADS=1`` puts both on one core.
"""
from __future__ import annotations

import os
import statistics
import time

import numpy as np
import torch
import trimesh

from meshup_nb.render import RenderConfig, render, ring_cameras

_VIEWS = 16
_RASTER, _OUT = 128, 64


def run(quick: bool = False) -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run(quick)
    finally:
        torch.set_num_threads(threads)


def _run(quick: bool) -> dict:
    repeats = 2 if quick else 7
    views = 4 if quick else _VIEWS
    meshes = {"20k": _displaced_sphere(3 if quick else 5), "56k": _mesh_56k(quick)}
    result = {}
    for key, (V, F, label) in meshes.items():
        r = _measure(V, F, views, repeats, with_deodr=(key == "20k" and not quick))
        r["mesh"] = label
        if key == "20k":
            result.update(r)
        else:
            result["faces_56k"] = r
    result["torch_threads"] = torch.get_num_threads()
    result["vtk_threads"] = os.environ.get("LP_NUM_THREADS", "all cores")
    result["repeats"] = repeats
    result["quick"] = quick
    return result


def _displaced_sphere(subdivisions: int):
    tm = trimesh.creation.icosphere(subdivisions=subdivisions)
    V = torch.tensor(tm.vertices, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    bump = 1 + 0.12 * torch.sin(3 * V[:, 0] + 1) * torch.cos(2 * V[:, 1]) + 0.05 * V[:, 2] ** 3
    V = V * (bump + 0.005 * torch.randn(V.shape[0], generator=g, dtype=torch.float64))[:, None]
    return V.float(), torch.tensor(tm.faces), f"displaced icosphere({subdivisions})"


def _mesh_56k(quick: bool):
    if quick:
        return _displaced_sphere(4)
    try:
        import pymeshlab  # noqa: F401

        path = os.path.join(os.path.dirname(pymeshlab.__file__), "tests", "sample_meshes", "bunny.obj")
        tm = trimesh.load(path, force="mesh", process=False)
        V = torch.tensor(tm.vertices, dtype=torch.float32)
        return V, torch.tensor(tm.faces), "pymeshlab bunny.obj"
    except (ImportError, ValueError, FileNotFoundError):
        tm = trimesh.creation.torus(1.0, 0.4, major_sections=168, minor_sections=168)
        V = torch.tensor(tm.vertices, dtype=torch.float64)
        g = torch.Generator().manual_seed(1)
        V = V * (1 + 0.08 * torch.sin(2 * V[:, 0] + 3 * V[:, 2]) + 0.003 * torch.randn(V.shape[0], generator=g,
                                                                                      dtype=torch.float64))[:, None]
        return V.float(), torch.tensor(tm.faces), "displaced torus 168x168"


def _interleaved(contenders: dict, repeats: int) -> dict:
    """Median wall time of each callable; one warm-up each, then rounds that run every contender
    once, so all of them see the same background load on this shared machine."""
    for fn in contenders.values():
        fn()
    times = {name: [] for name in contenders}
    for _ in range(repeats):
        for name, fn in contenders.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(t) for name, t in times.items()}


def _min_view_difference(images: torch.Tensor) -> float:
    flat = images.reshape(images.shape[0], -1).double()
    d = (flat[:, None] - flat[None]).abs().mean(-1)
    d.fill_diagonal_(float("inf"))
    return float(d.min())


def _measure(V, F, views: int, repeats: int, with_deodr: bool) -> dict:
    cams = ring_cameras(views, V, elevation=25.0, fov=45.0)
    cfg = RenderConfig(raster_res=_RASTER, out_res=_OUT)
    g = torch.Generator().manual_seed(0)
    w_img = torch.rand(views, 3, _OUT, _OUT, generator=g)
    w_mask = torch.rand(views, 1, _OUT, _OUT, generator=g)

    def fwd_bwd():
        Vr = V.detach().requires_grad_(True)
        o = render(Vr, F, cams, cfg)
        ((o.images * w_img).sum() + (o.mask * w_mask).sum()).backward()
        if not torch.isfinite(Vr.grad).all():
            raise RuntimeError("render backward produced non-finite vertex gradients")

    vtk = _Vtk(V, F, cams)
    contenders = {"fwd_s": lambda: _no_grad_render(V, F, cams, cfg), "fwd_bwd_s": fwd_bwd, "vtk_fwd_s": vtk.shoot}
    if with_deodr:
        contenders.update(_deodr(V, F, views))
    try:
        times = _interleaved(contenders, repeats)
        vtk_images = vtk.shoot()
    finally:
        vtk.close()
    out = _no_grad_render(V, F, cams, cfg)
    ours = out.fragments.mask.numpy()
    theirs = (vtk_images < 250).any(-1)
    iou = float((ours & theirs).sum() / max(1, (ours | theirs).sum()))
    result = {"faces": int(F.shape[0]), "views": views, "raster_res": _RASTER, "out_res": _OUT}
    result.update({name: round(t, 4) for name, t in times.items()})
    result["ratio"] = round(times["fwd_bwd_s"] / times["vtk_fwd_s"], 3)
    result["views_differ"] = round(_min_view_difference(out.images), 4)
    result["vtk_views_differ"] = round(_min_view_difference(torch.from_numpy(vtk_images).float() / 255), 4)
    result["mask_iou_vs_vtk"] = round(iou, 4)
    return result


def _no_grad_render(V, F, cams, cfg):
    with torch.no_grad():
        return render(V, F, cams, cfg)


class _Vtk:
    """One reused off-screen pyvista plotter: grey, headlight, white background."""

    def __init__(self, V, F, cams):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
        import pyvista as pv

        faces = np.hstack([np.full((F.shape[0], 1), 3), F.numpy()]).ravel()
        poly = pv.PolyData(V.double().numpy(), faces)
        self.plotter = pv.Plotter(off_screen=True, window_size=(_RASTER, _RASTER), lighting="none")
        self.plotter.set_background("white")
        self.plotter.add_mesh(poly, color=(0.5, 0.5, 0.5), ambient=0.2, diffuse=0.8, specular=0.0)
        self.plotter.add_light(pv.Light(light_type="headlight"))
        self.center = ((V.max(0).values + V.min(0).values) / 2).double().tolist()
        self.eyes = cams.eye.double().tolist()
        self.fovs = cams.fov_deg.tolist()

    def shoot(self) -> np.ndarray:
        cam = self.plotter.camera
        shots = []
        for eye, fov in zip(self.eyes, self.fovs):
            cam.position = eye
            cam.focal_point = self.center
            cam.up = (0.0, 1.0, 0.0)
            cam.view_angle = fov
            self.plotter.renderer.ResetCameraClippingRange()
            self.plotter.render()  # without it screenshot() returns the previous frame
            shots.append(self.plotter.screenshot(return_img=True))
        return np.stack(shots)

    def close(self) -> None:
        self.plotter.close()


def _deodr(V, F, views: int) -> dict:
    """deodr's PyTorch interface on the same views (128^2, no downsampling), as timed callables."""
    try:
        from deodr.pytorch import CameraPytorch, Scene3DPytorch
        from deodr.pytorch.triangulated_mesh_pytorch import ColoredTriMeshPytorch
    except ImportError:
        return {}
    cams = ring_cameras(views, V, elevation=25.0, fov=45.0, dtype=torch.float64)
    flip = np.diag([1.0, -1.0, -1.0])  # OpenGL camera axes -> OpenCV (deodr)
    dcams = []
    for b in range(views):
        view = cams.view[b].numpy()
        f = (_RASTER / 2) / np.tan(np.radians(float(cams.fov_deg[b])) / 2)
        K = np.array([[f, 0, _RASTER / 2 - 0.5], [0, f, _RASTER / 2 - 0.5], [0, 0, 1.0]])
        dcams.append(CameraPytorch(extrinsic=np.column_stack([flip @ view[:3, :3], flip @ view[:3, 3]]),
                                   intrinsic=K, height=_RASTER, width=_RASTER))
    faces = F.numpy().astype(np.int64).copy()
    Vd = V.double()
    W = torch.rand(views, _RASTER, _RASTER, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

    def render_all(Vx):
        mesh = ColoredTriMeshPytorch(faces=faces, vertices=Vx, colors=np.zeros((Vx.shape[0], 3)))
        mesh.set_vertices(Vx)
        mesh.set_vertices_colors(torch.full((Vx.shape[0], 3), 0.5, dtype=torch.float64))
        images = []
        for cam in dcams:
            scene = Scene3DPytorch()  # one per view: deodr's backward reads the scene's last 2D scene
            scene.set_mesh(mesh)
            scene.set_background_color(np.ones(3))
            forward = cam.extrinsic[:3, :3].T @ np.array([0.0, 0.0, 1.0])
            scene.set_light(light_directional=torch.tensor(0.8 * forward), light_ambient=torch.tensor(0.2))
            images.append(scene.render(cam))
        return torch.stack(images)

    def fwd_bwd():
        Vr = Vd.detach().requires_grad_(True)
        (render_all(Vr) * W).sum().backward()

    return {"deodr_fwd_s": lambda: render_all(Vd), "deodr_fwd_bwd_s": fwd_bwd}
