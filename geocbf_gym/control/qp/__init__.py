"""The CBF-CLF-QP with input bounds (:mod:`~geocbf_gym.control.qp.problem`), its exact compiled
solver (:mod:`~geocbf_gym.control.qp.exact`: one algorithm for one instance and for a batch) and
the reference backends cvxpy + Clarabel and quadprog (:mod:`~geocbf_gym.control.qp.reference`)."""

from geocbf_gym.control.qp.exact import (
    ROW_TOL,
    STATUS_BAD_LIMIT,
    STATUS_NONFINITE,
    compile_solver,
    metric_arrays,
    problem_hooks,
    solve,
    solve_batch,
)
from geocbf_gym.control.qp.problem import (
    BatchQPResult,
    QPBatch,
    QPProblem,
    QPResult,
    active_names,
    answer_jacobians,
    batch_input_bounds,
    box_labels,
    input_bounds,
    projection_jacobian,
)
from geocbf_gym.control.qp.reference import quadprog_arrays, solve_cvxpy, solve_quadprog

__all__ = [
    "ROW_TOL",
    "STATUS_BAD_LIMIT",
    "STATUS_NONFINITE",
    "BatchQPResult",
    "QPBatch",
    "QPProblem",
    "QPResult",
    "active_names",
    "answer_jacobians",
    "batch_input_bounds",
    "box_labels",
    "compile_solver",
    "input_bounds",
    "metric_arrays",
    "problem_hooks",
    "projection_jacobian",
    "quadprog_arrays",
    "solve",
    "solve_batch",
    "solve_cvxpy",
    "solve_quadprog",
]
