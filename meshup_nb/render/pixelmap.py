"""Maps between vertices and pixels, as localisation needs them.

P (``vertex_pixel_map``): the pixel of every vertex in every view where the vertex is visible.
Visibility is decided once at a fine resolution (``visibility_res``, default >= 128) and the pixel
is then read off the vertex's continuous projected position at the requested resolution, so that
a coarse grid (8x8 attention maps) quantises where a vertex lands but never decides whether it is
hidden: one coarse pixel centre says little about occlusion at the vertex itself.

A vertex is visible in a view when it projects inside the frame and, at its fine pixel, either
nothing is rasterised (it sits on the silhouette), or the face there is one of its own faces, or
that face's plane, extended to the vertex's exact screen position, is not in front of the vertex
by more than ``depth_tol`` (relative depth). Extending the plane removes the half-pixel offset
between pixel centre and vertex that a plain z-buffer lookup would mistake for occlusion on
slanted surfaces.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as Fn

from .cameras import Cameras
from .raster import Fragments, check_inputs, project, rasterize, screen_coords

__all__ = ["vertex_pixel_map", "splat_to_vertices", "rasterize_vertex_field", "reusable_for",
           "fine_enough_for_visibility"]

_DEFAULT_VIS_RES = 128  # measured here: resolves occluders a few pixels wide at 128^2 cost (~0.1 s/16 views)


def _res(resolution) -> tuple[int, int]:
    if isinstance(resolution, int):
        return resolution, resolution
    h, w = resolution
    return int(h), int(w)


def vertex_pixel_map(V: torch.Tensor, F: torch.Tensor, cameras: Cameras, resolution,
                     fragments: Fragments | None = None, *, depth_tol: float = 5e-3,
                     visibility_res: int | None = None) -> torch.Tensor:
    """P: flat pixel index (row * w + col) of each vertex in each view, -1 where it is not visible.

    V : (N,3) or (B,N,3) float tensor;  F : (F,3) long;  resolution : int or (h, w), any size
    (8, 16, 32 for attention maps);  fragments : Fragments of these vertices and cameras at any
    resolution (reused for visibility instead of rasterising again).  Returns (B,N) long.
    """
    F, (h, w) = check_inputs(V, F, cameras, resolution)
    if depth_tol < 0:
        raise ValueError(f"depth_tol must be >= 0, got {depth_tol}")
    with torch.no_grad():
        Vd = V.detach()
        if fragments is None:
            fine = max(h, w, visibility_res or _DEFAULT_VIS_RES)
            fragments = rasterize(Vd, F, cameras, fine)
        elif fragments.face_id.shape[0] != len(cameras):
            raise ValueError(f"fragments hold {fragments.face_id.shape[0]} views, cameras {len(cameras)}")
        visible, x, y = _visibility(Vd, F, cameras, fragments, depth_tol)
        col = torch.floor(x * (w / fragments.face_id.shape[2])).to(torch.int64)
        row = torch.floor(y * (h / fragments.face_id.shape[1])).to(torch.int64)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        visible &= inside
        return torch.where(visible, row * w + col, torch.full_like(row, -1))


def _visibility(V, F, cameras, frags: Fragments, depth_tol):
    """(B,N) visibility and continuous fine-pixel coordinates x, y of each vertex."""
    B, Hf, Wf = frags.face_id.shape
    N = V.shape[-2]
    clip = project(V, cameras)
    x, y, z, wv = screen_coords(clip, Hf, Wf)  # (B,N)
    col = torch.floor(x).to(torch.int64)
    row = torch.floor(y).to(torch.int64)
    ok = (wv > 0) & (z >= -1) & (z <= 1) & (col >= 0) & (col < Wf) & (row >= 0) & (row < Hf)
    bidx = torch.arange(B, device=V.device)[:, None].expand(B, N)
    face = frags.face_id[bidx, row.clamp(0, Hf - 1), col.clamp(0, Wf - 1)]  # (B,N)
    empty = face < 0
    tri = F[face.clamp(min=0)]  # (B,N,3)
    vid = torch.arange(N, device=V.device)[None, :, None]
    own = (tri == vid).any(-1)
    # depth of the covering face's plane at the vertex's exact screen position (1/w is affine on screen)
    tx = torch.gather(x, 1, tri.reshape(B, -1)).reshape(B, N, 3)
    ty = torch.gather(y, 1, tri.reshape(B, -1)).reshape(B, N, 3)
    tw = torch.gather(wv, 1, tri.reshape(B, -1)).reshape(B, N, 3)
    dx, dy = tx - x[..., None], ty - y[..., None]
    l0 = dx[..., 1] * dy[..., 2] - dx[..., 2] * dy[..., 1]
    l1 = dx[..., 2] * dy[..., 0] - dx[..., 0] * dy[..., 2]
    l2 = dx[..., 0] * dy[..., 1] - dx[..., 1] * dy[..., 0]
    lam = torch.stack([l0, l1, l2], -1)
    area = lam.sum(-1)
    inv_w = (lam / tw).sum(-1) / torch.where(area == 0, torch.ones_like(area), area)
    surface_w = 1.0 / inv_w.clamp(min=1e-30)
    in_front = (inv_w > 0) & (surface_w < wv * (1.0 - depth_tol))
    visible = ok & (empty | own | ~in_front)
    return visible, x, y


def splat_to_vertices(values: torch.Tensor, V: torch.Tensor, F: torch.Tensor, cameras: Cameras,
                      fragments: Fragments | None = None, *, mode: str = "nearest", depth_tol: float = 5e-3,
                      visibility_res: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """P^-1: push per-pixel values of every view onto the vertices visible there.

    values : (B,h,w) float tensor (one map per camera, e.g. attention rows at 16x16).
    mode : "nearest" reads the pixel P gives (the paper's map); "bilinear" interpolates the map at
    the vertex's exact projected position (smoother on coarse maps; visibility is the same).
    Returns sums (N,) (same dtype as values, differentiable w.r.t. them) and counts (N,) long:
    the number of views in which each vertex was visible; ``sums / counts.clamp(min=1)`` averages.
    """
    if not torch.is_tensor(values) or values.ndim != 3 or values.shape[0] != len(cameras):
        raise ValueError(f"values must be (B,h,w) with B={len(cameras)} cameras, got "
                         f"{tuple(values.shape) if torch.is_tensor(values) else type(values).__name__}")
    if mode not in ("nearest", "bilinear"):
        raise ValueError(f"mode must be 'nearest' or 'bilinear', got {mode!r}")
    B, h, w = values.shape
    P = vertex_pixel_map(V, F, cameras, (h, w), fragments, depth_tol=depth_tol,
                         visibility_res=visibility_res).to(values.device)
    vis = P >= 0
    if mode == "nearest":
        got = torch.gather(values.reshape(B, h * w), 1, P.clamp(min=0))
    else:
        with torch.no_grad():
            clip = project(V.detach(), cameras).to(values.device)
            ndc = clip[..., :2] / clip[..., 3:].clamp(min=1e-12)
            grid = torch.stack([ndc[..., 0], -ndc[..., 1]], -1).to(values.dtype)[:, None]  # row 0 = top
        got = Fn.grid_sample(values[:, None], grid, mode="bilinear", padding_mode="border",
                             align_corners=False)[:, 0, 0]
    sums = torch.where(vis, got, torch.zeros_like(got)).sum(0)
    return sums, vis.sum(0)


def rasterize_vertex_field(field: torch.Tensor, V: torch.Tensor, F: torch.Tensor, cameras: Cameras,
                           resolution, *, supersample: int | None = None,
                           fragments: Fragments | None = None) -> torch.Tensor:
    """Render a per-vertex scalar field into every view (barycentric interpolation, background 0).

    field : (N,) float tensor, or (N,C) for C fields at once (one interpolation);
    resolution : int or (h, w);  supersample : rasterise at
    ``supersample`` x the resolution and area-average down (default: enough for >= 64 samples
    across), so coarse masks weight each pixel by how much of it the surface covers.
    fragments : Fragments of these vertices and cameras at least as fine as that and an integer
    multiple of the resolution (a step's render): reused instead of rasterising, the supersample
    factor being their ratio. Returns (B,h,w), or (B,C,h,w) for (N,C), differentiable w.r.t.
    ``field`` (and V).
    """
    F, (h, w) = check_inputs(V, F, cameras, resolution)
    if not torch.is_tensor(field) or field.ndim not in (1, 2) or field.shape[0] != V.shape[-2]:
        raise ValueError(f"field must be a (N,) or (N,C) tensor with N={V.shape[-2]}, got "
                         f"{tuple(field.shape) if torch.is_tensor(field) else type(field).__name__}")
    ss = supersample if supersample is not None else max(1, math.ceil(64 / max(h, w)))
    if ss < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    if fragments is not None and supersample is None and reusable_for(fragments, (h, w), ss):
        frags, ss = fragments, fragments.face_id.shape[1] // h
    else:
        frags = rasterize(V, F, cameras, (h * ss, w * ss))
    B, table = len(cameras), field.to(V.dtype).reshape(field.shape[0], -1)
    vals = frags.interpolate(table)
    img = vals.new_zeros(B * h * ss * w * ss, table.shape[1]).index_put((frags.pix,), vals)
    img = img.reshape(B, h * ss, w * ss, -1).permute(0, 3, 1, 2).contiguous()  # the pooling kernel of (N,) fields
    if ss > 1:
        img = Fn.avg_pool2d(img, ss)
    return img[:, 0] if field.ndim == 1 else img


def reusable_for(fragments: Fragments, resolution, min_supersample: int = 1) -> bool:
    """Whether ``fragments`` can stand in for a rasterisation at ``resolution`` supersampled at
    least ``min_supersample`` times: their size is the same integer multiple of both sides."""
    h, w = _res(resolution)
    H, W = fragments.face_id.shape[1:]
    return H % h == 0 and W % w == 0 and H // h == W // w and H // h >= min_supersample


def fine_enough_for_visibility(fragments: Fragments, resolution, visibility_res: int | None = None) -> bool:
    """Whether ``fragments`` decide visibility at least as finely as ``vertex_pixel_map`` would by
    rasterising itself at ``resolution`` (max(h, w, visibility_res or 128))."""
    h, w = _res(resolution)
    return min(fragments.face_id.shape[1:]) >= max(h, w, visibility_res or _DEFAULT_VIS_RES)
