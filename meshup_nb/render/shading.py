"""Differentiable multi-view rendering: grey Lambertian shading, analytic antialiasing, downsampling.

``render`` rasterises at ``raster_res``, shades the covered pixels (a headlight: point light at the
camera centre, plus ambient), composites over a white background, runs an analytic antialias pass
so colour and coverage depend continuously on the silhouette edges (nvdiffrast's idea: where two
neighbouring pixels see different surfaces and a silhouette edge of the front one crosses between
their centres, blend them by where it crosses), then area-averages down to ``out_res``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as Fn

from meshup_nb.config import check_fields, ranged

from .cache import RenderCache, Topology
from .cameras import Cameras
from .raster import (
    Fragments,
    check_inputs,
    corner_table,
    project,
    rasterize_clip,
    screen_coords,
)

__all__ = ["RenderConfig", "RenderOutput", "render", "face_normals", "vertex_normals", "antialias"]


@dataclass(frozen=True)
class RenderConfig:
    """Settings of ``render`` (frozen: ``dataclasses.replace`` to change); the ``render`` section
    of a DeformConfig."""

    raster_res: int = ranged(128, ge=1)  # measured here (speed on 2 cores); the paper rasterises at 512
    # DeepFloyd IF stage I input (paper); 32 for the bundled model. None: the denoiser's resolution,
    # which only a DeformConfig's render section may leave open (deform_config.resolve_config fills it)
    out_res: int | None = ranged(64, ge=1)
    background: float | tuple[float, float, float] = ranged(1.0, ge=0, le=1)  # white, paper / official code
    grey: float = ranged(0.5, ge=0, le=1)  # albedo of the untextured mesh, paper
    ambient: float = ranged(0.2, ge=0)  # light from everywhere; measured here: keeps grazing faces off black
    diffuse: float = ranged(0.8, ge=0)  # headlight strength, ambient + diffuse = 1 so a facing surface is exactly `grey`
    # "face": true geometry, crisp edges on primitives (VTK's flat default); or "vertex"
    normals: Literal["face", "vertex"] = "face"
    two_sided: bool = True  # |n.l|: open meshes and flipped faces shade like VTK's two-sided lighting
    antialias: bool = True  # silhouette gradients; off only for quick previews
    backend: Literal["auto", "torch", "nvdiffrast"] = "auto"  # nvdiffrast: CUDA only
    cull_backfaces: bool = False  # only safe for closed, consistently oriented meshes

    def __post_init__(self) -> None:
        check_fields(self)
        if self.out_res is not None and self.out_res > self.raster_res:
            raise ValueError(f"out_res={self.out_res} exceeds raster_res={self.raster_res}; "
                             "rasterise at least at the output resolution")


@dataclass
class RenderOutput:
    """images : (B,3,out,out) in [0,1];  mask : (B,1,out,out) coverage in [0,1];
    fragments : the raster_res Fragments (face ids, barycentrics, depth)."""

    images: torch.Tensor
    mask: torch.Tensor
    fragments: Fragments


def _area_normals(V: torch.Tensor, F: torch.Tensor) -> torch.Tensor:
    """Face normals scaled by twice the face area (torch, for autograd; the numpy version is
    ``meshup_nb.mesh.double_areas_and_normals``). V : (N,3) or (B,N,3). Returns (F,3) / (B,F,3)."""
    v0, v1, v2 = V[..., F[:, 0], :], V[..., F[:, 1], :], V[..., F[:, 2], :]
    return torch.linalg.cross(v1 - v0, v2 - v0)


def face_normals(V: torch.Tensor, F: torch.Tensor) -> torch.Tensor:
    """Unit face normals (counter-clockwise winding). V : (N,3) or (B,N,3). Returns (F,3) / (B,F,3)."""
    return Fn.normalize(_area_normals(V, F), dim=-1, eps=1e-20)


def vertex_normals(V: torch.Tensor, F: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals. V : (N,3) or (B,N,3). Returns the shape of V."""
    n = _area_normals(V, F)
    out = torch.zeros_like(V)
    for k in range(3):
        out = out.index_add(-2, F[:, k], n)
    return Fn.normalize(out, dim=-1, eps=1e-20)


def _check_config(config: RenderConfig) -> None:
    if config.out_res is None:
        raise ValueError("RenderConfig.out_res=None means the denoiser's resolution, which only a DeformConfig fills "
                         "in (deform_config.resolve_config); give render() an out_res")


def render(V: torch.Tensor, F: torch.Tensor, cameras: Cameras, config: RenderConfig | None = None,
           colors: torch.Tensor | None = None, *, face_colors: torch.Tensor | None = None,
           cache: RenderCache | None = None) -> RenderOutput:
    """Render a mesh into every camera, differentiably w.r.t. V (shading and silhouettes).

    V : (N,3) or (B,N,3) float tensor;  F : (F,3) long;  cameras : B cameras;
    colors : optional (N,3) or (B,N,3) per-vertex albedo in [0,1] (replaces ``config.grey``);
    face_colors : optional (F,3) or (B,F,3) per-face albedo;  cache : a ``RenderCache`` the caller
    keeps for the renders of this mesh (its topology, nvdiffrast's context), or None to compute
    them for this call.
    """
    config = config or RenderConfig()
    _check_config(config)
    F, (H, W) = check_inputs(V, F, cameras, config.raster_res)
    if colors is not None and face_colors is not None:
        raise ValueError("pass colors (per vertex) or face_colors (per face), not both")
    for name, c, n in (("colors", colors, V.shape[-2]), ("face_colors", face_colors, F.shape[0])):
        if c is not None and (c.shape[-1] != 3 or c.shape[-2] != n or c.ndim not in (2, 3)):
            raise ValueError(f"{name} must be ({n},3) or (B,{n},3), got {tuple(c.shape)}")
    clip = project(V, cameras)
    frags = rasterize_clip(clip, F, (H, W), backend=config.backend, cull_backfaces=config.cull_backfaces, cache=cache)
    B = len(cameras)
    dt = V.dtype
    bg = torch.as_tensor(config.background, dtype=dt, device=V.device).expand(3)
    rgba = _shade(V, F, cameras, frags, config, colors, face_colors)  # (K,4)
    base = torch.cat([bg, bg.new_zeros(1)]).expand(B * H * W, 4)
    img = base.index_copy(0, frags.pix, rgba)  # backward: an index_select, not advanced indexing
    if config.antialias:
        img = antialias(img, frags, clip, F, covered=rgba, topology=None if cache is None else cache.topology(F))
    # several neighbours can blend into one sliver pixel: keep colours and coverage in [0, 1]
    img = _downsample(img.reshape(B, H, W, 4), config.out_res, clamp=config.antialias).permute(0, 3, 1, 2)
    return RenderOutput(img[:, :3], img[:, 3:], frags)


def _shade(V, F, cameras, frags, config, colors, face_colors):
    """(K,4) colour and coverage of the covered pixels."""
    b = frags.pixel_views()
    f = frags.pix_face
    if config.normals == "face" and colors is None and _lights_on_pixel_rays(cameras, V):
        # The headlight sits at the centre of projection and every shaded point on the ray through
        # its pixel centre, so the light direction eye - pos is that ray's for any V: its derivative
        # is exactly zero, and only the face normal carries gradient. The light is read off the
        # detached position (the formula below, to rounding), the normal is gathered per pixel
        # with index_select (backward: one index_add into (F,3)). Vectors are (3,K), components
        # first, so that every op runs along the long, contiguous axis.
        with torch.no_grad():
            pos = frags.interpolate_with(frags.detached_bary_depth()[0], V.detach()).t()
            eye = cameras.eye.to(dtype=V.dtype, device=V.device).t().index_select(1, b)
            d = eye - pos
            # Fn.normalize's formula, summed row by row (reductions over the short axis are slow)
            light = d / torch.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).clamp_min(1e-20)
        fn = face_normals(V, F)
        rows = f if fn.ndim == 2 else b * F.shape[0] + f
        n = fn.reshape(-1, 3).t().contiguous().index_select(1, rows)
        cos = (n[0] * light[0] + n[1] * light[1] + n[2] * light[2])[:, None]
    else:
        pos = frags.interpolate(V)
        if config.normals == "face":
            fn = face_normals(V, F)
            n = fn[f] if fn.ndim == 2 else fn[b, f]
        else:
            n = Fn.normalize(frags.interpolate(vertex_normals(V, F)), dim=-1, eps=1e-20)
        light = Fn.normalize(cameras.eye.to(dtype=V.dtype, device=V.device)[b] - pos, dim=-1, eps=1e-20)
        cos = (n * light).sum(-1, keepdim=True)
    cos = cos.abs() if config.two_sided else cos.clamp(min=0)
    shade = config.ambient + config.diffuse * cos
    if colors is not None:
        albedo = frags.interpolate(colors.to(V.dtype))
    elif face_colors is not None:
        fc = face_colors.to(V.dtype)
        albedo = fc[f] if fc.ndim == 2 else fc[b, f]
    else:
        albedo = torch.full_like(shade, config.grey)
    return torch.cat([(albedo * shade).expand(-1, 3), torch.ones_like(shade)], dim=1)


def _lights_on_pixel_rays(cameras: Cameras, V: torch.Tensor) -> bool:
    """Whether every camera's ``eye`` is its centre of projection (clip x = y = w = 0 there), so
    that the ray through any pixel centre passes through the headlight."""
    full = cameras.full.to(dtype=torch.float64, device=V.device)
    eye = torch.cat([cameras.eye.to(dtype=torch.float64, device=V.device),
                     torch.ones(len(cameras), 1, dtype=torch.float64, device=V.device)], 1)
    c = torch.einsum("bij,bj->bi", full, eye)[:, [0, 1, 3]]
    scale = full[:, [0, 1, 3]].abs().sum(-1) * eye.abs().amax(-1, keepdim=True)
    return bool((c.abs() <= _CENTRE_TOL * scale).all())


# relative slack of the centre-of-projection test: float32 cameras put the eye at clip w ~ 1e-7
# of the matrix scale; an eye 1e-4 off the centre tilts the light's ray by as little
_CENTRE_TOL = 1e-4


def _downsample(img: torch.Tensor, out_res: int, clamp: bool = False) -> torch.Tensor:
    """(B,H,W,C) -> (B,out_res,out_res,C) area average (bilinear with antialiasing when the sizes
    are not multiples), of ``img.clamp(0, 1)`` when ``clamp``."""
    B, H, W, C = img.shape
    if H % out_res == 0 and W % out_res == 0:
        return _ClampedAreaMean.apply(img, H // out_res, W // out_res, clamp)
    img = img.clamp(0.0, 1.0) if clamp else img
    out = Fn.interpolate(img.permute(0, 3, 1, 2), size=(out_res, out_res), mode="bilinear", antialias=True,
                         align_corners=False)
    return out.permute(0, 2, 3, 1)


class _ClampedAreaMean(torch.autograd.Function):
    """Mean over (fh, fw) pixel blocks of a (B,H,W,C) image, optionally clamped to [0, 1] first.

    Forward sums slices (whole contiguous rows first) in the layout the image is built in; the
    backward spreads each output gradient over its block, masked where the clamp was active (the
    gradient of torch.clamp: passed where 0 <= x <= 1), in one dense pass. Autograd through
    clamp, avg_pool2d (channels_last) or slice sums made several dense (B,H,W,C) buffers here."""

    @staticmethod
    def forward(ctx, img, fh: int, fw: int, clamp: bool):
        B, H, W, C = img.shape
        h, w = H // fh, W // fw
        mask = None
        if clamp:
            if ctx.needs_input_grad[0]:
                mask = (img >= 0.0) & (img <= 1.0)
            img = img.clamp(0.0, 1.0)
        ctx.save_for_backward(mask)
        ctx.blocks = (fh, fw)
        if (fh, fw) == (1, 1):
            return img.clone() if not clamp else img
        rows = img.reshape(B * h, fh, W * C)
        acc = rows[:, 0]
        for i in range(1, fh):
            acc = acc + rows[:, i]
        cols = acc.reshape(B * h, w, fw, C)
        acc = cols[:, :, 0]
        for j in range(1, fw):
            acc = acc + cols[:, :, j]
        return (acc * (1.0 / (fh * fw))).reshape(B, h, w, C)

    @staticmethod
    def backward(ctx, grad):
        (mask,) = ctx.saved_tensors
        fh, fw = ctx.blocks
        B, h, w, C = grad.shape
        g = (grad * (1.0 / (fh * fw))).reshape(B, h, 1, w, 1, C).expand(B, h, fh, w, fw, C)
        g = g.reshape(B, h * fh, w * fw, C)
        if mask is not None:
            g = torch.where(mask, g, torch.zeros((), dtype=g.dtype, device=g.device))
        return g, None, None, None


def _near_silhouettes(x, y, facing, topo: Topology, H: int, W: int) -> torch.Tensor:
    """(B,H,W) bool: pixels whose centre lies within one pixel of the bounding box of a silhouette
    edge of its view. Only pairs of such pixels can have a silhouette between their centres.
    The pixels an edge's bounding box touches are marked, then the marks grow by one pixel."""
    B, N = x.shape
    other = topo.edge_other
    sil = facing.index_select(1, topo.edge_face) != facing.index_select(1, other.clamp(min=0))  # (B,E)
    if topo.has_boundary:
        sil |= (other < 0)[None, :]
    b, e = torch.nonzero(sil, as_tuple=True)
    xf, yf = x.reshape(-1), y.reshape(-1)
    v0, v1 = b * N + topo.edge_v0.index_select(0, e), b * N + topo.edge_v1.index_select(0, e)
    x0, x1, y0, y1 = xf.index_select(0, v0), xf.index_select(0, v1), yf.index_select(0, v0), yf.index_select(0, v1)
    j0 = torch.floor(torch.minimum(x0, x1).clamp(-1.0, W + 1.0)).clamp_(min=0).to(torch.int64)
    j1 = torch.floor(torch.maximum(x0, x1).clamp(-1.0, W + 1.0)).clamp_(max=W - 1).to(torch.int64)
    i0 = torch.floor(torch.minimum(y0, y1).clamp(-1.0, H + 1.0)).clamp_(min=0).to(torch.int64)
    i1 = torch.floor(torch.maximum(y0, y1).clamp(-1.0, H + 1.0)).clamp_(max=H - 1).to(torch.int64)
    nx = (j1 - j0 + 1).clamp_(min=0)
    cnt = nx * (i1 - i0 + 1).clamp_(min=0)
    M = int(cnt.sum())
    owner = torch.repeat_interleave(torch.arange(cnt.numel(), device=x.device), cnt, output_size=M)
    first = (b * H + i0) * W + j0  # the box's top-left pixel
    local = torch.arange(M, device=x.device) - (torch.cumsum(cnt, 0) - cnt).index_select(0, owner)
    nxo = nx.index_select(0, owner)
    dy = torch.div(local, nxo, rounding_mode="floor")
    pix = first.index_select(0, owner) + local + dy * (W - nxo)  # row dy, column local - dy * nxo
    mark = torch.zeros(B * H * W, dtype=torch.bool, device=x.device).index_fill_(0, pix, True).reshape(B, H, W)
    # grow by one pixel (a 3x3 max filter) with shifted ORs: several times cheaper than max_pool2d
    grown = mark.clone()
    grown[:, :, 1:] |= mark[:, :, :-1]
    grown[:, :, :-1] |= mark[:, :, 1:]
    out = grown.clone()
    out[:, 1:] |= grown[:, :-1]
    out[:, :-1] |= grown[:, 1:]
    return out


_MAX_WALK = 8  # faces crossed between two pixel centres; measured here: enough at 56k faces, 128^2


def antialias(img: torch.Tensor, frags: Fragments, clip: torch.Tensor, F: torch.Tensor, *,
              covered: torch.Tensor | None = None, topology: Topology | None = None) -> torch.Tensor:
    """Analytic silhouette antialiasing of a flat (B*H*W, C) image (nvdiffrast-style).

    covered : optional (K,C), the rows of img at ``frags.pix`` (what img was composed from): the
    blended colours are then read from it where a pixel is covered, so that backward fills a
    (K,C) gradient buffer instead of a dense (B*H*W,C) one; the result is the same.
    topology : F's ``Topology`` (``RenderCache.topology``); built here when None.

    For every horizontally or vertically adjacent pixel pair that sees different faces, take the
    front one (smaller depth; background is infinitely far) and walk from its face along the segment
    between the two pixel centres, through neighbouring faces, to the first silhouette edge (a
    boundary edge, or one whose neighbour faces the other way in this view). Walking, rather than
    testing only the front pixel's own face, finds the outline of fine meshes, where it belongs to
    thin faces at the rim that cover no pixel centre. If that edge crosses at fraction s from the
    front centre, add (s - 1/2)(c_front - c_other) to the back pixel when s > 1/2 (the surface spills
    into it) or to the front pixel when s < 1/2 (it does not reach the midpoint). Each edge is used
    only by the pairs most perpendicular to it, so a diagonal edge is not blended twice. Colour and
    coverage then move continuously with the outline, which gives d(image)/d(vertices) there.
    """
    B, H, W = frags.face_id.shape
    dev = img.device
    F = F.to(device=dev, dtype=torch.int64)
    targets, ends, alphas = [], [], []
    with torch.no_grad():
        topo = Topology(F) if topology is None else topology
        x, y, _, _ = screen_coords(clip.detach(), H, W)  # (B,N)
        nF = F.shape[0]
        if frags.screen is not None and clip is frags.clip and frags.faces is F:
            corners, facing = frags.screen  # the torch rasteriser's, the same formula
        else:
            X, Y = corner_table([x, y], F)  # 3 corners of (B*F,) each
            facing = (((X[1] - X[0]) * (Y[2] - Y[0]) - (X[2] - X[0]) * (Y[1] - Y[0])) < 0).reshape(B, nF)
            corners = torch.stack(X + Y)  # (6, B*F): [x0 x1 x2 y0 y1 y2], the table the walk reads
        near = _near_silhouettes(x, y, facing, topo, H, W).reshape(-1)
        depth = torch.full((B * H * W,), float("inf"), dtype=img.dtype, device=dev)
        depth.index_put_((frags.pix,), frags.detached_bary_depth()[1].to(img.dtype))
        fid_flat = frags.face_id.reshape(-1)
        cand = torch.nonzero(near).squeeze(1)
        cand_b = torch.div(cand, H * W, rounding_mode="floor")
        cand_row = torch.div(cand - cand_b * (H * W), W, rounding_mode="floor")
        cand_col = cand - cand_b * (H * W) - cand_row * W
        cand_table = torch.stack([cand, cand_b, cand_row, cand_col], 1)  # (C,4), subsets gathered by row
    xg = yg = None
    for axis in (0, 1):  # 0: neighbour to the right, 1: neighbour below
        with torch.no_grad():
            step = 1 if axis == 0 else W
            rows = cand_table[(cand_col < W - 1) if axis == 0 else (cand_row < H - 1)]
            pa = rows[:, 0]
            pb = pa + step
            fa, fb = fid_flat.index_select(0, pa), fid_flat.index_select(0, pb)
            keep = torch.nonzero(near.index_select(0, pb) & (fa != fb)).squeeze(1)
            rows, pb, fa, fb = rows.index_select(0, keep), pb.index_select(0, keep), fa[keep], fb[keep]
            pa, bb, ii, jj = rows.unbind(1)
            a_front = depth.index_select(0, pa) < depth.index_select(0, pb)
            front = torch.where(a_front, pa, pb)
            other = torch.where(a_front, pb, pa)
            sign = torch.where(a_front, 1.0, -1.0).to(img.dtype)  # front -> other along the axis
            # along (u) and across (v) coordinates of the two pixel centres' line
            if axis == 0:
                uc = jj.to(img.dtype) + 0.5 + torch.where(a_front, 0.0, 1.0).to(img.dtype)
                vc = ii.to(img.dtype) + 0.5
            else:
                uc = ii.to(img.dtype) + 0.5 + torch.where(a_front, 0.0, 1.0).to(img.dtype)
                vc = jj.to(img.dtype) + 0.5
            hit_pair, hit_face, hit_edge = _walk(bb, torch.where(a_front, fa, fb), torch.where(a_front, fb, fa),
                                                 uc, vc, sign, corners, axis, topo.adj, facing)
        if hit_pair.numel() == 0:
            continue
        # differentiable crossing of the silhouette edge found, from the clip-space vertices: screen
        # coordinates of all vertices once, then gathered (backward: index_add into (B*N,))
        if xg is None:
            xg, yg, _, _ = screen_coords(clip, H, W)
            xg, yg = xg.reshape(-1), yg.reshape(-1)
        with torch.no_grad():
            bh = bb.index_select(0, hit_pair) * clip.shape[1]
            flat_f = F.reshape(-1)
            end0 = bh + flat_f.index_select(0, hit_face * 3 + hit_edge)
            end1 = bh + flat_f.index_select(0, hit_face * 3 + (hit_edge + 1) % 3)
        ex = torch.stack([xg.index_select(0, end0), xg.index_select(0, end1)], 1)  # (P,2)
        ey = torch.stack([yg.index_select(0, end0), yg.index_select(0, end1)], 1)
        eu, ev = (ex, ey) if axis == 0 else (ey, ex)
        with torch.no_grad():
            # the pass most perpendicular to the edge handles it
            du, dv = (eu[:, 1] - eu[:, 0]).abs(), (ev[:, 1] - ev[:, 0]).abs()
            mine = torch.nonzero((dv >= du) if axis == 0 else (dv > du)).squeeze(1)
        if mine.numel() == 0:
            continue
        eu, ev, hp = eu.index_select(0, mine), ev.index_select(0, mine), hit_pair.index_select(0, mine)
        u_cross = eu[:, 0] + (vc[hp] - ev[:, 0]) * (eu[:, 1] - eu[:, 0]) / (ev[:, 1] - ev[:, 0])
        s = (u_cross - uc[hp]) * sign[hp]
        fpix, opix = front.index_select(0, hp), other.index_select(0, hp)
        alpha = (s - 0.5)[:, None]
        targets.append(torch.where(alpha.detach()[:, 0] > 0, opix, fpix))
        ends.append(torch.stack([fpix, opix]))
        alphas.append(alpha)
    if not targets:
        return img
    # both passes blend the un-antialiased colours, gathered in one go: each gather from the dense
    # image costs a dense zero-filled gradient buffer in backward
    ends = torch.cat(ends, 1).reshape(-1)
    if covered is None:
        colours = img.index_select(0, ends)
    else:
        with torch.no_grad():
            row_of = torch.full((B * H * W,), -1, dtype=torch.int64, device=dev)
            row_of.index_copy_(0, frags.pix, torch.arange(frags.pix.numel(), device=dev))
            row = row_of.index_select(0, ends)
            on = (row >= 0)[:, None]
        colours = torch.where(on, covered.index_select(0, row.clamp(min=0)), img.detach().index_select(0, ends))
    colours = colours.reshape(2, -1, img.shape[1])
    return img.index_add(0, torch.cat(targets), torch.cat(alphas) * (colours[0] - colours[1]))


def _walk(bb, start, goal, uc, vc, sign, corners, axis, adj, facing):
    """Walk from face ``start`` along the line v = vc from u = uc (direction ``sign``) to the first
    silhouette edge crossed before the other pixel centre (s <= 1). Returns the indices of the pairs
    that found one, with that face and edge (k: from vertex k to vertex k+1).

    corners : (6,B*F) screen [x0 x1 x2 y0 y1 y2] per face; axis 0 walks along x, 1 along y;
    facing : (B,F) bool. Every quantity is a contiguous (P,) vector (see raster._barycentrics)."""
    nF = facing.shape[1]
    facing = facing.reshape(-1)
    adj_flat = adj.reshape(-1)
    uo, vo = (0, 3) if axis == 0 else (3, 0)
    # the walking pairs' state, compacted as pairs stop: index, view offset, goal face | v, u, sign
    ints = torch.stack([torch.arange(start.numel(), device=start.device), bb * nF, goal])
    reals = torch.stack([vc, uc, sign])
    cur = start
    found_p, found_f, found_e = [], [], []
    for _ in range(_MAX_WALK):
        if cur.numel() == 0:
            break
        bs = ints[1]
        uv = corners.index_select(1, bs + cur)  # (6,P)
        c, u0, sg = reals[0], reals[1], reals[2]
        s = []
        for k in range(3):  # edge k runs from corner k to corner k+1
            ua, va, ub, vb = uv[uo + k], uv[vo + k], uv[uo + (k + 1) % 3], uv[vo + (k + 1) % 3]
            cross = (va - c) * (vb - c) < 0
            t = ua + (c - va) * (ub - ua) / torch.where(cross, vb - va, torch.ones_like(va)) - u0
            s.append(torch.where(cross, t * sg, torch.full_like(t, -float("inf"))))
        # the largest crossing, the first edge on ties (torch.max's rule)
        s_exit = torch.maximum(torch.maximum(s[0], s[1]), s[2])
        e = torch.where(s[0] == s_exit, 0, torch.where(s[1] == s_exit, 1, 2))
        nbr = adj_flat.index_select(0, cur * 3 + e)
        sil = (nbr < 0) | (facing.index_select(0, bs + nbr.clamp(min=0)) != facing.index_select(0, bs + cur))
        alive = torch.isfinite(s_exit) & (s_exit <= 1.0)  # else the other centre lies inside `cur`
        done = alive & sil
        if bool(done.any()):
            found_p.append(ints[0][done])
            found_f.append(cur[done])
            found_e.append(e[done])
        go = torch.nonzero(alive & ~sil & (nbr != ints[2])).squeeze(1)
        ints, reals, cur = ints.index_select(1, go), reals.index_select(1, go), nbr.index_select(0, go)
    if not found_p:
        empty = torch.zeros(0, dtype=torch.int64, device=start.device)
        return empty, empty, empty
    return torch.cat(found_p), torch.cat(found_f), torch.cat(found_e)
