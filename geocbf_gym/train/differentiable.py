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

:func:`qp_answers` ``(batch, proposals)`` is the same layer for a QP of one's own: the answers of
``qp.solve_batch`` for a :class:`~geocbf_gym.control.qp.QPBatch` whose proposals are the tensor
``proposals`` (N, m), with the Jacobian of each answer (``qp.answer_jacobians``, the one the
shield's Jacobian is made of).  A policy that holds a state's QP rows (they do not depend on the
proposal) can map its output through them at any parameters, in the forward and backward pass.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from geocbf_gym.control import qp

__all__ = ["QPAnswers", "ShieldedActions", "qp_answers", "safe_actions"]


def _vector_jacobian_product(grad: torch.Tensor, jacobian: torch.Tensor) -> torch.Tensor:
    """∂L/∂p = Jᵀ ∂L/∂a for each row of ``grad``: (…, m) against Jacobians (…, m, m)."""
    return (grad.unsqueeze(-2) @ jacobian).squeeze(-2)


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
        return _vector_jacobian_product(grad, jacobian), None  # one Jacobian per sub-env


def safe_actions(shield, proposals: torch.Tensor) -> torch.Tensor:
    """The safe actions for ``proposals`` at the shield's env's current state(s), differentiable
    in the proposals (:class:`ShieldedActions`)."""
    return ShieldedActions.apply(proposals, shield)


class QPAnswers(torch.autograd.Function):
    """``(proposals, batch) -> answers`` (:func:`qp_answers`): (N, m); the gradient reaches the
    proposals only."""

    @staticmethod
    def forward(ctx, proposals: torch.Tensor, batch: qp.QPBatch) -> torch.Tensor:
        """The exact answers of ``batch`` with the proposals ``proposals``, with their Jacobians
        kept for the backward pass."""
        u_p = proposals.detach().cpu().numpy().astype(float)
        result = qp.solve_batch(dataclasses.replace(batch, u_proposed=u_p))
        jacobians = qp.answer_jacobians(result.active, batch.cbf_a, batch.clf_a, batch.H, batch.slack_weight)
        ctx.save_for_backward(torch.as_tensor(jacobians, dtype=proposals.dtype, device=proposals.device))
        return torch.as_tensor(result.u, dtype=proposals.dtype, device=proposals.device)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        """Jᵀ times the gradient of the answers: the gradient of the proposals (none for the batch)."""
        (jacobians,) = ctx.saved_tensors
        return _vector_jacobian_product(grad, jacobians), None


def qp_answers(batch: qp.QPBatch, proposals: torch.Tensor) -> torch.Tensor:
    """The answers (N, m) of ``batch`` (its own ``u_proposed`` replaced by ``proposals``),
    differentiable in the proposals (:class:`QPAnswers`; module docstring)."""
    n, m = np.shape(batch.u_proposed)
    if tuple(proposals.shape) != (n, m):
        raise ValueError(f"proposals must be ({n}, {m}) for this batch, got shape {tuple(proposals.shape)}")
    return QPAnswers.apply(proposals, batch)
