"""Shared fixtures: small meshes (built in the test; the real ones ship inside the pyvista package) and
a random tiny denoiser."""
from __future__ import annotations

import importlib.util
import os

import numpy as np
import pytest
import trimesh
from PIL import Image


def _pyvista_example(name: str) -> str:
    # read the file pyvista ships without importing pyvista (vtk import is slow)
    spec = importlib.util.find_spec("pyvista")
    assert spec is not None, "pyvista (the [viz] extra) provides the example meshes used by the tests"
    path = os.path.join(spec.submodule_search_locations[0], "examples", name)
    assert os.path.isfile(path), f"pyvista no longer ships {path}"
    return path


@pytest.fixture
def ant_ply_path() -> str:
    """pyvista's ant.ply: 486 vertices, 912 faces, 15 connected components."""
    return _pyvista_example("ant.ply")


@pytest.fixture
def multi_component_arrays() -> tuple[np.ndarray, np.ndarray]:
    """Three disjoint icospheres of different sizes plus one vertex no face uses: (V (N,3), F (F,3))."""
    parts = [
        trimesh.creation.icosphere(2, radius=1.0),
        trimesh.creation.icosphere(1, radius=0.5),
        trimesh.creation.icosphere(0, radius=0.3),
    ]
    offsets = np.array([[0.0, 0.0, 0.0], [2.5, 0.0, 0.0], [0.0, 2.0, 1.0]])
    V, F, n = [], [], 0
    for part, offset in zip(parts, offsets):
        V.append(np.asarray(part.vertices) + offset)
        F.append(np.asarray(part.faces) + n)
        n += len(part.vertices)
    V.append(np.array([[3.0, 3.0, 3.0]]))  # isolated vertex
    return np.concatenate(V), np.concatenate(F)


@pytest.fixture
def seamed_cube():
    """A cube with 4 vertices per side (24 = 3 copies of each corner) and its own UV square per
    side, so every corner lies on a UV seam: (V (24,3), F (12,3), uv (24,2), texture PIL image)."""
    V, F, uv = [], [], []
    for axis in range(3):
        u_axis, v_axis = [a for a in range(3) if a != axis]
        for sign in (-1.0, 1.0):
            base, side = len(V), 2 * axis + (sign > 0)
            for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                p = np.zeros(3)
                p[axis], p[u_axis], p[v_axis] = sign, 2 * du - 1, 2 * dv - 1
                V.append(p)
                uv.append([(side + 0.1 + 0.8 * du) / 6.0, 0.1 + 0.8 * dv])
            # wound outwards: (u_axis, v_axis) is (z, x) order-reversed for the y sides
            quad = [[0, 1, 2], [0, 2, 3]] if (sign > 0) == (axis != 1) else [[0, 2, 1], [0, 3, 2]]
            F.extend((np.array(quad) + base).tolist())
    pixels = np.random.default_rng(0).integers(0, 256, (16, 24, 3), dtype=np.uint8)
    return np.array(V), np.array(F), np.array(uv), Image.fromarray(pixels)


# Hypothesis profiles for tests/test_fuzz_mesh.py: seeded (derandomize) and no example database, so
# a run is reproducible; "ci" is the default (about a minute on 2 cores), "long" a campaign
# (`pytest tests/test_fuzz_mesh.py --hypothesis-profile=long -s` prints the tally).
from hypothesis import HealthCheck, settings  # noqa: E402

_FUZZ = dict(deadline=None, derandomize=True, database=None, print_blob=True,
             suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                    HealthCheck.function_scoped_fixture])
settings.register_profile("ci", max_examples=100, **_FUZZ)
settings.register_profile("long", max_examples=600, **_FUZZ)
settings.load_profile("ci")


@pytest.fixture(scope="module")
def den():
    """A randomly initialised tiny denoiser, one per test module (modules that attach learned
    tokens or adapters build their own)."""
    from tiny_random import random_tiny_denoiser

    return random_tiny_denoiser(0)


@pytest.fixture(scope="module")
def sphere():
    """icosphere(1): 42 vertices, 80 faces."""
    from meshup_nb.mesh import icosphere

    return icosphere(1)
