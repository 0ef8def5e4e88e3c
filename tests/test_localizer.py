"""Localisation (roi.Localizer) inside short seeded runs: the refactor into its own object must
reproduce the runs recorded before it (tests/data/localized_reference.npz, written by the Deformer
of commit 80c326b with 1 thread; other thread counts change the float sums in the last bits)."""
from pathlib import Path

import numpy as np
import pytest
from tiny_random import random_tiny_denoiser

from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.mesh import icosphere

REFERENCE = Path(__file__).parent / "data" / "localized_reference.npz"


@pytest.fixture(scope="module")
def random_denoiser():
    return random_tiny_denoiser(0)


@pytest.fixture(scope="module")
def sphere():
    return icosphere(2)


def _assert_close(actual, expected):
    np.testing.assert_allclose(actual, expected, rtol=1e-5, atol=1e-5)


def test_localised_runs_reproduce_the_recorded_reference(sphere, random_denoiser):
    ref = np.load(REFERENCE)
    top = np.flatnonzero(sphere.vertices[:, 1] > 0.5)
    bottom = np.flatnonzero(sphere.vertices[:, 1] < -0.5)
    # two localised targets, one weight extreme: attention masks after the warm-up, inverse-mask term
    d = Deformer(sphere, ["a cube", "a cone"], [0.9, 0.1], control={0: top, 1: bottom}, denoiser=random_denoiser,
                 config=DeformConfig(iterations=4, views=2, raster_res=64))
    d.run(progress=False)
    np.testing.assert_array_equal([h["masked"] for h in d.history], ref["multi_masked"])
    np.testing.assert_array_equal(d.roi.counts.numpy(), ref["multi_counts"])
    np.testing.assert_array_equal(d.roi.updates.numpy(), ref["multi_updates"])
    _assert_close(d.roi.sums.numpy(), ref["multi_sums"])
    _assert_close(d.vertices, ref["multi_vertices"])
    _assert_close(d.result_vertices(source_units=False), ref["multi_result"])
    # one localised target: the final masked solve (and the bundled model's proximity prior)
    d = Deformer(sphere, ["a cube"], [1.0], control={0: top}, denoiser=random_denoiser,
                 config=DeformConfig(iterations=3, views=2, raster_res=64))
    d.run(progress=False)
    for key in ("counts", "updates", "priors"):
        np.testing.assert_array_equal(getattr(d.roi, key).numpy(), ref[f"single_{key}"])
    _assert_close(d.roi.sums.numpy(), ref["single_sums"])
    _assert_close(d.vertices, ref["single_vertices"])
    _assert_close(d.result_vertices(source_units=False), ref["single_result"])
