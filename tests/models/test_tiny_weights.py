"""The shipped weights: offline loading through the public loader, a stored output slice that
catches accidental changes to weights or architecture, and clear errors for damaged files."""
import os

import pytest
import torch

from meshup_nb.guidance import load_denoiser
from meshup_nb.models.tiny import WEIGHTS_PATH, load_components
from meshup_nb.models.tiny.evaluate import forward_slice

# Regenerate after retraining: python -m meshup_nb.models.tiny.card --print-slice
EXPECTED_SLICE = [-1.0203, 0.4054, -2.0221, -3.0179, -1.4661, -0.3325, -0.2886, 0.6873, 2.1337,
                  0.1845, -1.0614, -0.6721, 1.0962, 0.5053, -0.4058, 0.072, 0.1136, -1.6139]


@pytest.fixture(scope="module")
def tiny():
    os.environ["HF_HUB_OFFLINE"] = "1"
    return load_denoiser("tiny")


def test_weights_load_offline_through_the_public_loader(tiny):
    assert tiny.name == "tiny" and tiny.resolution == 32
    assert sum(p.numel() for p in tiny.unet.parameters()) > 4_000_000
    assert tiny.encode(["a cube"]).shape == (1, 12, 64)


def test_fixed_seed_forward_matches_the_stored_slice(tiny):
    assert forward_slice(tiny) == pytest.approx(EXPECTED_SLICE, abs=2e-3)


def test_truncated_weights_give_a_clear_error(tmp_path):
    bad = tmp_path / "tiny.safetensors"
    bad.write_bytes(WEIGHTS_PATH.read_bytes()[: 100_000])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        load_components(weights=bad)


def test_corrupted_weights_give_a_clear_error(tmp_path):
    bad = tmp_path / "tiny.safetensors"
    bad.write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="corrupt or truncated"):
        load_components(weights=bad)


def test_foreign_weights_give_a_clear_error(tmp_path):
    from safetensors.torch import save_file

    bad = tmp_path / "other.safetensors"
    save_file({"unet.something": torch.zeros(3)}, str(bad))
    with pytest.raises(ValueError, match="does not match"):
        load_components(weights=bad)


def test_missing_weights_say_how_to_get_them(tmp_path):
    with pytest.raises(FileNotFoundError, match="retrain"):
        load_components(weights=tmp_path / "absent.safetensors")


def test_the_first_generation_keeps_its_own_name(tiny):
    v1 = load_denoiser("tiny-v1")
    assert v1.name == "tiny-v1" and v1.bundled == tiny.bundled == "tiny-v1"
    assert forward_slice(v1) == forward_slice(tiny)
