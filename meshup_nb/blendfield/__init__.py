"""Blend fields: Jacobians as a function of the blend weights, J(w), over the whole blend simplex.

The paper runs its optimisation once per weight vector and, for a continuous concept space, falls
back on keyframes with vertex interpolation between them (supplement, "Continuous Concept Space").
A blend field is trained by BSD in one run instead: each step draws a weight vector w from a
:class:`WeightSchedule`, solves the mesh from ``field.jacobians(w)``, applies BSD at exactly those
weights and lets Adam update ``field.parameters()``. Afterwards any w gives its mesh with one
evaluation and one Poisson solve.

Both parameterisations here share one protocol (:class:`JacobianParameterisation`):

* :class:`ConstantJacobians` holds one J and ignores w: today's single run.
* :class:`BernsteinField` is a Bernstein-Bezier simplex of Jacobian control sets C_alpha, one per
  multi-index |alpha| = degree over the barycentric coordinates b of the blend simplex:

      J(w) = sum_alpha B_alpha(b) C_alpha,   B_alpha(b) = degree! / prod_i alpha_i!  prod_i b_i^alpha_i

  polynomial in w, exact at the corners (B_alpha(e_j) is 1 for alpha = degree e_j and 0 otherwise),
  and a partition of unity (sum_alpha B_alpha = (sum_i b_i)^degree = 1), so a field whose control
  sets are all I is the identity everywhere.

Domains (``full``, as in ``keyframes.simplex_grid``): ``full=True`` is the keyframes' simplex, the
concepts share all the weight (sum w = 1, at least two concepts); ``full=False`` is the whole BSD
domain sum w <= 1 (``guidance.bsd.validate_weights``), whose barycentric coordinates are
(w, 1 - sum w): its extra corner, all zeros, is the source itself, and one concept self-blends
over w in [0, 1].

Files (:func:`save_field` / :func:`load_field`): safetensors with the control sets and JSON
metadata (concepts, degree, the mesh's face count and geometry hash, the model and its
fingerprint); a field from another mesh or model, or for another number of concepts, is refused.

Even steps (:class:`ShapePath`): the shape's arc length along a path through the simplex, measured
by Chamfer between neighbouring samples, and the raw weights that equal arc-length steps stand for;
for a trained field, :func:`field_path` and :func:`even_grid` (keyframe weights evenly spaced in shape space).
"""
from .field import (
    SIMPLEX_TOLERANCE,
    BernsteinField,
    BlendFieldError,
    ConstantJacobians,
    JacobianParameterisation,
    check_weights,
    multi_indices,
)
from .files import FIELD_FORMAT, FIELD_VERSION, geometry_hash, load_field, save_field
from .paths import ShapePath, corner_path, even_grid, field_path, path_weights, shape_steps, step_ratio
from .schedule import FieldConfig, FixedWeights, WeightSchedule
from .trained import BlendField

__all__ = ["BlendFieldError", "JacobianParameterisation", "ConstantJacobians", "BernsteinField", "multi_indices",
           "check_weights", "WeightSchedule", "FixedWeights", "geometry_hash", "save_field", "load_field",
           "path_weights", "shape_steps", "step_ratio", "ShapePath",
           "corner_path", "field_path", "even_grid", "FIELD_FORMAT", "FIELD_VERSION",
           "SIMPLEX_TOLERANCE", "FieldConfig", "BlendField"]
