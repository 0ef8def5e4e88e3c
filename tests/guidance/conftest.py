"""Fixtures for the guidance tests; the components are built in guidance_components.py."""
from __future__ import annotations

import pytest
import torch
from guidance_components import if_denoiser, sd_denoiser


@pytest.fixture(params=["if", "sd"])
def denoiser(request):
    return if_denoiser() if request.param == "if" else sd_denoiser()


@pytest.fixture
def images() -> torch.Tensor:
    g = torch.Generator().manual_seed(5)
    return torch.rand(2, 3, 16, 16, generator=g)
