"""Differentiable Poisson solve from per-face Jacobians to vertices (paper eq. 1).

Convention. For face i with source corners x_0, x_1, x_2 and hat functions phi_k, the Jacobian of a
vertex map V is the 3x3 matrix

    grad_i(V) = sum_k V_k (grad phi_k)^T,     grad_i(V)[r, d] = dV_r / dx_d,

so it maps source edges to deformed edges: grad_i(V) (x_b - x_a) = V_b - V_a. For the source itself
grad_i(X) = I - n_i n_i^T (the tangent projector). ``solve(J)`` returns

    argmin_V  sum_i area_i || grad_i(V) - J_i ||_F^2

with each connected component's vertex centroid held at its source centroid. Because every grad phi_k
is tangent to face i, the right-hand side G^T M J only sees J_i (I - n_i n_i^T): J = I and
J = I - n n^T give the same rhs, and since the source attains zero energy for the latter, J = I
reproduces the source exactly. So optimisation starts from J = I and the regulariser sum ||J - I|| is
exactly zero at step 0 (starting from jacobians_from_vertices(source) = I - n n^T, as the official
code does, solves to the same mesh but makes that regulariser non-zero).

Linear algebra. G : (3F, N) stacks grad phi row by row (row 3*i + d), M = diag(area repeated 3x),
L = G^T M G. L's null space is one translation per connected component: one vertex per component is
pinned (removed from the system), the reduced SPD matrix is factorised once, and the solution is then
shifted so each component keeps its source centroid. Vertices no face references stay at their
source positions. The backward pass reuses the factor (L is symmetric).
"""
from __future__ import annotations

import functools

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from scipy.sparse.csgraph import reverse_cuthill_mckee
from torch.autograd.function import once_differentiable

# the repair's own test of faces, so that a mesh repaired by meshup_nb.mesh always passes the check
# here; the same component labelling as Mesh.components()
from meshup_nb.mesh import MeshError, double_areas_and_normals, face_defects, squared_edge_lengths, vertex_components

__all__ = ["PoissonSolver", "factorise", "pick_backend"]

_BACKENDS = ("auto", "splu", "cholmod")


class PoissonSolver:
    """Jacobians -> vertices, factorised once per mesh.

    vertices : (N,3) float array or tensor (source positions), faces : (F,3) int array or tensor.
    backend : "splu" (scipy SuperLU in symmetric mode, see ``_splu_spd``), "cholmod" (scikit-sparse,
              optional install) or "auto" (CHOLMOD when importable, else splu).
    """

    # the factor (scipy / CHOLMOD) lives on the CPU whatever device the run is on: torch has no
    # sparse Cholesky on MPS. Only the dense J and V cross to it and back, cast in numpy (MPS has
    # no float64), and every solve returns on J's device
    device = torch.device("cpu")

    def __init__(self, vertices, faces, *, backend: str = "auto"):
        V = _to_numpy(vertices, np.float64)
        F = _to_numpy(faces, np.int64)
        _check_mesh(V, F)
        self.vertices = V
        self.faces = F
        self.n_vertices = len(V)
        self.n_faces = len(F)

        grads, double_areas, normals = _hat_gradients(V, F)
        self.areas = double_areas / 2.0  # (F,)
        self._grads = grads  # (F,3,3): [face, corner k, coordinate d] = d phi_k / d x_d
        self._normals = normals
        e1 = V[F[:, 1]] - V[F[:, 0]]
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        self._frames = np.stack([e1, np.cross(normals, e1)], axis=2)  # (F,3,2)
        self._torch_grads: dict = {}
        self._torch_frames: dict = {}
        self._torch_faces: dict = {}

        rows = (3 * np.arange(self.n_faces)[:, None, None] + np.arange(3)[None, None, :]).repeat(3, axis=1)
        cols = np.broadcast_to(F[:, :, None], (self.n_faces, 3, 3))
        G = sp.csr_matrix(
            (grads.reshape(-1), (rows.reshape(-1), cols.reshape(-1))), shape=(3 * self.n_faces, self.n_vertices)
        )
        weights = np.repeat(self.areas, 3)
        GtM = (G.T @ sp.diags(weights)).tocsr()
        L = (GtM @ G).tocsr()

        self._L, self._GtM = L, GtM  # kept for solve_fixed_outside
        self.vertex_components, self.n_components = vertex_components(F, self.n_vertices)  # (N,), -1: no face
        self.isolated = np.flatnonzero(self.vertex_components < 0)

        in_component = self.vertex_components >= 0
        comp_ids = self.vertex_components[in_component]
        # lowest vertex id of each component is pinned
        pinned = np.full(self.n_components, self.n_vertices, dtype=np.int64)
        np.minimum.at(pinned, comp_ids, np.flatnonzero(in_component))
        free = in_component.copy()
        free[pinned] = False
        free = np.flatnonzero(free)
        # free vertices are kept in reverse Cuthill-McKee order of their reduced system, so the
        # factorisation sees a good input order (see _splu_spd) at no cost per solve
        L_free = L[free][:, free]
        order = reverse_cuthill_mckee(L_free.tocsr(), symmetric_mode=True)
        self._free = free[order]
        counts = np.bincount(comp_ids, minlength=self.n_components).astype(np.float64)
        self._average = sp.csr_matrix(
            (1.0 / counts[comp_ids], (comp_ids, np.flatnonzero(in_component))),
            shape=(self.n_components, self.n_vertices),
        )  # (C,N) component means
        self._in_component = in_component
        self._comp_ids = comp_ids
        self._single = self.n_components == 1 and len(self.isolated) == 0
        self._centroids = self._average @ V  # (C,3) source centroids

        self._L_free = L_free[order][:, order].tocsc()
        # rhs = G^T M J acting on J's own memory layout, vec(J)[9f + 3r + d] = J[f, r, d], so no
        # transposed copy of J (or of dL/dJ) is ever made: row 3k + r of the free rows, one block per r
        A = GtM[self._free].tocoo()  # (n_free, 3F): [k, 3f + d]
        face, d = np.divmod(A.col, 3)
        r = np.arange(3)
        self._rhs_op = sp.csr_matrix(
            (
                np.repeat(A.data, 3),
                ((3 * A.row[:, None] + r).reshape(-1), (9 * face[:, None] + 3 * r + d[:, None]).reshape(-1)),
            ),
            shape=(3 * len(self._free), 9 * self.n_faces),
        )
        # the backward's product in row-major form: scipy's CSC mat-vec (a CSR's .T) is ~2.5x slower
        self._rhs_op_T = self._rhs_op.T.tocsr()
        self.backend = pick_backend(backend)
        try:
            self._solve_free = factorise(self._L_free, self.backend)
        except Exception as exc:
            # CHOLMOD: CholmodNotPositiveDefiniteError; SuperLU: RuntimeError "Factor is exactly singular"
            if not (isinstance(exc, RuntimeError) or type(exc).__module__.startswith("sksparse")):
                raise
            _raise_factorisation_failure(self, exc)

    # ------------------------------------------------------------------ public
    def solve(self, J: torch.Tensor, keep=None) -> torch.Tensor:
        """Vertices from Jacobians, differentiable w.r.t. J.

        J : (F,3,3) or (B,F,3,3) float tensor (or (…,F,3,2) in the tangent frames, see
            :meth:`to_tangent_frames`). keep : (F,) or (B,F) bool; Jacobians outside it are set to I
            first (the paper's final step of single-target localisation).
        Returns V : (N,3) or (B,N,3), with J's dtype and device.
        """
        if not isinstance(J, torch.Tensor):
            raise TypeError(f"PoissonSolver.solve: J must be a torch tensor, got {type(J).__name__}")
        if not J.is_floating_point():
            raise TypeError(f"PoissonSolver.solve: J must be a float tensor, got {J.dtype}")
        if J.ndim not in (3, 4) or J.shape[-3:] not in ((self.n_faces, 3, 3), (self.n_faces, 3, 2)):
            raise ValueError(
                f"PoissonSolver.solve: J has shape {tuple(J.shape)}; expected ({self.n_faces},3,3), "
                f"(B,{self.n_faces},3,3) or the tangent-frame form (...,{self.n_faces},3,2)"
            )
        if J.shape[-1] == 2:
            J = self.from_tangent_frames(J)
        if keep is not None:
            keep = torch.as_tensor(keep, device=J.device)
            if keep.dtype != torch.bool or keep.shape not in (J.shape[-3:-2], J.shape[:-2]):
                raise ValueError(
                    f"PoissonSolver.solve: keep must be a bool mask of shape ({self.n_faces},) or "
                    f"{tuple(J.shape[:-2])}, got {keep.dtype} {tuple(keep.shape)}"
                )
            eye = torch.eye(3, dtype=J.dtype, device=J.device)
            J = torch.where(keep[..., None, None], J, eye)
        batched = J.ndim == 4
        V = _PoissonSolve.apply(J if batched else J[None], self)
        return V if batched else V[0]

    def solve_fixed_outside(self, J: torch.Tensor, keep) -> torch.Tensor:
        """Vertices with every vertex outside ``keep`` held at its source position (not differentiable).

        J : (F,3,3); keep : (F,) bool. The vertices of kept faces solve eq. 1 with the others as
        Dirichlet boundary, so the region outside the mask stays exactly where it was and the kept
        region joins it continuously. This enforces "J = I outside" exactly, where ``solve(J, keep)``
        (the paper) only fits it in least squares and lets the surface next to the mask drift
        (measured on the bundled model, icosphere, top cap: mean displacement outside / inside 0.41).
        A component with no vertex outside the mask has no boundary and is solved as in ``solve``.
        Returns (N,3) with J's dtype and device.
        """
        keep = torch.as_tensor(keep).to(self.device).numpy()
        if keep.dtype != bool or keep.shape != (self.n_faces,) or tuple(J.shape) != (self.n_faces, 3, 3):
            raise ValueError(
                f"PoissonSolver.solve_fixed_outside: J must be ({self.n_faces},3,3) and keep a ({self.n_faces},) "
                f"bool mask, got J {tuple(J.shape)}, keep {keep.dtype} {keep.shape}"
            )
        with torch.no_grad():
            V = _to_numpy(self.solve(J, keep=torch.as_tensor(keep, device=J.device)), np.float64)
        inside = np.zeros(self.n_vertices, dtype=bool)
        inside[self.faces[keep].reshape(-1)] = True
        fixed = ~inside & self._in_component
        bounded = np.zeros(self.n_components, dtype=bool)
        bounded[self.vertex_components[fixed]] = True
        free = inside & bounded[np.maximum(self.vertex_components, 0)]
        if free.any():
            Jn = np.where(keep[:, None, None], _to_numpy(J, np.float64), np.eye(3))
            b = self._GtM @ Jn.transpose(0, 2, 1).reshape(3 * self.n_faces, 3)  # (N,3)
            L_free_rows = self._L[free]
            rhs = b[free] - L_free_rows[:, fixed] @ self.vertices[fixed]
            L_ff = L_free_rows[:, free].tocsc()
            V[free] = factorise(L_ff, self.backend)(rhs)
        V[fixed] = self.vertices[fixed]
        if not np.isfinite(V).all():
            _raise_non_finite("forward", "J", "faces", J)
        return _to_torch(V, J)

    def identity_jacobians(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """(F,3,3) identities: ``solve`` maps them to the source mesh exactly."""
        return torch.eye(3, dtype=dtype, device=device).repeat(self.n_faces, 1, 1)

    def jacobians_from_vertices(self, V) -> torch.Tensor:
        """grad_i(V) for every face: V (N,3) or (B,N,3) -> (F,3,3) or (B,F,3,3), differentiable.

        Of the source vertices this gives I - n n^T, not I (both solve back to the source).
        """
        V = torch.as_tensor(V)
        if not V.is_floating_point() or V.shape[-2:] != (self.n_vertices, 3) or V.ndim not in (2, 3):
            raise ValueError(
                f"PoissonSolver.jacobians_from_vertices: V must be a float (N,3) or (B,N,3) with "
                f"N={self.n_vertices}, got {V.dtype} {tuple(V.shape)}"
            )
        grads = self._cached(self._torch_grads, self._grads, V)
        if V.device not in self._torch_faces:
            self._torch_faces[V.device] = torch.as_tensor(self.faces, device=V.device)
        corners = V[..., self._torch_faces[V.device], :]  # (...,F,3 corners,3 coords)
        return torch.einsum("...fkr,fkd->...frd", corners, grads)

    @property
    def tangent_frames(self) -> np.ndarray:
        """(F,3,2) orthonormal frame of each source face: first edge direction, normal x that."""
        return self._frames

    def to_tangent_frames(self, J: torch.Tensor) -> torch.Tensor:
        """NJF's restriction: J (…,F,3,3) -> J T (…,F,3,2), J acting on the face's tangent plane only.
        ``solve`` gives the same vertices for both forms."""
        return J @ self._cached(self._torch_frames, self._frames, J)

    def from_tangent_frames(self, J2: torch.Tensor) -> torch.Tensor:
        """(…,F,3,2) -> (…,F,3,3) as J2 T^T (zero on the normal)."""
        return J2 @ self._cached(self._torch_frames, self._frames, J2).transpose(-1, -2)

    # ------------------------------------------------------------------ numpy core
    # The factor solves (n_free, 3B) blocks whose columns are (batch, coordinate): one multi-RHS
    # solve serves the whole batch.
    def _forward(self, J: np.ndarray) -> np.ndarray:
        """J (B,9F) float64 (rows = vec(J_b)) -> V (N,3B) [vertex, (batch, r)]."""
        B = J.shape[0]
        n_free = len(self._free)
        rhs = (self._rhs_op @ J.T).reshape(n_free, 3, B).transpose(0, 2, 1).reshape(n_free, 3 * B)
        V = np.zeros((self.n_vertices, 3 * B))
        V[self._free] = self._solve_free(rhs)
        target = np.tile(self._centroids, (1, B))
        if self._single:
            V += target - V.mean(axis=0)
        else:
            V[self._in_component] += (target - self._average @ V)[self._comp_ids]
            V[self.isolated] = np.tile(self.vertices[self.isolated], (1, B))
        return V

    def _backward(self, g: np.ndarray) -> np.ndarray:
        """dL/dV (N,3B) -> dL/dJ (B,9F), the adjoint of :meth:`_forward`'s linear part."""
        B = g.shape[1] // 3
        # adjoint of the centroid shift (a symmetric projector); isolated vertices are constants
        if self._single:
            g = g - g.mean(axis=0)
        else:
            g = g.copy()
            g[self._in_component] -= (self._average @ g)[self._comp_ids]
        Y = self._solve_free(g[self._free])
        Y = Y.reshape(-1, B, 3).transpose(0, 2, 1).reshape(-1, B)
        return (self._rhs_op_T @ Y).T

    def _cached(self, cache: dict, array: np.ndarray, like: torch.Tensor) -> torch.Tensor:
        key = (like.dtype, like.device)
        if key not in cache:
            cache[key] = torch.as_tensor(array, dtype=like.dtype, device=like.device)
        return cache[key]


class _PoissonSolve(torch.autograd.Function):
    """J (B,F,3,3) -> V (B,N,3), computed in float64 on the CPU.

    Casts and layout changes are done in numpy, not torch: torch splits such medium-sized copies
    over its intra-op thread pool, which stalls when the other cores are busy (measured here on 2
    shared cores with the copies in torch: fwd+bwd at 10k faces 30 ms with 2 threads, 9 ms with 1)."""

    @staticmethod
    def forward(ctx, J: torch.Tensor, solver: PoissonSolver) -> torch.Tensor:
        B = J.shape[0]
        Jn = np.ascontiguousarray(J.detach().to(solver.device).numpy(), dtype=np.float64).reshape(B, 9 * solver.n_faces)
        V = solver._forward(Jn)
        if not np.isfinite(V.sum()):  # NaN/inf anywhere in J reaches V through the solve (and the sum)
            _raise_non_finite("forward", "J", "faces", J)
        ctx.solver = solver
        return _to_torch(V.reshape(solver.n_vertices, B, 3).transpose(1, 0, 2), J)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_V: torch.Tensor):
        solver = ctx.solver
        B = grad_V.shape[0]
        g = grad_V.detach().to(solver.device).numpy().transpose(1, 0, 2).reshape(solver.n_vertices, 3 * B)
        g = np.asarray(g, dtype=np.float64)  # read only below: a view of grad_V is fine
        if not np.isfinite(g.sum()):  # one reduction, no (N,3) mask; the sum of finite g stays finite
            _raise_non_finite("backward", "the incoming gradient dL/dV", "vertices", grad_V)
        grad_J = solver._backward(g).reshape(B, solver.n_faces, 3, 3)
        return _to_torch(grad_J, grad_V), None


_NUMPY_DTYPES = {torch.float64: np.float64, torch.float32: np.float32, torch.float16: np.float16}


def _to_torch(a: np.ndarray, like: torch.Tensor) -> torch.Tensor:
    """A contiguous tensor with ``like``'s dtype and device (the cast done by numpy when it can)."""
    if like.dtype not in _NUMPY_DTYPES:  # bfloat16: numpy has no such type
        return torch.from_numpy(np.ascontiguousarray(a)).to(like.device, like.dtype)
    return torch.from_numpy(np.ascontiguousarray(a, dtype=_NUMPY_DTYPES[like.dtype])).to(like.device)


def _raise_non_finite(step: str, what: str, unit: str, t: torch.Tensor):
    bad = ~torch.isfinite(t.detach()).flatten(2).all(dim=2).all(dim=0)
    ids = torch.nonzero(bad).flatten().tolist()
    advice = (
        "Check the optimiser step (learning rate) that produced J."
        if step == "forward"
        else "The loss downstream of the solver (renderer/guidance) produced it."
    )
    raise ValueError(
        f"PoissonSolver.solve ({step}): {what} has NaN/inf at {len(ids)} {unit} (first ids {ids[:5]}); "
        f"refusing to return NaN vertices. {advice}"
    )


# ---------------------------------------------------------------------- helpers
def _to_numpy(a, dtype) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        a = a.detach().to(PoissonSolver.device)  # cast after the move: MPS has no float64
        a = (a if a.dtype in _NUMPY_DTYPES or not a.is_floating_point() else a.double()).numpy()
    return np.ascontiguousarray(np.asarray(a, dtype=dtype))


def _check_mesh(V: np.ndarray, F: np.ndarray) -> None:
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
        raise ValueError(f"PoissonSolver: vertices must have shape (N,3) with N > 0, got {V.shape}")
    if not np.isfinite(V).all():
        raise ValueError("PoissonSolver: vertices contain NaN/inf; load the mesh through meshup_nb.Mesh")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ValueError(f"PoissonSolver: faces must have shape (F,3) with F > 0, got {F.shape}")
    if F.min() < 0 or F.max() >= len(V):
        raise ValueError(
            f"PoissonSolver: faces reference vertex ids {int(F.min())}..{int(F.max())} but there are "
            f"{len(V)} vertices"
        )
    try:
        degenerate, slivers = face_defects(V, F)
    except MeshError as exc:  # a surface of one point, or one too small or too large
        raise ValueError(f"PoissonSolver: {str(exc).removeprefix('face_defects: ')}") from None
    if len(degenerate):
        raise ValueError(
            f"PoissonSolver: {len(degenerate)} degenerate (zero-area) face(s), first ids {degenerate[:5].tolist()}; "
            "their gradient is undefined. Load with meshup_nb.Mesh (repair=True) to drop them"
        )
    if len(slivers):
        raise ValueError(
            f"PoissonSolver: {len(slivers)} sliver face(s) (height under 1e-5 of the longest edge, not inside a "
            f"piece of well-shaped faces), first ids {slivers[:5].tolist()}; the solve is ill-conditioned "
            "there and J = I would not give the source back. Load with meshup_nb.Mesh (repair=True) to drop them"
        )


def _raise_factorisation_failure(solver: PoissonSolver, exc: Exception):
    """Re-raise a failed factorisation as a ValueError naming the worst-shaped faces and their component."""
    V, F = solver.vertices, solver.faces
    # height / longest edge: 0.87 equilateral, 0 collinear
    quality = solver.areas * 2.0 / squared_edge_lengths(V, F).max(axis=1)
    worst = np.argsort(quality, kind="stable")[:5]
    components = solver.vertex_components[F[worst, 0]]
    raise ValueError(
        f"PoissonSolver: the {solver.backend} factorisation of the Poisson system failed "
        f"({type(exc).__name__}: {exc}). The worst-shaped faces are {worst.tolist()} (height / longest edge "
        f"{', '.join(f'{q:.1e}' for q in quality[worst])}) in component(s) {sorted(set(components.tolist()))}. "
        "Load the mesh with meshup_nb.Mesh (repair=True drops slivers and degenerate faces) or remesh it there"
    ) from exc


def _hat_gradients(V: np.ndarray, F: np.ndarray):
    """(grads (F,3,3) [face, corner, coord], double areas (F,), unit normals (F,3))."""
    x0, x1, x2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    double_areas, n = double_areas_and_normals(V, F)
    opposite = np.stack([x2 - x1, x0 - x2, x1 - x0], axis=1)  # edge facing each corner
    grads = np.cross(n[:, None, :], opposite) / double_areas[:, None, None]
    return grads, double_areas, n


def pick_backend(backend: str) -> str:
    """The factorisation backend to use for ``backend``: itself, or for "auto" "cholmod" when
    scikit-sparse imports and "splu" otherwise."""
    if backend not in _BACKENDS:
        raise ValueError(f"PoissonSolver: backend must be one of {_BACKENDS}, got {backend!r}")
    if backend == "splu":
        return backend
    try:
        import sksparse.cholmod  # noqa: F401
    except ImportError:
        if backend == "cholmod":
            raise ImportError(
                "PoissonSolver: backend='cholmod' needs scikit-sparse (pip install 'meshup-nb[cholmod]', "
                "which needs libsuitesparse-dev); use backend='splu' instead"
            ) from None
        return "splu"
    return "cholmod"


SUPERNODAL_FROM = 80_000  # unknowns (free vertices): between the 41k and 164k measured in factorise


def factorise(L: sp.csc_matrix, backend: str):
    """A function b (n,k) -> L^{-1} b with the factor computed once here."""
    if backend == "cholmod":
        from sksparse.cholmod import cholesky

        # The optimisation loop is solve-bound. Up to ~80k faces CHOLMOD's simplicial solve is the
        # faster one for these surface Laplacians; above, the supernodal factor wins both the set-up and
        # the solve. Measured (icosphere, METIS, one thread), 3-RHS solve: 20k / 80k faces simplicial
        # 0.85 / 4.9 ms, supernodal 2.4 / 18 ms (SuperLU 1.8 / 15 ms); 327k faces (164k unknowns)
        # simplicial 13.3 s factorisation and 174 ms, supernodal 3.2 s and 128 ms (shared machine).
        mode = "supernodal" if L.shape[0] > SUPERNODAL_FROM else "simplicial"
        return cholesky(L, mode=mode, ordering_method=_cholmod_ordering())
    return _splu_spd(L).solve


@functools.cache
def _cholmod_ordering() -> str:
    """METIS nested dissection where CHOLMOD was built with it, else CHOLMOD's default (AMD).

    Surface Laplacians are planar-like graphs, where nested dissection fills less than minimum
    degree. Factor entries, AMD -> METIS (CHOLMOD 5 in scikit-sparse 0.4.16, simplicial): icosphere
    20k faces 487k -> 368k, torus 40k faces 1.23M -> 0.80M, icosphere 80k faces 2.75M -> 1.78M; the
    3-RHS solve on the torus 9.6 -> 3.5 ms (one thread, shared machine)."""
    from sksparse.cholmod import CholmodError, analyze

    try:
        analyze(sp.identity(2, format="csc"), mode="simplicial", ordering_method="metis")
    except CholmodError:
        return "default"
    return "metis"


def _splu_spd(L: sp.csc_matrix):
    """SuperLU set up for a symmetric positive definite L.

    scipy's default (COLAMD, partial pivoting) is meant for unsymmetric matrices. For SPD L a
    minimum-degree ordering of A^T + A applied symmetrically with diagonal pivots (no threshold:
    Cholesky needs none) fits better. SuperLU's MMD breaks ties by input order, and on icospheres'
    own vertex order it fills badly (factor 8x slower than default at 20k faces), hence the reverse
    Cuthill-McKee input order PoissonSolver gives L. Measured on one thread, default -> this:
    icosphere 20k faces factor 60 -> 31 ms, 3-RHS solve 3.1 -> 1.9 ms; 80k faces factor 490 ->
    270 ms, solve 19.6 -> 15.3 ms."""
    return spla.splu(L, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
