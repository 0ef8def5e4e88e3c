"""The shipped weights: the default model (the second generation) loads offline through the public
loader, stored output slices of both generations catch accidental changes to weights or
architecture, and damaged files give clear errors."""
import os

import pytest
import torch

from meshup_nb.guidance import load_denoiser
from meshup_nb.models.tiny import WEIGHTS_PATH, load_components
from meshup_nb.models.tiny.evaluate import forward_slice

# Regenerate after retraining: python -m meshup_nb.models.tiny2.card --print-slice
EXPECTED_SLICE = [0.1996, 0.4052, 0.0522, 1.8546, 4.8861, 1.0403, 0.664, 1.2896, -0.713, -0.6886, -0.034,
                  0.1376, 0.5189, 1.6478, 2.8202, -1.7638, -0.1597, 1.5941, 1.6376, 0.7684, -0.2024,
                  -0.6448, -0.4768, -0.2181]
# the first generation's: python -m meshup_nb.models.tiny.card --print-slice
EXPECTED_SLICE_V1 = [-1.0203, 0.4054, -2.0221, -3.0179, -1.4661, -0.3325, -0.2886, 0.6873, 2.1337,
                     0.1845, -1.0614, -0.6721, 1.0962, 0.5053, -0.4058, 0.072, 0.1136, -1.6139]


@pytest.fixture(scope="module")
def tiny():
    os.environ["HF_HUB_OFFLINE"] = "1"
    return load_denoiser("tiny")


def test_the_default_is_the_second_generation_latent_model_loaded_offline(tiny):
    assert tiny.name == "tiny" and tiny.bundled == "tiny2" and tiny.latent
    assert tiny.resolution == 64 and tiny.model_resolution == 16
    assert sum(p.numel() for p in tiny.unet.parameters()) > 10_000_000
    assert tiny.encode(["a cube with a spike on top"]).shape == (1, 16, 64)


def test_fixed_seed_forward_matches_the_stored_slice(tiny):
    assert forward_slice(tiny) == pytest.approx(EXPECTED_SLICE, abs=2e-3)


def test_each_generation_keeps_its_own_name_and_weights(tiny):
    second = load_denoiser("tiny2")
    assert second.name == "tiny2" and forward_slice(second) == forward_slice(tiny)
    first = load_denoiser("tiny-v1")
    assert first.name == "tiny-v1" and first.bundled == "tiny-v1" and not first.latent and first.resolution == 32
    assert forward_slice(first) == pytest.approx(EXPECTED_SLICE_V1, abs=2e-3)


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
