"""The shield as a differentiable layer: safe actions whose gradient reaches the proposal.

:func:`safe_actions` ``(shield, proposals)`` returns the shield's safe actions for a torch tensor
of proposed actions, as :meth:`~geocbf_gym.shields.CBFShield.shield` computes them (no env
step), and its backward pass multiplies by the Jacobian ∂a_safe/∂a_proposed of the exact
solver's answer (``ShieldCore.jacobian``: on the piece of fixed active rows A the answer is the
H-projection of the proposal, I − H⁻¹Aᵀ(AH⁻¹Aᵀ)⁺A, in action units; a clipped entry's column
is 0).  So a learner whose actor outputs the proposal can be trained on what the shield makes
of it (a critic of the safe action, a penalty on the correction), the gradient flowing through
the projection instead of treating the shield as part of the environment.

The answer is piecewise affine in the proposal: where its active set changes the Jacobian is
that of the piece the answer is on (a one-sided derivative; such kinks have measure zero).
``tests/test_differentiable.py`` checks it against finite differences of the solver on every
env, with and without the CLF row, at duplicated rows, and with ``torch.autograd.gradcheck``.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["ShieldedActions", "safe_actions"]


class ShieldedActions(torch.autograd.Function):
    """``(proposals, shield) -> safe actions`` (module docstring): (m,) with a ``CBFShield``,
    (N, m) with a ``VectorCBFShield``; the gradient reaches the proposals only."""

    @staticmethod
    def forward(ctx, proposals: torch.Tensor, shield) -> torch.Tensor:
        """The shield's safe actions for ``proposals``, with its Jacobian kept for the backward pass."""
        safe, _ = shield.shield(proposals.detach().cpu().numpy().astype(float))
        ctx.save_for_backward(torch.as_tensor(shield.jacobian(), dtype=proposals.dtype, device=proposals.device))
        return torch.as_tensor(np.asarray(safe), dtype=proposals.dtype, device=proposals.device)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        """Jᵀ times the gradient of the safe actions: the gradient of the proposals (none for the shield)."""
        (jacobian,) = ctx.saved_tensors
        # ∂L/∂a_p = Jᵀ ∂L/∂a_safe, one Jacobian per sub-env.
        return (grad.unsqueeze(-2) @ jacobian).squeeze(-2), None


def safe_actions(shield, proposals: torch.Tensor) -> torch.Tensor:
    """The safe actions for ``proposals`` at the shield's env's current state(s), differentiable
    in the proposals (:class:`ShieldedActions`)."""
    return ShieldedActions.apply(proposals, shield)
