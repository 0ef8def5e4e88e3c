"""Shape metrics used by benchmarks and reports (numpy/scipy only)."""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from meshup_nb.mesh import unit_box

__all__ = ["sample_surface", "chamfer_distance", "normalize_to_unit_box", "mean_dihedral_angle"]


def normalize_to_unit_box(V: np.ndarray) -> np.ndarray:
    """(N,3) positions centred on the bounding-box centre and scaled to a longest side of 1
    (``meshup_nb.mesh.unit_box``; MeshError when all coincide)."""
    return unit_box(V, "normalize_to_unit_box").apply(V)


def sample_surface(V: np.ndarray, F: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n,3) points uniformly distributed over the triangle surface (area-weighted, trimesh's
    ``sample.sample_surface``), the same points for the same seed."""
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
    mesh = trimesh.Trimesh(V, F, process=False)
    if not mesh.area > 0:
        raise ValueError("cannot sample a surface whose faces all have zero area")
    return np.asarray(trimesh.sample.sample_surface(mesh, n, seed=seed)[0])


def mean_dihedral_angle(V: np.ndarray, F: np.ndarray) -> float:
    """Mean angle in degrees between the normals of faces that share an edge (trimesh's
    ``face_adjacency_angles``): 0 for a plane, 5.0 for the 1280-face icosphere; crumples
    and spikes raise it. V : (N,3); F : (F,3) int."""
    mesh = trimesh.Trimesh(np.asarray(V, np.float64), np.asarray(F, np.int64), process=False)
    angles = mesh.face_adjacency_angles
    if len(angles) == 0:
        raise ValueError("a mesh with no two faces sharing an edge has no dihedral angles")
    return float(np.degrees(angles.mean()))


def chamfer_distance(A: np.ndarray, B: np.ndarray) -> float:
    """Symmetric Chamfer distance between point sets A (n,3) and B (m,3): mean squared nearest
    distance both ways, summed."""
    return _chamfer(A, cKDTree(A), B)


def _chamfer(A: np.ndarray, tree_A: cKDTree, B: np.ndarray) -> float:
    dA, _ = cKDTree(B).query(A)
    dB, _ = tree_A.query(B)
    return float(np.mean(dA ** 2) + np.mean(dB ** 2))



def normalize_points(P: np.ndarray) -> np.ndarray:
    """(n,3) points centred on their mean and scaled to an RMS radius of 0.5.

    Unlike :func:`normalize_to_unit_box` this commutes with rotations, so a shape and any turn of
    it normalise to the same size (a box's extent grows by up to sqrt(2) when the shape turns).
    """
    P = np.asarray(P, dtype=np.float64)
    P = P - P.mean(axis=0)
    return P * (0.5 / max(float(np.sqrt((P ** 2).sum(axis=1).mean())), 1e-12))


def yaw_aligned_references(P: np.ndarray, angles: int = 36) -> list[np.ndarray]:
    """``angles`` copies of the point set P (n,3) turned about the vertical (+y) axis through its
    mean, in equal steps over 360 degrees.

    The bundled model is trained on shapes at random turns about the vertical axis (its cameras
    cover every azimuth), so any turn of a reference is an equally correct result: compare against
    all of them with :func:`yaw_aligned_chamfer`, after :func:`normalize_points` on both sides.
    """
    P = np.asarray(P, dtype=np.float64)
    centre = P.mean(axis=0)
    out = []
    for theta in np.linspace(0.0, 2.0 * np.pi, angles, endpoint=False):
        c, s = np.cos(theta), np.sin(theta)
        R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        out.append((P - centre) @ R.T + centre)
    return out


def yaw_aligned_chamfer(A: np.ndarray, references: list[np.ndarray]) -> float:
    """The smallest :func:`chamfer_distance` from A (n,3) to any of ``references`` (turns of one shape)."""
    tree = cKDTree(A)  # built once for all turns
    return min(_chamfer(A, tree, B) for B in references)
