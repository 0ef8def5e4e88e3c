"""Pinhole cameras: look-at views, floating-point perspective, random batches and fixed rings.

Convention (OpenGL): world -> camera by ``view`` (camera looks down its -z axis, +y up, +x right),
camera -> clip by ``proj``; NDC = clip.xyz / clip.w lies in [-1, 1]^3 inside the frustum, NDC x grows
to the right of the image and NDC y grows *up* (image row 0 is the top, at NDC y = +1).
``fov_deg`` is the vertical field of view; the aspect ratio is width / height.
World up is +y; azimuth 0 puts the camera on +z, azimuth 90 on +x; elevation > 0 looks from above.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from meshup_nb.config import check_fields

__all__ = ["CameraConfig", "Cameras", "look_at", "perspective", "sample_cameras", "ring_cameras",
           "orbit_cameras"]


@dataclass(frozen=True)
class CameraConfig:
    """Ranges (inclusive, uniform) of the random view batches used for score distillation (frozen:
    ``dataclasses.replace`` to change)."""

    elevation: tuple[float, float] = (0.0, 60.0)  # degrees; official MeshUp code
    azimuth: tuple[float, float] = (0.0, 360.0)  # degrees; official MeshUp code
    distance: tuple[float, float] = (2.5, 3.5)  # x bbox half-extent; official MeshUp code
    fov: tuple[float, float] = (30.0, 90.0)  # vertical, degrees; official MeshUp code (there truncated to ints)
    near: float = 0.05  # x bbox half-extent; measured here: keeps the closest corner (>= 0.77) inside
    far: float = 100.0  # x bbox half-extent; anything beyond the sampled distances
    aspect: float = 1.0  # width / height; the denoisers take square images

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ("elevation", "azimuth", "distance", "fov"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"camera {name} range {(lo, hi)} has its low end above its high end")
        if not 0.0 < self.near < self.far:
            raise ValueError(f"camera clip planes need 0 < near < far, got near={self.near}, far={self.far}")


@dataclass
class Cameras:
    """A batch of B pinhole cameras.

    view : (B,4,4) world -> camera;  proj : (B,4,4) camera -> clip;  eye : (B,3) camera centres;
    fov_deg : (B,) vertical field of view in degrees.
    """

    view: torch.Tensor
    proj: torch.Tensor
    eye: torch.Tensor
    fov_deg: torch.Tensor
    _full: torch.Tensor | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        B = self.view.shape[0]
        if self.view.shape != (B, 4, 4) or self.proj.shape != (B, 4, 4):
            raise ValueError(f"view and proj must be (B,4,4), got {tuple(self.view.shape)} and "
                             f"{tuple(self.proj.shape)}")
        if self.eye.shape != (B, 3) or self.fov_deg.shape != (B,):
            raise ValueError(f"eye must be (B,3) and fov_deg (B,) with B={B}, got "
                             f"{tuple(self.eye.shape)} and {tuple(self.fov_deg.shape)}")

    @property
    def full(self) -> torch.Tensor:
        """(B,4,4) world -> clip, ``proj @ view``."""
        if self._full is None:
            self._full = self.proj @ self.view
        return self._full

    def __len__(self) -> int:
        return self.view.shape[0]

    def __getitem__(self, index) -> Cameras:
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return Cameras(self.view[index], self.proj[index], self.eye[index], self.fov_deg[index])

    @property
    def device(self) -> torch.device:
        return self.view.device

    @property
    def dtype(self) -> torch.dtype:
        return self.view.dtype

    def to(self, device=None, dtype=None) -> Cameras:
        return Cameras(self.view.to(device=device, dtype=dtype), self.proj.to(device=device, dtype=dtype),
                       self.eye.to(device=device, dtype=dtype), self.fov_deg.to(device=device, dtype=dtype))


def look_at(eye, target, up=(0.0, 1.0, 0.0), *, dtype=None, device=None) -> torch.Tensor:
    """World -> camera matrices looking from ``eye`` at ``target``.

    eye : (B,3) or (3,);  target : (B,3) or (3,);  up : (3,).  Returns (B,4,4).
    Where ``up`` is parallel to the viewing direction (straight above or below) the camera's up
    becomes world -z so the matrix stays finite.
    """
    eye = torch.as_tensor(eye, dtype=dtype, device=device)
    dtype = eye.dtype if dtype is None else dtype
    eye = torch.atleast_2d(eye)
    target = torch.atleast_2d(torch.as_tensor(target, dtype=dtype, device=eye.device)).expand_as(eye)
    up = torch.as_tensor(up, dtype=dtype, device=eye.device).expand_as(eye)
    z = eye - target
    dist = z.norm(dim=-1, keepdim=True)
    if bool((dist <= 0).any()):
        raise ValueError("look_at: eye and target coincide for some camera; move the eye away from the target")
    z = z / dist
    x = torch.linalg.cross(up, z)
    xn = x.norm(dim=-1, keepdim=True)
    alt = torch.tensor([0.0, 0.0, -1.0], dtype=dtype, device=eye.device).expand_as(eye)
    x = torch.where(xn < 1e-9, torch.linalg.cross(alt, z), x)
    x = x / x.norm(dim=-1, keepdim=True)
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z], dim=1)  # rows are the camera axes in world coordinates
    view = torch.zeros(eye.shape[0], 4, 4, dtype=dtype, device=eye.device)
    view[:, :3, :3] = R
    view[:, :3, 3] = -(R @ eye.unsqueeze(-1)).squeeze(-1)
    view[:, 3, 3] = 1.0
    return view


def perspective(fov_deg, aspect=1.0, near=0.1, far=100.0, *, dtype=None, device=None) -> torch.Tensor:
    """OpenGL perspective projection(s), computed in floating point.

    fov_deg : float or (B,) vertical field of view in degrees; near/far : float or (B,).
    Returns (B,4,4) (B = 1 for scalars).
    """
    fov = torch.atleast_1d(torch.as_tensor(fov_deg, dtype=dtype, device=device))
    if not torch.is_floating_point(fov):
        fov = fov.to(torch.float32)  # never integer maths: the official code's int matrix lost the fov
    if bool(((fov <= 0) | (fov >= 180)).any()):
        raise ValueError(f"perspective: fov_deg must lie in (0, 180), got {fov.tolist()}")
    near = torch.as_tensor(near, dtype=fov.dtype, device=fov.device).expand_as(fov)
    far = torch.as_tensor(far, dtype=fov.dtype, device=fov.device).expand_as(fov)
    if bool(((near <= 0) | (far <= near)).any()):
        raise ValueError(f"perspective: need 0 < near < far, got near={near.tolist()} far={far.tolist()}")
    f = 1.0 / torch.tan(torch.deg2rad(fov) / 2)
    P = torch.zeros(fov.shape[0], 4, 4, dtype=fov.dtype, device=fov.device)
    P[:, 0, 0] = f / aspect
    P[:, 1, 1] = f
    P[:, 2, 2] = (far + near) / (near - far)
    P[:, 2, 3] = 2 * far * near / (near - far)
    P[:, 3, 2] = -1.0
    return P


def _bbox(vertices) -> tuple[torch.Tensor, float]:
    V = torch.as_tensor(np.asarray(vertices.detach().cpu() if torch.is_tensor(vertices) else vertices),
                        dtype=torch.float64)
    if V.ndim == 3:  # per-view vertex sets: frame them all
        V = V.reshape(-1, 3)
    if V.ndim != 2 or V.shape[-1] != 3 or V.shape[0] == 0:
        raise ValueError(f"vertices must be a non-empty (N,3) array, got shape {tuple(V.shape)}")
    lo, hi = V.min(0).values, V.max(0).values
    half = float((hi - lo).max()) / 2
    if not half > 0:
        raise ValueError("vertices span a single point; cameras cannot be framed around it")
    return (lo + hi) / 2, half


def orbit_cameras(elevation, azimuth, distance, fov, *, center=(0.0, 0.0, 0.0), near=0.05, far=100.0,
                  aspect=1.0, dtype=torch.float32, device=None) -> Cameras:
    """Cameras on spheres around ``center`` looking at it (absolute distances, angles in degrees).

    elevation, azimuth, distance, fov : (B,) or scalars broadcast to a common B.
    """
    el, az, d, fv = torch.broadcast_tensors(*(torch.atleast_1d(torch.as_tensor(a, dtype=torch.float64))
                                              for a in (elevation, azimuth, distance, fov)))
    c = torch.as_tensor(center, dtype=torch.float64)
    el_r, az_r = torch.deg2rad(el), torch.deg2rad(az)
    eye = c + d[:, None] * torch.stack([torch.cos(el_r) * torch.sin(az_r), torch.sin(el_r),
                                         torch.cos(el_r) * torch.cos(az_r)], dim=-1)
    view = look_at(eye, c)
    proj = perspective(fv, aspect, near, far, dtype=torch.float64)
    return Cameras(view, proj, eye, fv).to(device=device, dtype=dtype)


def sample_cameras(n: int, vertices, config: CameraConfig | None = None,
                   generator: torch.Generator | None = None, *, dtype=torch.float32, device=None) -> Cameras:
    """n random cameras looking at the bounding-box centre of ``vertices``, as the official code samples.

    vertices : (N,3) (tensor or array); distances scale with the largest bbox half-extent.
    generator : a CPU torch.Generator for reproducible batches.
    """
    config = config or CameraConfig()
    if n < 1:
        raise ValueError(f"sample_cameras: n must be >= 1, got {n}")
    for name in ("elevation", "azimuth", "distance", "fov"):
        lo, hi = getattr(config, name)
        if hi < lo:
            raise ValueError(f"CameraConfig.{name}: range ({lo}, {hi}) has hi < lo")
    center, half = _bbox(vertices)

    def uniform(lo_hi):
        lo, hi = lo_hi
        return lo + (hi - lo) * torch.rand(n, generator=generator, dtype=torch.float64)

    el, az, d, fv = (uniform(config.elevation), uniform(config.azimuth), uniform(config.distance),
                     uniform(config.fov))
    return orbit_cameras(el, az, d * half, fv, center=center, near=config.near * half,
                         far=config.far * half, aspect=config.aspect, dtype=dtype, device=device)


def ring_cameras(n: int, vertices, elevation: float = 20.0, distance: float = 3.0, fov: float = 45.0, *,
                 azimuth_offset: float = 0.0, dtype=torch.float32, device=None) -> Cameras:
    """n cameras evenly spaced in azimuth at a fixed elevation (previews, galleries, tests).

    distance is in units of the largest bbox half-extent of ``vertices``, as in ``sample_cameras``.
    """
    if n < 1:
        raise ValueError(f"ring_cameras: n must be >= 1, got {n}")
    center, half = _bbox(vertices)
    az = azimuth_offset + torch.arange(n, dtype=torch.float64) * (360.0 / n)
    return orbit_cameras(elevation, az, distance * half, fov, center=center, near=0.05 * half,
                         far=100.0 * half, dtype=dtype, device=device)
