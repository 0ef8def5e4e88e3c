"""Which device ``--device auto`` picks (CUDA, then Apple's MPS, then the CPU), the dtype "auto"
gives on MPS, and that an MPS run keeps the Poisson factor on the CPU: the capability is mocked,
as no MPS machine is here."""
import pytest
import torch
from torch.overrides import TorchFunctionMode

from meshup_nb import registry
from meshup_nb.mesh import icosphere
from meshup_nb.registry import DeviceError, dtype_reason, resolve_device, resolve_dtype
from meshup_nb.solver import PoissonSolver


@pytest.fixture
def machine(monkeypatch):
    def have(cuda: bool, mps: bool):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
        monkeypatch.setattr(torch.backends.mps, "is_available", lambda: mps)
    return have


@pytest.mark.parametrize("cuda, mps, expected", [(True, True, "cuda"), (True, False, "cuda"), (False, True, "mps"),
                                                 (False, False, "cpu")])
def test_auto_prefers_cuda_then_mps_then_cpu(machine, cuda, mps, expected):
    machine(cuda=cuda, mps=mps)
    assert resolve_device("auto") == torch.device(expected)
    assert resolve_device(" auto ") == torch.device(expected)


def test_mps_by_name_needs_the_backend(machine):
    machine(cuda=False, mps=True)
    assert resolve_device("mps") == torch.device("mps")
    machine(cuda=False, mps=False)
    with pytest.raises(DeviceError, match="no MPS"):
        resolve_device("mps")


@pytest.mark.parametrize("native", [True, False])
def test_auto_dtype_on_mps_is_float32_whatever_the_cpu(monkeypatch, native):
    monkeypatch.setattr(registry, "native_bfloat16", lambda: native)
    assert resolve_dtype("auto", "mps") == torch.float32
    assert "MPS" in dtype_reason("auto", "mps")
    assert resolve_dtype("auto", "cpu") == (torch.bfloat16 if native else torch.float32)
    assert resolve_dtype("auto", "cuda") == torch.float16
    assert resolve_dtype("bfloat16", "mps") == torch.bfloat16 and dtype_reason("bfloat16", "mps") == "as asked"


def test_an_mps_run_factorises_on_the_cpu(machine):
    machine(cuda=False, mps=True)
    run_device = resolve_device("auto")
    mesh = icosphere(1)
    solver = PoissonSolver(mesh.vertices, mesh.faces)
    assert run_device.type == "mps" and solver.device == torch.device("cpu")


class _NoFloat64(TorchFunctionMode):
    """Records every torch call that makes or asks for a float64 tensor: MPS has no float64, so
    the solver must cast in numpy after moving J to its CPU factor."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        asked = any(a is torch.float64 for a in (*args, *kwargs.values()))
        if asked or (isinstance(out, torch.Tensor) and out.dtype == torch.float64):
            self.calls.append(getattr(func, "__name__", str(func)))
        return out


def test_the_solver_moves_only_float32_tensors_to_and_from_the_run():
    mesh = icosphere(1)
    solver = PoissonSolver(mesh.vertices, mesh.faces)
    J = (solver.identity_jacobians() + 0.05 * torch.randn(solver.n_faces, 3, 3, generator=torch.Generator().manual_seed(0)))
    J.requires_grad_(True)
    keep = torch.arange(solver.n_faces) % 2 == 0
    with _NoFloat64() as mode:
        V = solver.solve(J)
        V.square().sum().backward()
        fixed = solver.solve_fixed_outside(J.detach(), keep)
    assert mode.calls == []
    assert V.dtype == fixed.dtype == J.grad.dtype == torch.float32 and torch.isfinite(J.grad).all()
