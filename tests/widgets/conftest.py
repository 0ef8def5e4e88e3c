"""Widget fixtures: a recording viewer, small meshes, and the bundled model's architecture with
seeded random weights (same code paths as the real model, no training, fast)."""
from __future__ import annotations

import os

import numpy as np
import pytest

# EGL needs no X server; must be set before VTK makes its first window
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


@pytest.fixture
def recorder():
    from meshup_nb.widgets import RecordingViewer

    return RecordingViewer()


@pytest.fixture(scope="session")
def sphere():
    from meshup_nb.mesh import icosphere

    return icosphere(2)


@pytest.fixture(scope="session")
def unit_sphere(sphere):
    """The icosphere in the Deformer's normalised space (what the app's viewer shows)."""
    return sphere.normalized()[0]


@pytest.fixture(scope="session")
def random_denoiser():
    from tiny_random import random_tiny_denoiser

    return random_tiny_denoiser(0)


@pytest.fixture
def small_config():
    from meshup_nb.deform import DeformConfig

    return DeformConfig(iterations=6, views=2, raster_res=64)


@pytest.fixture(scope="session")
def keyframes3(sphere):
    """A 3-concept blend space: weights (4,3) (corners + centre), vertices (4,N,3) in source units."""
    from meshup_nb.keyframes import BlendSpace

    W = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1 / 3, 1 / 3, 1 / 3]])
    V0 = sphere.vertices.astype(np.float32)
    scales = np.array([[1.5, 1, 1], [1, 1.5, 1], [1, 1, 1.5], [1.2, 1.2, 1.2]], dtype=np.float32)
    Vk = np.stack([V0 * s for s in scales])
    return W, Vk, BlendSpace(W, Vk, source=V0)
