"""Single-file PPO (CleanRL style) in torch on a native geocbf vector env under VectorCBFShield.

``gym.make_vec(..., vectorization_mode="vector_entry_point")`` builds N sub-envs stepped as one
batch, and ``VectorCBFShield`` projects all N proposed actions through the CBF-QP at once.  The
vector env resets a finished sub-env on its *next* step (gymnasium's NEXT_STEP autoreset): that
step ignores the action, so it is masked out of the loss, and the last observation of a
truncated episode is a true next state to bootstrap the value from.  Violations are counted from
``info["violation"]`` (one flag per sub-env) over every training step.

    python examples/cleanrl_ppo_vector.py --env geocbf/Pendulum3D-v0 --num-envs 64 --timesteps 500000
"""

import argparse

import gymnasium as gym
import numpy as np
import torch
from torch import nn

import geocbf_gym  # registers the env ids
from geocbf_gym.shields import VectorCBFShield


def mlp(inputs: int, outputs: int, last_std: float) -> nn.Sequential:
    layers = [nn.Linear(inputs, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, outputs)]
    for layer in layers[::2]:
        nn.init.orthogonal_(layer.weight, np.sqrt(2) if layer is not layers[-1] else last_std)
        nn.init.zeros_(layer.bias)
    return nn.Sequential(*layers)


class Agent(nn.Module):
    def __init__(self, observations: int, actions: int):
        super().__init__()
        self.critic = mlp(observations, 1, 1.0)
        self.actor_mean = mlp(observations, actions, 0.01)
        self.actor_logstd = nn.Parameter(torch.zeros(actions))

    def value(self, obs):
        return self.critic(obs).squeeze(-1)

    def act(self, obs, action=None):
        mean = self.actor_mean(obs)
        dist = torch.distributions.Normal(mean, self.actor_logstd.exp().expand_as(mean))
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(-1), self.value(obs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="geocbf/Pendulum3D-v0", choices=geocbf_gym.ENV_IDS)
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--num-steps", type=int, default=64, help="steps per sub-env per rollout")
    parser.add_argument("--timesteps", type=int, default=500_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learning-rate", type=float, default=3e-4)
    args = parser.parse_args()
    gamma, lam, clip, epochs, minibatches = 0.99, 0.95, 0.2, 10, 8
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)

    envs = VectorCBFShield(gym.make_vec(args.env, num_envs=args.num_envs, vectorization_mode="vector_entry_point"))
    envs = gym.wrappers.vector.NormalizeObservation(envs)
    envs = gym.wrappers.vector.NormalizeReward(envs, gamma=gamma)
    n, T = args.num_envs, args.num_steps
    agent = Agent(envs.single_observation_space.shape[0], envs.single_action_space.shape[0])
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)

    obs_buf = torch.zeros((T, n, envs.single_observation_space.shape[0]))
    act_buf = torch.zeros((T, n, envs.single_action_space.shape[0]))
    logp_buf, rew_buf, val_buf = torch.zeros((T, n)), torch.zeros((T, n)), torch.zeros((T, n))
    valid_buf, term_buf, end_buf = torch.zeros((T, n)), torch.zeros((T, n)), torch.zeros((T, n))
    obs = torch.tensor(envs.reset(seed=args.seed)[0], dtype=torch.float32)
    resetting = np.zeros(n, dtype=bool)  # this step resets the sub-env (NEXT_STEP autoreset)
    steps = violations = 0
    for _ in range(max(1, args.timesteps // (n * T))):
        for t in range(T):
            with torch.no_grad():
                action, logp, value = agent.act(obs)
            next_obs, reward, terminated, truncated, info = envs.step(np.clip(action.numpy(), -1.0, 1.0))
            steps += int((~resetting).sum())
            violations += int(np.sum(info.get("violation", 0)))
            obs_buf[t], act_buf[t], logp_buf[t], val_buf[t] = obs, action, logp, value
            rew_buf[t] = torch.as_tensor(reward, dtype=torch.float32)
            valid_buf[t] = torch.as_tensor(~resetting, dtype=torch.float32)
            term_buf[t] = torch.as_tensor(terminated, dtype=torch.float32)
            resetting = terminated | truncated
            end_buf[t] = torch.as_tensor(resetting, dtype=torch.float32)
            obs = torch.tensor(next_obs, dtype=torch.float32)

        with torch.no_grad():  # generalised advantage estimation, episode by episode
            next_value, advantages, last = agent.value(obs), torch.zeros((T, n)), torch.zeros(n)
            for t in reversed(range(T)):
                bootstrap = next_value if t == T - 1 else val_buf[t + 1]
                delta = rew_buf[t] + gamma * bootstrap * (1 - term_buf[t]) - val_buf[t]
                last = delta + gamma * lam * (1 - end_buf[t]) * last
                advantages[t] = last
            returns = advantages + val_buf

        keep = valid_buf.reshape(-1).bool()  # reset steps took no action: not in the loss
        b_obs, b_act = obs_buf.reshape(T * n, -1)[keep], act_buf.reshape(T * n, -1)[keep]
        b_logp, b_adv, b_ret = logp_buf.reshape(-1)[keep], advantages.reshape(-1)[keep], returns.reshape(-1)[keep]
        size = len(b_obs)
        for _ in range(epochs):
            for batch in torch.randperm(size).chunk(minibatches):
                _, logp, value = agent.act(b_obs[batch], b_act[batch])
                ratio = (logp - b_logp[batch]).exp()
                adv = (b_adv[batch] - b_adv[batch].mean()) / (b_adv[batch].std() + 1e-8)
                policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - clip, 1 + clip)).mean()
                value_loss = 0.5 * ((value - b_ret[batch]) ** 2).mean()
                loss = policy_loss + 0.5 * value_loss  # no entropy bonus, as CleanRL's continuous PPO
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
                optimizer.step()
        print(f"steps {steps:>8}  violations {violations}  mean normalised reward {float(rew_buf.mean()):.3f}")
    envs.close()
    print(f"training: {violations} violating steps in {steps}")
    raise SystemExit(1 if violations else 0)  # a violation under the shield is a bug


if __name__ == "__main__":
    main()
