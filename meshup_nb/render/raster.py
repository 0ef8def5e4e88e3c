"""Rasterisation of triangle meshes into B views: face ids, barycentrics, depth.

The pure-torch path runs on any device. Visibility (which face covers which pixel centre) is
discrete and computed without autograd, like nvdiffrast's ``rasterize``: the pixel centres inside
every face's screen bounding box become candidate (face, pixel) pairs (faces grouped by how many:
small groups test a fixed grid by broadcasting, large faces are enumerated with
repeat_interleave/arange), tested with edge functions, and resolved by a z-buffer built with
``scatter_reduce('amin')`` on a packed int64 key (quantised NDC depth << 32 | face id, so equal
depths go to the lower face id). The barycentrics of the covered pixels are then
recomputed from the clip-space vertices with autograd (perspective-correct), so attributes
interpolated with them carry gradients to the vertices.

Pixel (row i, column j) samples the point (j + 0.5, i + 0.5) in pixel units; row 0 is the top of
the image (NDC y = +1). Faces with a vertex in front of the near plane are dropped, not clipped:
with the cameras of ``cameras.py`` (distance >= 2.5 half-extents) no face comes near it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch

from .cameras import Cameras

if TYPE_CHECKING:  # cache.py builds on face_adjacency here
    from .cache import RenderCache

__all__ = ["Fragments", "rasterize", "rasterize_clip", "project", "face_adjacency", "check_inputs", "screen_coords",
           "corner_table"]

_NO_KEY = torch.iinfo(torch.int64).max
_DEPTH_LEVELS = 2**31 - 2  # quantisation of NDC depth in the z-buffer key (31 bits, key stays positive)
_INSIDE_EPS = 1e-6  # barycentric slack so pixel centres on a shared edge are never missed by both faces


@dataclass
class Fragments:
    """What the rasteriser saw, per pixel of B views at resolution (H, W).

    face_id : (B,H,W) long, -1 on background.
    pix : (K,) long flat index into B*H*W of the covered pixels; pix_face : (K,) long their face;
    clip : (B,N,4) clip-space vertices (differentiable);  faces : (F,3) long, the faces rasterised.
    pix_bary : (K,3) perspective-correct barycentrics (differentiable w.r.t. the vertices);
    pix_depth : (K,) view-space depth (distance along the optical axis, differentiable); both are
    computed from ``clip`` on first use, so a caller that needs only their values
    (``detached_bary_depth``) never records them for autograd.
    ``bary`` (B,H,W,3) and ``depth`` (B,H,W) are the dense versions (0 on background).
    screen : the torch rasteriser's screen corners of every view-face, (6,B*F) [x0 x1 x2 y0 y1 y2],
    and (B,F) bool facing (counter-clockwise in NDC), computed from ``clip``; antialiasing reads
    them instead of computing them again. None from nvdiffrast and for ``select``.
    """

    face_id: torch.Tensor
    pix: torch.Tensor
    pix_face: torch.Tensor
    clip: torch.Tensor
    faces: torch.Tensor
    screen: tuple[torch.Tensor, torch.Tensor] | None = field(default=None, repr=False)
    # values of this object's own lazy properties, filled and read by its methods only
    _memo: dict = field(default_factory=dict, repr=False)

    @property
    def pix_bary(self) -> torch.Tensor:
        return self._differentiable()[0]

    @property
    def pix_depth(self) -> torch.Tensor:
        return self._differentiable()[1]

    def _differentiable(self):
        if "grad" not in self._memo:
            if not (self.clip.requires_grad and torch.is_grad_enabled()):  # nothing to record
                return self.detached_bary_depth()
            self._memo["grad"] = self._barycentrics()
        return self._memo["grad"]

    def detached_bary_depth(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(K,3) barycentrics and (K,) depth, the values of pix_bary / pix_depth without autograd."""
        if "nograd" not in self._memo:
            if "grad" in self._memo:
                self._memo["nograd"] = tuple(t.detach() for t in self._memo["grad"])
            else:
                with torch.no_grad():
                    self._memo["nograd"] = self._barycentrics()
        return self._memo["nograd"]

    def _barycentrics(self):
        H, W = self.face_id.shape[1:]
        return _barycentrics(self.clip, self.pixel_corners(), self.pixel_views(), self.pix, H, W)

    def pixel_views(self) -> torch.Tensor:
        """(K,) long: the view of each covered pixel."""
        if "views" not in self._memo:
            self._memo["views"] = torch.div(self.pix, self.face_id.shape[1] * self.face_id.shape[2],
                                             rounding_mode="floor")
        return self._memo["views"]

    def pixel_corners(self) -> torch.Tensor:
        """(3,K) long: the vertices of each covered pixel's face, corner by corner."""
        if "corners" not in self._memo:
            self._memo["corners"] = self.faces.t().index_select(1, self.pix_face)
        return self._memo["corners"]

    @property
    def resolution(self) -> tuple[int, int]:
        return tuple(self.face_id.shape[1:])

    @property
    def mask(self) -> torch.Tensor:
        """(B,H,W) bool coverage."""
        return self.face_id >= 0

    def select(self, views: torch.Tensor) -> Fragments:
        """The fragments of a subset of the views, in the given order. views : (B',) long indices."""
        views = torch.as_tensor(views, dtype=torch.long, device=self.face_id.device)
        B, H, W = self.face_id.shape
        new_index = torch.full((B,), -1, dtype=torch.long, device=views.device)
        new_index[views] = torch.arange(len(views), device=views.device)
        b = torch.div(self.pix, H * W, rounding_mode="floor")
        keep = new_index[b] >= 0
        order = torch.argsort(new_index[b[keep]], stable=True)  # view-major, like the rasteriser's
        pix = (new_index[b[keep]] * (H * W) + self.pix[keep] % (H * W))[order]
        sub = Fragments(face_id=self.face_id[views], pix=pix, pix_face=self.pix_face[keep][order],
                        clip=self.clip[views], faces=self.faces)
        for name, values in self._memo.items():  # per-pixel rows: the same pixels, same order
            if name in ("grad", "nograd"):
                sub._memo[name] = tuple(v[keep][order] for v in values)
            elif name == "corners":
                sub._memo[name] = values[:, keep][:, order]
        return sub

    def _scatter(self, values: torch.Tensor, name: str) -> torch.Tensor:
        if name not in self._memo:
            B, H, W = self.face_id.shape
            out = values.new_zeros((B * H * W,) + values.shape[1:])
            self._memo[name] = out.index_put((self.pix,), values).reshape((B, H, W) + values.shape[1:])
        return self._memo[name]

    @property
    def bary(self) -> torch.Tensor:
        return self._scatter(self.pix_bary, "bary")

    @property
    def depth(self) -> torch.Tensor:
        return self._scatter(self.pix_depth, "depth")

    def interpolate(self, attr: torch.Tensor) -> torch.Tensor:
        """Barycentric interpolation of per-vertex attributes at the covered pixels.

        attr : (N,C) or (B,N,C). Returns (K,C).
        """
        return self.interpolate_with(self.pix_bary, attr)

    def interpolate_with(self, bary: torch.Tensor, attr: torch.Tensor) -> torch.Tensor:
        """``interpolate`` with given (K,3) barycentrics (e.g. ``detached_bary_depth()[0]``)."""
        tri = self.pixel_corners()  # (3,K)
        if attr.ndim == 3:  # per-view attributes: rows b * N + vertex of the flattened table
            tri = tri + (self.pixel_views() * attr.shape[1])[None, :]
            attr = attr.reshape(-1, attr.shape[-1])
        # channels first, (C,K): every product runs along the long, contiguous axis; corner by
        # corner, index_select's backward is an index_add
        table, rows = attr.t().contiguous(), bary.t()
        out = rows[0] * table.index_select(1, tri[0])
        for k in (1, 2):
            out = out + rows[k] * table.index_select(1, tri[k])
        return out.t()


def project(V: torch.Tensor, cameras: Cameras) -> torch.Tensor:
    """World vertices to clip space. V : (N,3) or (B,N,3). Returns (B,N,4)."""
    full = cameras.full.to(dtype=V.dtype, device=V.device)
    R, t = full[:, :, :3], full[:, :, 3]
    if V.ndim == 2:
        return torch.einsum("bij,nj->bni", R, V) + t[:, None, :]
    return torch.einsum("bij,bnj->bni", R, V) + t[:, None, :]


def check_inputs(V, F, cameras, resolution):
    """Check the common inputs of the raster ops; returns F as (F,3) int64 on V's device and (H, W)."""
    if not torch.is_tensor(V) or not torch.is_floating_point(V):
        raise TypeError(f"V must be a float tensor (N,3) or (B,N,3), got {type(V).__name__}"
                        f"{'' if not torch.is_tensor(V) else ' of dtype ' + str(V.dtype)}")
    if V.ndim not in (2, 3) or V.shape[-1] != 3:
        raise ValueError(f"V must be (N,3) or (B,N,3), got shape {tuple(V.shape)}")
    if not isinstance(cameras, Cameras):
        raise TypeError(f"cameras must be a meshup_nb.render.Cameras, got {type(cameras).__name__}")
    if V.ndim == 3 and V.shape[0] != len(cameras):
        raise ValueError(f"batched V has {V.shape[0]} vertex sets but there are {len(cameras)} cameras")
    if not torch.is_tensor(F) or F.dtype not in (torch.int64, torch.int32) or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"F must be an (F,3) integer tensor, got "
                         f"{tuple(F.shape) if torch.is_tensor(F) else type(F).__name__}")
    if F.numel() and (int(F.min()) < 0 or int(F.max()) >= V.shape[-2]):
        raise ValueError(f"F indexes vertices in [{int(F.min())}, {int(F.max())}] but V has {V.shape[-2]}")
    if isinstance(resolution, int):
        resolution = (resolution, resolution)
    H, W = (int(r) for r in resolution)
    if H < 1 or W < 1:
        raise ValueError(f"resolution must be positive, got {resolution}")
    return F.to(device=V.device, dtype=torch.int64), (H, W)


def rasterize(V: torch.Tensor, F: torch.Tensor, cameras: Cameras, resolution, *,
              backend: str = "auto", cull_backfaces: bool = False, cache: RenderCache | None = None) -> Fragments:
    """Rasterise a mesh into every camera.

    V : (N,3) or (B,N,3) float tensor (B = len(cameras));  F : (F,3) long tensor;
    resolution : int or (H, W);  backend : "auto" | "torch" | "nvdiffrast" ("auto" takes nvdiffrast
    when it is importable and V is on CUDA);  cull_backfaces : drop faces wound clockwise on screen
    (only safe for closed, consistently oriented meshes);  cache : a ``RenderCache`` kept for the
    renders of this mesh (it holds nvdiffrast's context), or None.
    """
    F, (H, W) = check_inputs(V, F, cameras, resolution)
    return rasterize_clip(project(V, cameras), F, (H, W), backend=backend, cull_backfaces=cull_backfaces, cache=cache)


def rasterize_clip(clip: torch.Tensor, F: torch.Tensor, resolution: tuple[int, int], *, backend: str = "auto",
                   cull_backfaces: bool = False, cache: RenderCache | None = None) -> Fragments:
    """``rasterize`` from clip-space vertices (B,N,4) (``project``), for callers that keep the clip
    coordinates (shading's antialiasing). F : (F,3) int64 on clip's device (``check_inputs``)."""
    H, W = resolution
    if _pick_backend(backend, clip.device) == "nvdiffrast":
        return _raster_nvdiffrast(clip, F, H, W, cull_backfaces, cache)
    return _raster_torch(clip, F, H, W, cull_backfaces)


def _pick_backend(backend: str, device: torch.device) -> str:
    if backend not in ("auto", "torch", "nvdiffrast"):
        raise ValueError(f"backend must be 'auto', 'torch' or 'nvdiffrast', got {backend!r}")
    if backend == "torch":
        return "torch"
    if device.type != "cuda":
        if backend == "nvdiffrast":
            raise RuntimeError(f"backend='nvdiffrast' needs CUDA tensors, but V is on {device}; "
                               "use backend='torch' (or 'auto') on the CPU")
        return "torch"
    try:
        import nvdiffrast.torch  # noqa: F401
    except ImportError as exc:
        if backend == "nvdiffrast":
            raise RuntimeError("backend='nvdiffrast' asked for but nvdiffrast is not importable "
                               f"({exc}); install it or use backend='torch'") from exc
        return "torch"
    return "nvdiffrast"


def screen_coords(clip: torch.Tensor, H: int, W: int):
    """Clip (…,4) -> pixel-unit x (right), y (down), NDC z, w at an (H, W) raster."""
    w = clip[..., 3]
    inv_w = 1.0 / torch.where(w.abs() < 1e-12, torch.full_like(w, 1e-12), w)
    x = (clip[..., 0] * inv_w + 1.0) * (0.5 * W)
    y = (1.0 - clip[..., 1] * inv_w) * (0.5 * H)
    return x, y, clip[..., 2] * inv_w, w


# Faces are grouped by how many pixel centres their bounding box holds; a group with capacity C
# tests a fixed (faces, C) grid of candidates by broadcasting, which avoids gathering per-candidate
# face data. Measured here (20k faces, 16 views, 128^2): almost all faces fall in the first groups.
_CAPACITIES = (1, 2, 4, 9, 16)


def corner_table(values: list[torch.Tensor], F: torch.Tensor) -> list[list[torch.Tensor]]:
    """Per-vertex (B,N) tensors -> for each, the three corners as flat (B*F,) vectors.
    index_select on 2-D tensors is several times faster on the CPU than advanced indexing."""
    return [[v.index_select(1, F[:, k]).reshape(-1) for k in range(3)] for v in values]


# Views are independent, so they are rasterised a few at a time: with about this many view-faces
# per chunk the per-face arrays stay in the CPU cache; measured here (20k faces, 16 views, 128^2,
# one thread): 20% less CPU time than all views at once, and one view at a time lost it again.
_CHUNK_VIEW_FACES = 65536


@torch.no_grad()
def _visibility(clip: torch.Tensor, F: torch.Tensor, H: int, W: int, cull_backfaces: bool):
    """Z-buffer resolve. Returns face_id (B,H,W) long, pix (K,) long, pix_face (K,) long and the
    screen corners of every view-face, (6,B*F) [x0 x1 x2 y0 y1 y2], with facing (B,F) bool
    (counter-clockwise in NDC), which the antialias pass reads too."""
    B = clip.shape[0]
    per = max(1, _CHUNK_VIEW_FACES // max(1, F.shape[0]))
    if B <= per:
        return _visibility_views(clip, F, H, W, cull_backfaces)
    parts = [_visibility_views(clip[i:i + per], F, H, W, cull_backfaces) for i in range(0, B, per)]
    pix = torch.cat([p[1] + i * per * H * W for i, p in enumerate(parts)])
    return (torch.cat([p[0] for p in parts]), pix, torch.cat([p[2] for p in parts]),
            torch.cat([p[3] for p in parts], 1), torch.cat([p[4] for p in parts]))


def _visibility_views(clip: torch.Tensor, F: torch.Tensor, H: int, W: int, cull_backfaces: bool):
    """``_visibility`` of a batch of views at once."""
    B = clip.shape[0]
    nF = F.shape[0]
    dev = clip.device
    x, y, z, w = screen_coords(clip, H, W)  # (B,N)
    X, Y, Z, Wc = corner_table([x, y, z, w], F)  # each 3 corners of (B*F,)
    e1x, e1y, e2x, e2y = X[1] - X[0], Y[1] - Y[0], X[2] - X[0], Y[2] - Y[0]
    area = e1x * e2y - e2x * e1y  # screen (y down): < 0 for faces counter-clockwise in NDC (front)
    zmin = torch.minimum(torch.minimum(Z[0], Z[1]), Z[2])
    wmin = torch.minimum(torch.minimum(Wc[0], Wc[1]), Wc[2])
    ok = (zmin >= -1.0) & (wmin > 0) & (zmin <= 1.0) & (area != 0)
    if cull_backfaces:
        ok &= area < 0
    # pixel columns j with j + 0.5 inside [xmin, xmax]; clamping first keeps huge faces finite
    xmin = torch.minimum(torch.minimum(X[0], X[1]), X[2]).clamp_(-1.0, W + 1.0)
    xmax = torch.maximum(torch.maximum(X[0], X[1]), X[2]).clamp_(-1.0, W + 1.0)
    ymin = torch.minimum(torch.minimum(Y[0], Y[1]), Y[2]).clamp_(-1.0, H + 1.0)
    ymax = torch.maximum(torch.maximum(Y[0], Y[1]), Y[2]).clamp_(-1.0, H + 1.0)
    j0 = torch.ceil(xmin - 0.5).clamp_(min=0)
    i0 = torch.ceil(ymin - 0.5).clamp_(min=0)
    nx = (torch.floor(xmax - 0.5).clamp_(max=W - 1) - j0 + 1).clamp_(min=0)
    ny = (torch.floor(ymax - 0.5).clamp_(max=H - 1) - i0 + 1).clamp_(min=0)
    count = torch.where(ok, nx * ny, torch.zeros_like(nx))
    face_id = torch.full((B * H * W,), _NO_KEY, dtype=torch.int64, device=dev)
    # group 0: no pixel centre; group g: count in (cap[g-1], cap[g]]; the last: larger faces.
    # A lookup table and one stable sort (ids stay ascending within a group): bucketize and one
    # mask + nonzero per group were 4x and 3x slower here (327k view-faces, one thread)
    top = _CAPACITIES[-1] + 1
    lut = torch.bucketize(torch.arange(top + 1, device=dev), torch.tensor((0,) + _CAPACITIES, device=dev))
    group = lut.to(torch.uint8).index_select(0, count.to(torch.int64).clamp_(max=top))
    order = torch.argsort(group, stable=True)
    ends = torch.cumsum(torch.bincount(group, minlength=len(_CAPACITIES) + 2), 0).tolist()
    # Plane equations of every view-face at once (elementwise), then each group's rows gathered
    first = torch.arange(B, dtype=torch.float64, device=dev)[:, None] * (H * W)
    first = (first + (i0.double() * W + j0.double()).reshape(B, nF)).reshape(-1)  # top-left pixel, exact
    table = _planes(X[0], e1x, e2x, Y[0], e1y, e2y, Z[0], Z[1] - Z[0], Z[2] - Z[0], j0, i0, nx, count)
    face_of = torch.arange(nF, device=dev).repeat(B)  # each view-face's face, gathered: cheaper than sel % nF
    pix_hits, key_hits = [], []
    for g, cap in enumerate(_CAPACITIES + (None,), start=1):
        sel = order[ends[g - 1]:ends[g]]  # flat (view, face) ids of this group
        if sel.numel():
            coef = table.index_select(1, sel)
            face = face_of.index_select(0, sel)
            p, k = _test_group(coef, first.index_select(0, sel).to(torch.int64), face, cap, W)
            pix_hits.append(p)
            key_hits.append(k)
    if not pix_hits:
        empty = torch.zeros(0, dtype=torch.int64, device=dev)
        return face_id.fill_(-1).reshape(B, H, W), empty, empty, torch.stack(X + Y), (area < 0).reshape(B, nF)
    pix_all = torch.cat(pix_hits)
    face_id.scatter_reduce_(0, pix_all, torch.cat(key_hits), reduce="amin", include_self=True)
    covered = face_id != _NO_KEY
    pix = torch.nonzero(covered).squeeze(1)
    pix_face = face_id.index_select(0, pix) & 0xFFFFFFFF
    face_id = torch.full_like(face_id, -1).index_put_((pix,), pix_face)
    return face_id.reshape(B, H, W), pix, pix_face, torch.stack(X + Y), (area < 0).reshape(B, nF)


def _planes(x0, dx1, dx2, y0, dy1, dy2, z0, dz1, dz2, j0, i0, nx, cnt) -> torch.Tensor:
    """Per-face corner-0 position, edges, depths and bounding boxes (each (S,)) -> (11,S): the
    plane equations of l1, l2 and NDC z relative to the face's bounding-box corner pixel centre
    (value there, x slope, y slope, for each), then nx and the count of pixel centres."""
    inv_a = 1.0 / (dx1 * dy2 - dx2 * dy1)
    l1x, l1y = dy2 * inv_a, -dx2 * inv_a
    l2x, l2y = -dy1 * inv_a, dx1 * inv_a
    zx, zy = dz1 * l1x + dz2 * l2x, dz1 * l1y + dz2 * l2y
    ox, oy = j0 + 0.5 - x0, i0 + 0.5 - y0
    return torch.stack([l1x * ox + l1y * oy, l1x, l1y, l2x * ox + l2y * oy, l2x, l2y,
                        z0 + zx * ox + zy * oy, zx, zy, nx, cnt])


def _test_group(coef, first, face, cap, W):
    """Inside test of a group of faces over their bounding-box pixel centres.

    coef : (11,S) per-face planes and counts (see _planes); first : (S,) long flat index of each
    face's top-left candidate pixel; face : (S,) long face ids; W : image width;
    cap : fixed candidates per face, or None for the remaining large faces (enumerated exactly).
    Returns flat pixel indices and z-buffer keys of the (face, pixel) pairs that pass.
    """
    if cap is not None:
        # (C,S) grids, faces along the last axis: broadcasting a (S,1) column against a short
        # last axis ran 4x slower here (no vectorised inner loop)
        k = torch.arange(cap, dtype=coef.dtype, device=coef.device)[:, None]  # (C,1)
        c = coef[:, None, :]  # (11,1,S)
        dy = torch.floor((k + 0.5) / c[9])
        dx = k - dy * c[9]
        l1 = c[0] + c[1] * dx + c[2] * dy
        l2 = c[3] + c[4] * dx + c[5] * dy
        zz = c[6] + c[7] * dx + c[8] * dy
        inside = (k < c[10]) & (l1 >= -_INSIDE_EPS) & (l2 >= -_INSIDE_EPS) & (l1 + l2 <= 1.0 + _INSIDE_EPS)
        inside &= (zz >= -1.0) & (zz <= 1.0)
        ki, fi = torch.nonzero(inside, as_tuple=True)
        hit = ki * coef.shape[1] + fi
        offset = (dy * W + dx).reshape(-1).index_select(0, hit)  # small integers, exact
        zh = zz.reshape(-1).index_select(0, hit)
    else:
        cnt = coef[10].to(torch.int64)
        M = int(cnt.sum())
        owner = torch.repeat_interleave(torch.arange(cnt.numel(), device=coef.device), cnt, output_size=M)
        local = torch.arange(M, device=coef.device) - (torch.cumsum(cnt, 0) - cnt).index_select(0, owner)
        c = coef.index_select(1, owner)
        nxo = c[9].to(torch.int64)
        dyi = torch.div(local, nxo, rounding_mode="floor")
        dx = (local - dyi * nxo).to(coef.dtype)
        dy = dyi.to(coef.dtype)
        l1 = c[0] + c[1] * dx + c[2] * dy
        l2 = c[3] + c[4] * dx + c[5] * dy
        zz = c[6] + c[7] * dx + c[8] * dy
        inside = (l1 >= -_INSIDE_EPS) & (l2 >= -_INSIDE_EPS) & (l1 + l2 <= 1.0 + _INSIDE_EPS)
        inside &= (zz >= -1.0) & (zz <= 1.0)
        hit = torch.nonzero(inside).squeeze(1)
        fi = owner.index_select(0, hit)
        offset = (dy * W + dx).index_select(0, hit)
        zh = zz.index_select(0, hit)
    pix = first.index_select(0, fi) + offset.to(torch.int64)
    q = ((zh.double() + 1.0) * (0.5 * _DEPTH_LEVELS)).to(torch.int64)
    return pix, (q << 32) | face.index_select(0, fi)


def _barycentrics(clip: torch.Tensor, tri: torch.Tensor, b: torch.Tensor, pix: torch.Tensor, H: int, W: int):
    """Differentiable perspective-correct barycentrics and depth of the covered pixels.
    tri : (3,K) their face's vertices, corner by corner; b : (K,) their view; pix : (K,) flat
    pixel index. Returns barycentrics (K,3) (the transpose of a contiguous (3,K)) and depth (K,).

    Every quantity is a contiguous (K,) vector: on the CPU, elementwise ops on columns sliced out
    of (K,3) tables ran several times slower here (strided, not vectorised)."""
    rem = pix - b * (H * W)
    row = torch.div(rem, W, rounding_mode="floor")
    col = rem - row * W
    # screen coordinates per vertex first, then gathered per corner with index_select: the
    # backward is an index_add into (B*N,), no zero-filled (K,...) buffers
    xv, yv, _, wv = screen_coords(clip, H, W)  # (B,N)
    xv, yv, wv = xv.reshape(-1), yv.reshape(-1), wv.reshape(-1)
    base = b * clip.shape[1]
    corners = [base + tri[k] for k in range(3)]
    x = [xv.index_select(0, c) for c in corners]
    y = [yv.index_select(0, c) for c in corners]
    w = [wv.index_select(0, c) for c in corners]
    sx = col.to(xv.dtype) + 0.5
    sy = row.to(xv.dtype) + 0.5
    # screen-space barycentrics from edge functions, then perspective correction with 1/w
    dx = [xk - sx for xk in x]
    dy = [yk - sy for yk in y]
    e0 = dx[1] * dy[2] - dx[2] * dy[1]
    e1 = dx[2] * dy[0] - dx[0] * dy[2]
    e2 = dx[0] * dy[1] - dx[1] * dy[0]
    l0, l1, l2 = e0 / w[0], e1 / w[1], e2 / w[2]
    inv = 1.0 / (l0 + l1 + l2)
    bary = torch.stack([l0 * inv, l1 * inv, l2 * inv]).t()
    depth = (e0 + e1 + e2) * inv  # sum_i bary_i w_i
    return bary, depth


def _raster_torch(clip, F, H, W, cull_backfaces) -> Fragments:
    face_id, pix, pix_face, corners, facing = _visibility(clip, F, H, W, cull_backfaces)
    return Fragments(face_id, pix, pix_face, clip, F, screen=(corners, facing))


def _raster_nvdiffrast(clip, F, H, W, cull_backfaces, cache: RenderCache | None) -> Fragments:
    """Visibility from nvdiffrast's CUDA rasteriser; barycentrics recomputed the same way as the
    torch path so both backends give identical gradients downstream."""
    import nvdiffrast.torch as dr

    ctx = dr.RasterizeCudaContext(device=clip.device) if cache is None else cache.nvdiffrast_context(clip.device)
    with torch.no_grad():
        rast, _ = dr.rasterize(ctx, clip.detach().float().contiguous(), F.to(torch.int32).contiguous(),
                               resolution=[H, W])
        tid = rast[..., 3].flip(1).to(torch.int64) - 1  # nvdiffrast's row 0 is the bottom
        if cull_backfaces:
            x, y, _, _ = screen_coords(clip.detach(), H, W)
            fx, fy = x[:, F], y[:, F]
            area = ((fx[..., 1] - fx[..., 0]) * (fy[..., 2] - fy[..., 0])
                    - (fx[..., 2] - fx[..., 0]) * (fy[..., 1] - fy[..., 0]))
            bidx = torch.arange(clip.shape[0], device=clip.device)[:, None, None].expand_as(tid)
            back = (tid >= 0) & (area[bidx, tid.clamp(min=0)] >= 0)
            tid = torch.where(back, torch.full_like(tid, -1), tid)
        flat = tid.reshape(-1)
        pix = torch.nonzero(flat >= 0).squeeze(1)
        pix_face = flat[pix]
    return Fragments(tid, pix, pix_face, clip, F)


def face_adjacency(F: torch.Tensor, n_vertices: int | None = None) -> torch.Tensor:
    """Neighbour across each edge. F : (F,3) long. Returns (F,3) long: entry [f, k] is the face
    sharing edge (F[f,k], F[f,(k+1)%3]), or -1 on boundary and non-manifold edges."""
    nF = F.shape[0]
    n = int(F.max()) + 1 if n_vertices is None else n_vertices
    a = F
    b = F.roll(-1, dims=1)
    lo, hi = torch.minimum(a, b).reshape(-1), torch.maximum(a, b).reshape(-1)
    key = lo * n + hi
    order = torch.argsort(key)
    ks = key[order]
    uniq, inv, counts = torch.unique_consecutive(ks, return_inverse=True, return_counts=True)
    adj = torch.full((3 * nF,), -1, dtype=torch.int64, device=F.device)
    # an edge shared by exactly two faces: each half points at the other half's face
    pair = counts[inv] == 2
    pos = torch.nonzero(pair).squeeze(1)
    first = torch.ones_like(pos, dtype=torch.bool)
    if pos.numel():
        first[1:] = ks[pos[1:]] != ks[pos[:-1]]
    p0 = pos[first]
    p1 = p0 + 1
    h0, h1 = order[p0], order[p1]
    adj[h0] = torch.div(h1, 3, rounding_mode="floor")
    adj[h1] = torch.div(h0, 3, rounding_mode="floor")
    return adj.reshape(nF, 3)
