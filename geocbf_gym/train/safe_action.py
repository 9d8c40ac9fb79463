"""Learning from the safe action: PPO told what the shield made of its action.

By default a shielded learner is trained on the action it *proposed* (``train/rl.py``): the shield
is part of the environment, and the learner never sees how the projection changed its action,
so it keeps spending samples pushing into rows it cannot cross.  With ``learn_from="safe"`` the
rollout stores the action the shield let through instead, in the learner's own units,

    a_learned = clip(a, −1, 1) + (u_safe − u_proposed) / (s·ū),

with a the learner's sampled action, ū the input bound and s the residual scale (1 for a learner
that proposes the action itself, ``train/residual.py``).  Without a residual a_learned is the safe
action exactly; with one it is the residual whose proposal is u_safe wherever the proposal was
not clipped to the input box.  The log-probability PPO stores is recomputed for a_learned under
the policy that sampled a, so the policy's likelihood, and its gradient, are those of the safe
action: the projection is inside what the learner learns from, not hidden in the transition.
Where the shield did not intervene, the rollout keeps the sampled action as it is.  The env
applied u_safe, and a_learned proposes u_safe again (the shield answers a safe proposal with
itself), so the stored transition is one the environment can produce.

The price is that a_learned was not sampled from the policy: PPO's update treats it as if it
had been, a bias that shrinks as the policy learns to propose safe actions (where the shield does
not intervene, the two coincide).  The intervention penalty (``intervention_penalty``) can be
used with it.

:class:`SafeActionLearning` is the SB3 callback that does it, between the env's step and the
rollout buffer's ``add`` (SB3 gives a callback the rollout's local variables; the action array and
the log-probabilities are changed in place).  The corrections come from
``VecSafetyStatistics``'s ``info["action_correction"]`` = (u_safe − u_proposed)/ū, made with
the bound of the episode that took the step.
"""

from __future__ import annotations

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from typing_extensions import override

from geocbf_gym.train.sb3_vector import CORRECTION_KEY

__all__ = ["SafeActionLearning"]


class SafeActionLearning(BaseCallback):
    """Replaces each step's sampled actions in PPO's rollout by the safe ones, with their
    log-probabilities (module docstring).

    Args:
        residual_scale: s of the residual learner (0: the learner proposes the action itself).
    """

    def __init__(self, residual_scale: float = 0.0) -> None:
        super().__init__()
        self.scale = float(residual_scale) or 1.0
        self.replaced = 0  # rollout actions replaced by a different safe action

    @override
    def _on_step(self) -> bool:
        rollout = self.locals
        if "log_probs" not in rollout:  # an off-policy learner: refused by TrainConfig.validate
            raise TypeError("SafeActionLearning works on an on-policy (PPO) rollout")
        actions, infos = rollout["actions"], rollout["infos"]
        corrected = [i for i, info in enumerate(infos) if info[CORRECTION_KEY].any()]
        if not corrected:
            return True  # nothing to replace: the rollout keeps the sampled actions
        for i in corrected:  # clipped first: the action the env received (SB3 clips a copy)
            actions[i] = np.clip(actions[i], -1.0, 1.0) + infos[i][CORRECTION_KEY] / self.scale
        self.replaced += len(corrected)
        with torch.no_grad():
            _, log_probs, _ = self.model.policy.evaluate_actions(rollout["obs_tensor"], torch.as_tensor(actions))
        rollout["log_probs"].copy_(log_probs)
        self.logger.record("shield/learned_from_safe", self.replaced)
        return True
