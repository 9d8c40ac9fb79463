"""Control: the generic CBF and CLF (``certificates``), the QP and its exact solver (``qp``),
the safety filter that assembles them (``safety_filter``), the baseline policies
(``policies``) and the probe of a new system (``checks``).  Compiled kernels and numpy; never imports gymnasium."""

from geocbf_gym.control.certificates import BarrierRows, LyapunovRow, barrier_rows, lyapunov_rows
from geocbf_gym.control.checks import SystemCheckError, check_system
from geocbf_gym.control.policies import CBFCLFQP, Adversarial, CLFMinNorm, GeometricPD, GreedyAdversarial, filter_for
from geocbf_gym.control.qp import QPProblem, QPResult
from geocbf_gym.control.safety_filter import BACKENDS, FilterResult, SafetyFilter

__all__ = [
    "BACKENDS",
    "CBFCLFQP",
    "Adversarial",
    "BarrierRows",
    "CLFMinNorm",
    "FilterResult",
    "GeometricPD",
    "GreedyAdversarial",
    "LyapunovRow",
    "QPProblem",
    "QPResult",
    "SafetyFilter",
    "SystemCheckError",
    "barrier_rows",
    "check_system",
    "filter_for",
    "lyapunov_rows",
]
