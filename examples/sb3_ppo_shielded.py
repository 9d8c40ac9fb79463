"""Train stable-baselines3 PPO under the CBF shield and count constraint violations.

Every training env is a geocbf env wrapped in ``CBFShield``: the agent proposes an action, the
shield projects it through the geometric CBF-QP and the env applies the safe one.  A callback
counts ``info["violation"]`` (some g_i < 0 during the step) over every training step; the
evaluation counts them again, acting through the shield.

    python examples/sb3_ppo_shielded.py --env geocbf/SphericalPendulum-v0 --timesteps 100000
"""

import argparse

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

import geocbf_gym  # registers the env ids
from geocbf_gym.shields import CBFShield


class ViolationCounter(BaseCallback):
    """Counts the training steps that violated a constraint, over all envs."""

    def __init__(self):
        super().__init__()
        self.steps = self.violations = 0

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.steps += 1
            self.violations += info["violation"]
        return True


def shielded_env(env_id: str) -> gym.Env:
    return CBFShield(gym.make(env_id, scenario="random"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="geocbf/SphericalPendulum-v0", choices=geocbf_gym.ENV_IDS)
    parser.add_argument("--timesteps", type=int, default=100_000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)  # small networks on CPU: one thread is fastest

    venv = make_vec_env(shielded_env, n_envs=8, seed=args.seed, env_kwargs={"env_id": args.env})
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, seed=args.seed, device="cpu")
    counter = ViolationCounter()
    model.learn(args.timesteps, callback=counter)
    print(f"training: {counter.violations} violating steps in {counter.steps}")

    env = shielded_env(args.env)
    for episode in range(args.eval_episodes):
        obs, _ = env.reset(seed=10_000 + episode)  # scenarios the training never drew
        total = violations = interventions = 0
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            total += reward
            violations += info["violation"]
            interventions += info["shield"]["intervened"]
            done = terminated or truncated
        print(f"episode {episode}: return {total:.3f}, {violations} violations, {interventions} interventions")
        counter.violations += violations
    raise SystemExit(1 if counter.violations else 0)  # a violation under the shield is a bug


if __name__ == "__main__":
    main()
