"""Train stable-baselines3 SAC under the CBF shield; count violations in training and evaluation.

SAC learns off-policy from a replay buffer of the actions it proposed; the shield (the
environment's part) applied the safe ones.  The training violations are read from ``info`` by a
callback; the evaluation runs ``geocbf_gym.train.rollout``, the episode loop the project's own
reports use, which returns the return, violations and shield interventions of an episode.

    python examples/sb3_sac_shielded.py --env geocbf/Pendulum3D-v0 --timesteps 30000
"""

import argparse

import gymnasium as gym
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

import geocbf_gym  # registers the env ids
from geocbf_gym.shields import CBFShield
from geocbf_gym.train.rollout import rollout


class ViolationCounter(BaseCallback):
    """Counts the training steps that violated a constraint and those the shield changed."""

    def __init__(self):
        super().__init__()
        self.steps = self.violations = self.interventions = 0

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.steps += 1
            self.violations += info["violation"]
            self.interventions += info["shield"]["intervened"]
        return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="geocbf/Pendulum3D-v0", choices=geocbf_gym.ENV_IDS)
    parser.add_argument("--timesteps", type=int, default=30_000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)

    env = CBFShield(gym.make(args.env, scenario="random"))
    model = SAC("MlpPolicy", env, learning_starts=min(1000, args.timesteps // 2), seed=args.seed, device="cpu")
    counter = ViolationCounter()
    model.learn(args.timesteps, callback=counter)
    print(
        f"training: {counter.violations} violating steps in {counter.steps} "
        f"(the shield changed {counter.interventions / counter.steps:.0%} of the actions)"
    )

    def policy(env, obs):
        return model.predict(obs, deterministic=True)[0]

    violations = counter.violations
    for episode in range(args.eval_episodes):
        result = rollout(env, policy, seed=10_000 + episode)  # scenarios the training never drew
        print(f"episode {episode}: return {result.episode_return:.3f}, {result.violations} violations")
        violations += result.violations
    raise SystemExit(1 if violations else 0)  # a violation under the shield is a bug


if __name__ == "__main__":
    main()
