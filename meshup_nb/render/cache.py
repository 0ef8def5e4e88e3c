"""What renders of one mesh can share, held by the caller rather than by the modules.

A :class:`RenderCache` keeps the work that depends only on the face array (and the device): the
face adjacency and edge list that antialiasing walks, and nvdiffrast's CUDA context. Pass one to
``render`` / ``rasterize`` for every render of a mesh (the Deformer keeps one for its run); without
one, each call computes these afresh. Nothing in it depends on vertex positions, cameras or
resolution, so one cache serves every step of a run.
"""
from __future__ import annotations

import torch

from .raster import face_adjacency

__all__ = ["RenderCache", "Topology"]


class Topology:
    """Face adjacency and the unique edge list of one face array.

    faces : (F,3) long (a copy);  adj : (F,3) the face across each edge (``face_adjacency``);
    edge_face, edge_other, edge_v0, edge_v1 : (E,) each edge once, from its lower-numbered face,
    with the face across it (-1 on the boundary) and its two vertices;  has_boundary : bool.
    """

    def __init__(self, F: torch.Tensor):
        self.faces = F.clone()
        self.adj = face_adjacency(F)  # (F,3)
        nF = F.shape[0]
        f = torch.arange(nF, device=F.device)[:, None].expand(nF, 3)
        once = (self.adj < 0) | (f < self.adj)  # each edge once: from its lower-numbered face
        self.edge_face = f[once]  # (E,) and the face across it (-1 on boundary)
        self.edge_other = self.adj[once]
        self.edge_v0 = F[once]
        self.edge_v1 = F.roll(-1, dims=1)[once]
        self.has_boundary = bool((self.edge_other < 0).any())

    def describes(self, F: torch.Tensor) -> bool:
        """Whether this is the topology of ``F`` (by contents: a caller may rebuild the same faces)."""
        return self.faces.shape == F.shape and self.faces.device == F.device and torch.equal(self.faces, F)


class RenderCache:
    """Per-mesh work shared by renders (see the module docstring). One topology is kept: renders
    of other faces replace it, so give each mesh rendered in turn its own cache."""

    def __init__(self):
        self._topology: Topology | None = None
        self._contexts: dict = {}

    def topology(self, F: torch.Tensor) -> Topology:
        """The :class:`Topology` of F (F,3) long, built on first use and when F changes."""
        if self._topology is None or not self._topology.describes(F):
            self._topology = Topology(F)
        return self._topology

    def nvdiffrast_context(self, device: torch.device):
        """nvdiffrast's ``RasterizeCudaContext`` on ``device``, created once."""
        if device not in self._contexts:
            import nvdiffrast.torch as dr

            self._contexts[device] = dr.RasterizeCudaContext(device=device)
        return self._contexts[device]
