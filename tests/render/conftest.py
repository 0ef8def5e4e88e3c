"""Small seeded meshes shared by the renderer tests."""
import numpy as np
import pytest
import torch
import trimesh


def _tensors(tm, dtype=torch.float64):
    return torch.tensor(np.asarray(tm.vertices), dtype=dtype), torch.tensor(np.asarray(tm.faces), dtype=torch.int64)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """The renderer runs hundreds of small ops per call; on this shared 2-core machine two intra-op
    threads meet at a barrier after each and, when a neighbour holds a core, wait a scheduler slice
    there: these tests took 152 s with 2 threads against 27 s with 1 (measured under load)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def bumpy_sphere():
    """Non-symmetric closed mesh (162 vertices): an icosphere with seeded radial noise."""
    V, F = _tensors(trimesh.creation.icosphere(subdivisions=2))
    g = torch.Generator().manual_seed(0)
    V = V * (1 + 0.15 * torch.rand(V.shape[0], 1, generator=g, dtype=V.dtype))
    return V, F


@pytest.fixture
def ellipsoid():
    """Convex mesh: its outline in any view is the convex hull of its projected vertices."""
    V, F = _tensors(trimesh.creation.icosphere(subdivisions=2))
    return V * torch.tensor([1.0, 0.8, 0.9], dtype=V.dtype), F


@pytest.fixture
def cube():
    return _tensors(trimesh.creation.box(extents=(1.0, 1.0, 1.0)))
