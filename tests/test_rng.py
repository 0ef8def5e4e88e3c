"""A run's random streams (meshup_nb.rng) and the one place renders are noised (Denoiser.noised)."""
import numpy as np
import pytest
import torch
from tiny_random import random_tiny_denoiser

from meshup_nb import checkpoint as checkpoint_io
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.mesh import icosphere
from meshup_nb.rng import RunGenerators, stream_seed


@pytest.fixture(scope="module")
def random_denoiser():
    return random_tiny_denoiser(0)


def test_the_primary_stream_is_the_generator_runs_always_drew_from():
    g = RunGenerators(7)
    assert torch.equal(torch.rand(5, generator=g.primary), torch.rand(5, generator=torch.Generator().manual_seed(7)))


def test_a_named_stream_does_not_shift_the_primary_or_another_stream():
    quiet, busy = RunGenerators(7), RunGenerators(7)
    torch.rand(100, generator=busy["new branch"])  # a consumer that only one run has
    assert torch.equal(torch.rand(4, generator=quiet.primary), torch.rand(4, generator=busy.primary))
    assert torch.equal(torch.rand(4, generator=quiet["localize"]), torch.rand(4, generator=busy["localize"]))


def test_named_streams_are_seeded_from_seed_and_name():
    assert stream_seed(0, "a") == stream_seed(0, "a")
    assert len({stream_seed(0, "a"), stream_seed(1, "a"), stream_seed(0, "b")}) == 3
    assert not torch.equal(torch.rand(4, generator=RunGenerators(0)["a"]), torch.rand(4, generator=RunGenerators(0)["b"]))
    with pytest.raises(KeyError, match="other than 'primary'"):
        RunGenerators(0)["primary"]


def test_state_round_trips_and_a_lone_generator_state_loads_as_the_primary():
    g = RunGenerators(3)
    torch.rand(3, generator=g.primary), torch.rand(3, generator=g["x"])
    state = g.state_dict()
    expected = torch.rand(3, generator=g.primary), torch.rand(3, generator=g["x"]), torch.rand(3, generator=g["y"])
    g.load_state_dict(state)
    again = torch.rand(3, generator=g.primary), torch.rand(3, generator=g["x"]), torch.rand(3, generator=g["y"])
    assert all(torch.equal(a, b) for a, b in zip(again, expected))  # "y" had not drawn: afresh from its seed
    old = RunGenerators(3)
    old.load_state_dict(state["primary"])  # what checkpoints held before named streams
    assert torch.equal(torch.rand(3, generator=old.primary), expected[0])


def test_noised_uses_given_noise_or_draws_it_from_the_generator(random_denoiser):
    den = random_denoiser
    x0 = torch.rand(2, 3, 32, 32)
    noise = torch.randn(2, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    x_t, used = den.noised(x0, 500, noise=noise)
    assert torch.equal(used, noise) and torch.equal(x_t, den.add_noise(x0, noise, 500))
    _, drawn = den.noised(x0, 500, torch.Generator().manual_seed(1))
    assert torch.equal(drawn, noise)  # drawn on the generator's device: the same numbers on any model device
    with pytest.raises(ValueError, match=r"noise has shape \(1, 3, 32, 32\), but the model inputs have shape"):
        den.noised(x0, 500, noise=noise[:1])


def test_named_streams_are_checkpointed_and_undone_with_a_failed_step(random_denoiser, tmp_path, monkeypatch):
    sphere = icosphere(1)
    config = DeformConfig(iterations=3, views=1, raster_res=32)
    d = Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser, config=config, checkpoint=tmp_path / "ck.pt")
    d.run(1, progress=False)
    torch.rand(10, generator=d.rngs["probe"])
    before = d.rngs["probe"].get_state()

    def failing(*args, **kwargs):
        torch.rand(10, generator=d.rngs["probe"])
        raise RuntimeError("injected")

    monkeypatch.setattr(d, "_distill", failing)
    with pytest.raises(RuntimeError, match="injected"):
        d.step()
    assert torch.equal(d.rngs["probe"].get_state(), before)  # the step's draws were undone
    monkeypatch.undo()
    d.save_checkpoint(tmp_path / "ck.pt")
    resumed = Deformer.resume(tmp_path / "ck.pt", source=sphere, denoiser=random_denoiser)
    assert torch.equal(resumed.rngs["probe"].get_state(), before)
    state = torch.load(tmp_path / "ck.pt", weights_only=False)
    del state["generators"]  # a checkpoint from before named streams
    old = tmp_path / "old.pt"
    checkpoint_io.save(d, old, state)
    resumed, full = Deformer.resume(old, source=sphere, denoiser=random_denoiser), d
    resumed.run(progress=False), full.run(progress=False)
    np.testing.assert_array_equal(resumed.vertices, full.vertices)
