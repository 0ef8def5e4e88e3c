"""PoissonSolver: exact identities (identity, affine, recovered deformations), masks, gradients, errors."""
from __future__ import annotations

import igl
import numpy as np
import pytest
import torch

from meshup_nb.mesh import Mesh, icosphere
from meshup_nb.solver import PoissonSolver


def centred_per_component(V: np.ndarray, solver: PoissonSolver) -> np.ndarray:
    """The vertices of faces, each component's centroid subtracted (shapes up to translations);
    isolated vertices are left out (the solver keeps them at their source positions)."""
    V = np.array(V, dtype=np.float64)
    for c in range(solver.n_components):
        part = solver.vertex_components == c
        V[part] -= V[part].mean(axis=0)
    return V[solver.vertex_components >= 0]


def smooth_field(X: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    A, phase = rng.normal(size=(3, 3)), rng.uniform(0, 2 * np.pi, size=3)
    return 0.15 * np.sin(X @ A + phase)


@pytest.fixture
def normalised_icosphere() -> Mesh:
    return icosphere(3).normalized()[0]


@pytest.fixture
def multi_component_mesh(multi_component_arrays) -> Mesh:
    # repair=False keeps the vertex no face uses (repair drops it), so the solver sees one isolated vertex
    return Mesh.from_arrays(*multi_component_arrays, repair=False).normalized()[0]


@pytest.fixture
def meshes(normalised_icosphere, multi_component_mesh, ant_ply_path, seamed_cube):
    """Several meshes, name -> (vertices, faces): one piece; three pieces + isolated vertex; the
    15-part ant; a triangle soup welded by Mesh; the same soup unwelded (every face its own part)."""
    ant = Mesh.load(ant_ply_path).normalized()[0]
    V, F, _, _ = seamed_cube
    soup_V = V[F].reshape(-1, 3)
    soup_F = np.arange(3 * len(F)).reshape(-1, 3)
    welded = Mesh.from_arrays(soup_V, soup_F).normalized()[0]
    assert welded.report.merged_vertices == 3 * len(F) - 8
    return {
        "icosphere": (normalised_icosphere.vertices, normalised_icosphere.faces),
        "three_parts_and_isolated": (multi_component_mesh.vertices, multi_component_mesh.faces),
        "ant_15_parts": (ant.vertices, ant.faces),
        "welded_duplicates": (welded.vertices, welded.faces),
        "unwelded_duplicates": (soup_V / 2.0, soup_F),
    }


MESH_NAMES = ["icosphere", "three_parts_and_isolated", "ant_15_parts", "welded_duplicates", "unwelded_duplicates"]


# ---------------------------------------------------------------------- exact identities
@pytest.mark.parametrize("name", MESH_NAMES)
def test_identity_jacobians_reproduce_the_source_exactly(meshes, name):
    V, F = meshes[name]
    solver = PoissonSolver(V, F)
    out = solver.solve(solver.identity_jacobians(torch.float64))
    assert out.dtype == torch.float64 and out.shape == (len(V), 3)
    assert np.abs(out.numpy() - V).max() <= 1e-8


def test_component_counts(meshes):
    assert PoissonSolver(*meshes["ant_15_parts"]).n_components == 15
    three = PoissonSolver(*meshes["three_parts_and_isolated"])
    assert three.n_components == 3 and len(three.isolated) == 1
    assert PoissonSolver(*meshes["unwelded_duplicates"]).n_components == 12


def test_source_jacobians_are_tangent_projectors_and_solve_like_identity(normalised_icosphere):
    mesh = normalised_icosphere
    solver = PoissonSolver(mesh.vertices, mesh.faces)
    J = solver.jacobians_from_vertices(torch.from_numpy(mesh.vertices))
    n = torch.from_numpy(solver._normals)
    projector = torch.eye(3, dtype=torch.float64) - n[:, :, None] * n[:, None, :]
    assert (J - projector).abs().max() <= 1e-12
    identity = solver.solve(solver.identity_jacobians(torch.float64))
    assert (solver.solve(J) - identity).abs().max() <= 1e-12


def test_gradient_operator_matches_libigl(normalised_icosphere):
    mesh = normalised_icosphere
    solver = PoissonSolver(mesh.vertices, mesh.faces)
    X = smooth_field(mesh.vertices, seed=0) + mesh.vertices
    ours = solver.jacobians_from_vertices(torch.from_numpy(X)).numpy()  # [face, r, d] = dX_r/dx_d
    G = igl.grad(mesh.vertices, mesh.faces)  # (3F, N): rows d*F + face
    theirs = (G @ X).reshape(3, mesh.n_faces, 3).transpose(1, 2, 0)
    assert np.abs(ours - theirs).max() <= 1e-10
    np.testing.assert_allclose(solver.areas, igl.doublearea(mesh.vertices, mesh.faces) / 2, rtol=1e-12)


@pytest.mark.parametrize("name", ["icosphere", "three_parts_and_isolated", "ant_15_parts"])
def test_affine_jacobians_recover_the_affine_map(meshes, name):
    V, F = meshes[name]
    solver = PoissonSolver(V, F)
    A = np.array([[1.3, 0.2, -0.1], [0.0, 0.8, 0.3], [0.1, -0.2, 1.1]])
    J = torch.from_numpy(A).expand(solver.n_faces, 3, 3)
    out = solver.solve(J).numpy()
    assert np.abs(centred_per_component(out, solver) - centred_per_component(V @ A.T, solver)).max() <= 1e-8
    for c in range(solver.n_components):  # each component keeps its source centroid
        part = solver.vertex_components == c
        np.testing.assert_allclose(out[part].mean(axis=0), V[part].mean(axis=0), atol=1e-12)
    np.testing.assert_array_equal(out[solver.isolated], V[solver.isolated])


@pytest.mark.parametrize("name", ["icosphere", "three_parts_and_isolated", "welded_duplicates"])
def test_jacobians_of_a_smooth_deformation_recover_it(meshes, name):
    V, F = meshes[name]
    solver = PoissonSolver(V, F)
    target = V + smooth_field(V, seed=1)
    out = solver.solve(solver.jacobians_from_vertices(torch.from_numpy(target))).numpy()
    assert np.abs(centred_per_component(out, solver) - centred_per_component(target, solver)).max() <= 1e-8
    np.testing.assert_array_equal(out[solver.isolated], V[solver.isolated])


def test_batch_matches_single_solves_and_float32_is_accepted(multi_component_mesh):
    mesh = multi_component_mesh
    solver = PoissonSolver(mesh.vertices, mesh.faces)
    J = torch.eye(3, dtype=torch.float64) + 0.1 * torch.randn(2, mesh.n_faces, 3, 3, dtype=torch.float64)
    batch = solver.solve(J)
    assert batch.shape == (2, mesh.n_vertices, 3)
    for b in range(2):
        assert (batch[b] - solver.solve(J[b])).abs().max() <= 1e-12
    keep = torch.rand(2, mesh.n_faces, generator=torch.Generator().manual_seed(1)) > 0.5
    masked = solver.solve(J, keep=keep)
    for b in range(2):
        assert (masked[b] - solver.solve(J[b], keep=keep[b])).abs().max() <= 1e-12
    single = solver.solve(J[0].float())
    assert single.dtype == torch.float32
    assert (single.double() - batch[0]).abs().max() <= 1e-5


def test_tangent_frame_restriction_gives_the_same_vertices(normalised_icosphere):
    mesh = normalised_icosphere
    solver = PoissonSolver(mesh.vertices, mesh.faces)
    T = torch.from_numpy(solver.tangent_frames)
    n = torch.from_numpy(solver._normals)
    assert (T.transpose(1, 2) @ T - torch.eye(2, dtype=torch.float64)).abs().max() <= 1e-12
    assert (n[:, None, :] @ T).abs().max() <= 1e-12
    J = torch.eye(3, dtype=torch.float64) + 0.2 * torch.randn(mesh.n_faces, 3, 3, dtype=torch.float64)
    J2 = solver.to_tangent_frames(J)
    assert J2.shape == (mesh.n_faces, 3, 2)
    assert (solver.solve(J2) - solver.solve(J)).abs().max() <= 1e-10


# ---------------------------------------------------------------------- masked solve
def test_masked_solve_keeps_outside_at_source_up_to_translation(normalised_icosphere):
    mesh = normalised_icosphere
    V, F = mesh.vertices, mesh.faces
    solver = PoissonSolver(V, F)
    cap = V[:, 2] > 0.2
    bump = np.where(cap[:, None], 2.0 * (V[:, 2:] - 0.2) ** 2 * V / np.linalg.norm(V, axis=1, keepdims=True), 0)
    keep = cap[F].any(axis=1)
    near_keep = np.zeros(len(V), dtype=bool)
    near_keep[F[keep].reshape(-1)] = True
    elsewhere = np.where(near_keep[:, None], 0.0, smooth_field(V, seed=2))  # deformation the mask discards
    J = solver.jacobians_from_vertices(torch.from_numpy(V + bump + elsewhere))

    out = solver.solve(J, keep=torch.from_numpy(keep)).numpy()
    offset = (out - (V + bump))[~cap]
    assert np.abs(offset - offset.mean(axis=0)).max() <= 1e-8  # outside: the source, rigidly shifted
    assert np.abs(out - (V + bump) - offset.mean(axis=0)).max() <= 1e-8  # inside: the bump, no seam
    assert np.abs(bump).max() > 0.01 and np.abs(elsewhere).max() > 0.05
    unmasked = solver.solve(J).numpy()
    assert np.abs(centred_per_component(unmasked, solver) - centred_per_component(out, solver)).max() > 0.05


# ---------------------------------------------------------------------- gradients
def test_gradcheck_small_multi_component_mesh():
    ico = icosphere(0)
    tetra = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) + 3.0
    V = np.vstack([ico.vertices, tetra, [[5.0, 5.0, 5.0]]])  # two parts and an isolated vertex
    F = np.vstack([ico.faces, np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]) + ico.n_vertices])
    solver = PoissonSolver(V, F)
    assert solver.n_components == 2 and len(solver.isolated) == 1
    J = torch.randn(2, solver.n_faces, 3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(solver.solve, (J,))
    keep = torch.rand(solver.n_faces, generator=torch.Generator().manual_seed(0)) > 0.5
    assert torch.autograd.gradcheck(lambda j: solver.solve(j, keep=keep), (J,))


def test_outside_mask_and_isolated_vertices_get_no_gradient(multi_component_mesh):
    mesh = multi_component_mesh
    solver = PoissonSolver(mesh.vertices, mesh.faces)
    keep = torch.from_numpy(mesh.components() == 0)
    J = solver.identity_jacobians(torch.float64).requires_grad_(True)
    out = solver.solve(J, keep=keep)
    (out * torch.randn_like(out)).sum().backward()
    assert J.grad[~keep].abs().max() == 0 and J.grad[keep].abs().max() > 0
    iso = torch.from_numpy(solver.isolated)
    assert torch.equal(out[iso].detach(), torch.from_numpy(mesh.vertices[solver.isolated]))


def test_nan_in_jacobians_raises_in_forward(normalised_icosphere):
    solver = PoissonSolver(normalised_icosphere.vertices, normalised_icosphere.faces)
    J = solver.identity_jacobians(torch.float64)
    J[7, 1, 2] = float("nan")
    J[9, 0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"forward.*2 faces \(first ids \[7, 9\]\)"):
        solver.solve(J)


def test_nan_in_incoming_gradient_raises_in_backward(normalised_icosphere):
    solver = PoissonSolver(normalised_icosphere.vertices, normalised_icosphere.faces)
    J = solver.identity_jacobians(torch.float32).requires_grad_(True)
    out = solver.solve(J)
    weights = torch.zeros_like(out)
    weights[3, 1] = float("nan")
    with pytest.raises(ValueError, match=r"backward.*1 vertices \(first ids \[3\]\)"):
        (out * weights).sum().backward()


# ---------------------------------------------------------------------- bad input
def test_bad_meshes_and_arguments_get_clear_errors(normalised_icosphere):
    V, F = normalised_icosphere.vertices, normalised_icosphere.faces
    with pytest.raises(ValueError, match="degenerate"):
        PoissonSolver(np.vstack([V, V[:1]]), np.vstack([F, [[0, len(V), 1]]]))
    with pytest.raises(ValueError, match="reference vertex ids"):
        PoissonSolver(V, F + 1)
    with pytest.raises(ValueError, match="backend"):
        PoissonSolver(V, F, backend="umfpack")
    solver = PoissonSolver(V, F)
    with pytest.raises(ValueError, match="shape"):
        solver.solve(torch.zeros(len(F) + 1, 3, 3))
    with pytest.raises(ValueError, match="bool mask"):
        solver.solve(solver.identity_jacobians(), keep=torch.ones(len(F)))
    with pytest.raises(TypeError, match="torch tensor"):
        solver.solve(np.zeros((len(F), 3, 3)))
    with pytest.raises(ValueError, match=r"\(N,3\)"):
        solver.jacobians_from_vertices(torch.zeros(len(V), 2))


def test_cholmod_backend_matches_splu_or_says_how_to_install(normalised_icosphere):
    V, F = normalised_icosphere.vertices, normalised_icosphere.faces
    J = torch.eye(3, dtype=torch.float64) + 0.1 * torch.randn(len(F), 3, 3, dtype=torch.float64)
    reference = PoissonSolver(V, F, backend="splu").solve(J)
    try:
        import sksparse.cholmod  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="scikit-sparse"):
            PoissonSolver(V, F, backend="cholmod")
        assert PoissonSolver(V, F).backend == "splu"
    else:
        assert (PoissonSolver(V, F, backend="cholmod").solve(J) - reference).abs().max() <= 1e-10


def test_benchmark_quick_reports_the_issue_fields():
    from meshup_nb.bench.solver import run

    result = run(quick=True)
    (row,) = result["meshes"]
    for key in ("faces", "factor_s", "fwd_bwd_s", "naive_fwd_bwd_s", "speedup", "peak_mb"):
        assert key in row and row[key] > 0, key
    assert row["faces"] == 2000 and row["max_abs_diff"] <= 1e-6


def test_fixed_outside_solve_holds_the_outside_and_joins_it(normalised_icosphere):
    V, F = normalised_icosphere.vertices, normalised_icosphere.faces
    solver = PoissonSolver(V, F)
    centres = V[F].mean(axis=1)
    keep = centres[:, 1] > 0.1
    generator = torch.Generator().manual_seed(0)
    noise = torch.randn(solver.n_faces, 3, 3, generator=generator, dtype=torch.float64)
    J = solver.identity_jacobians(torch.float64) + 0.3 * noise
    out = solver.solve_fixed_outside(J, torch.as_tensor(keep)).numpy()
    inside = np.zeros(len(V), dtype=bool)
    inside[F[keep].reshape(-1)] = True
    assert np.abs(out[~inside] - V[~inside]).max() == 0.0
    assert np.abs(out[inside] - V[inside]).max() > 1e-3  # the kept region did deform
    # the kept vertices minimise eq. 1 given the fixed ones: the free rows of L V - b vanish
    Jn = np.where(keep[:, None, None], J.numpy(), np.eye(3))
    b = solver._GtM @ Jn.transpose(0, 2, 1).reshape(-1, 3)
    residual = (solver._L @ out - b)[inside]
    assert np.abs(residual).max() < 1e-9
    # all faces kept: no boundary, the same as the plain solve
    everything = torch.ones(solver.n_faces, dtype=torch.bool)
    assert torch.allclose(solver.solve_fixed_outside(J, everything), solver.solve(J), atol=1e-10)
    with pytest.raises(ValueError, match="bool mask"):
        solver.solve_fixed_outside(J, torch.ones(3, dtype=torch.bool))


def _with_sliver_component(V: np.ndarray, F: np.ndarray, height: float):
    """V, F plus one lone near-collinear triangle (height ``height`` over an edge of length 0.2)."""
    lone = np.array([[2.0, 0.0, 0.0], [2.2, 0.0, 0.0], [2.1, height, 0.0]])
    return np.vstack([V, lone]), np.vstack([F, [[len(V), len(V) + 1, len(V) + 2]]])


@pytest.mark.parametrize("backend", ["splu", "cholmod"])
def test_sliver_faces_are_refused_up_front(normalised_icosphere, backend):
    # today: a raw CholmodNotPositiveDefiniteError / RuntimeError "Factor is exactly singular" at
    # height 1e-9, and J = I silently off the source by about 1e-2 of the diagonal at 1e-8
    if backend == "cholmod":
        pytest.importorskip("sksparse.cholmod")  # the optional [cholmod] extra
    V, F = _with_sliver_component(normalised_icosphere.vertices, normalised_icosphere.faces, 1e-9)
    with pytest.raises(ValueError, match=rf"1 sliver face\(s\).*first ids \[{len(F) - 1}\].*repair=True"):
        PoissonSolver(V, F, backend=backend)
    repaired = Mesh.from_arrays(V, F)  # drops it; its corners stay as isolated vertices
    solver = PoissonSolver(repaired.vertices, repaired.faces, backend=backend)
    out = solver.solve(solver.identity_jacobians(torch.float64)).numpy()
    np.testing.assert_allclose(out, repaired.vertices, atol=1e-9)


def test_a_failed_factorisation_names_the_faces_and_the_fix(normalised_icosphere, monkeypatch):
    import meshup_nb.solver as solver_module

    def singular(L, backend):
        raise RuntimeError("Factor is exactly singular")

    monkeypatch.setattr(solver_module, "factorise", singular)
    V, F = _with_sliver_component(normalised_icosphere.vertices, normalised_icosphere.faces, 2e-5)
    with pytest.raises(ValueError, match=rf"factorisation of the Poisson system failed \(RuntimeError: Factor is "
                                         rf"exactly singular\)\. The worst-shaped faces are \[{len(F) - 1}, .*component\(s\) "
                                         r"\[0, 1\].*repair=True"):
        PoissonSolver(V, F, backend="splu")


def test_stray_vertex_does_not_change_the_degeneracy_check(normalised_icosphere):
    # today the check is relative to the box of every vertex: a point 1e7 away makes every face "degenerate"
    V, F = normalised_icosphere.vertices, normalised_icosphere.faces
    solver = PoissonSolver(np.vstack([V, [[1e7, 0.0, 0.0]]]), F)
    assert len(solver.isolated) == 1
    out = solver.solve(solver.identity_jacobians(torch.float64)).numpy()
    np.testing.assert_allclose(out[:-1], V, atol=1e-9)


def test_large_meshes_get_cholmods_supernodal_factor_with_the_same_solution(normalised_icosphere, monkeypatch):
    cholmod = pytest.importorskip("sksparse.cholmod")  # the optional [cholmod] extra
    import meshup_nb.solver as solver_module

    V, F = normalised_icosphere.vertices, normalised_icosphere.faces
    J = torch.eye(3, dtype=torch.float64) + 0.1 * torch.randn(len(F), 3, 3, dtype=torch.float64)
    modes, cholesky = [], cholmod.cholesky
    monkeypatch.setattr(cholmod, "cholesky", lambda L, mode, **kw: modes.append(mode) or cholesky(L, mode=mode, **kw))
    simplicial = PoissonSolver(V, F, backend="cholmod")
    monkeypatch.setattr(solver_module, "SUPERNODAL_FROM", 10)  # this small mesh counts as large
    supernodal = PoissonSolver(V, F, backend="cholmod")
    assert modes == ["simplicial", "supernodal"]
    assert (supernodal.solve(J) - simplicial.solve(J)).abs().max() <= 1e-10
