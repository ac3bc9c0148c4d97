"""PPO with and without a model-based representation, at four network sizes (single task, gymnasium MuJoCo).

The first experiment of the paper (its Figure 1): standard PPO against PPO whose actor and critic read a
latent state z = phi(s) trained with predictive (model-based) objectives, as MR.Q's encoder is
(Fujimoto et al., 2025, "Towards General-Purpose Model-Free Reinforcement Learning").

Plain PPO (`--no-mb-rep` and the other defaults) computes what CleanRL's `ppo_continuous_action.py` computes
(Huang et al., 2022, "The 37 Implementation Details of PPO"; CleanRL master, written for gymnasium 0.29.1,
and its gymnasium-1.x port, vwxyzjn/cleanrl PR #516, which uses SAME_STEP autoreset as this file does).
Checked on CPU: with the same seed and flags, the weights after training are bitwise equal to those
PR #516's script saves when run on this project's gymnasium 1.4 (given the observation space its
TransformObservation call lacks, below), on Hopper-v4 (2 envs x 256 steps x 3 iterations, terminations)
and HalfCheetah-v4 (1100 steps x 2 iterations: a truncation and a remainder minibatch). What is matched:

- Each sub-env is gymnasium's `gym.make(env_id)` wrapped, innermost first, in FlattenObservation,
  RecordEpisodeStatistics, ClipAction, NormalizeObservation, TransformObservation (clip to +-10),
  NormalizeReward(gamma) and TransformReward (clip to +-10): gymnasium's single-env wrappers, so every
  sub-env keeps its own statistics, inside a SyncVectorEnv with SAME_STEP autoreset (a finished sub-env is
  reset within the same `step`; the returned observation is the new episode's, infos["final_obs"] the last
  one). The sampled action is stored unclipped; ClipAction clips what the simulator gets.
- Observation statistics (running mean/variance, Chan et al.'s parallel update from mean 0, variance 1,
  count 1e-4) are updated with every observation a sub-env's wrapper sees, before it is normalised:
  the first reset observation, each step's observation and, at an episode end, both the final observation
  and the next episode's reset observation (the autoreset passes through the wrappers).
  o' = clip(float32((o - mean) / sqrt(var + 1e-8)), -10, 10).
- Reward scaling, per sub-env: G <- gamma (1 - term_t) G + r_t, with term_t the current step's termination;
  the return statistics are updated with G every step, then r' = clip(r_t / sqrt(var_G + 1e-8), -10, 10).
  G is never reset on a truncation or a reset, and a terminal step leaves G = r_t, which the next episode
  carries on from. gymnasium 0.29.1 (CleanRL master's pin) and 1.4 agree on this; gym's wrapper, which
  CleanRL's first versions used, and early gymnasium releases instead set G = 0 after every termination or
  truncation, after scaling the reward.
- done = term | trunc. By default a truncation is treated as a termination: no bootstrap from the final
  observation, exactly as CleanRL (`--bootstrap-truncation` changes this, below).
- GAE(lambda) over the rollout, returns R = A + V; each epoch reshuffles the flat batch index with numpy's
  global RNG (`np.random.shuffle`, the same array shuffled again each epoch) and takes minibatches of
  batch_size // num_minibatches in order (a remainder forms a last, smaller minibatch); advantages are
  normalised per minibatch (unbiased std + 1e-8); the clipped surrogate, the clipped value loss and the
  entropy bonus are summed; the global gradient norm is clipped to 0.5; Adam (eps 1e-5); the learning rate
  is frac * lr with frac = 1 - (iteration - 1) / num_iterations; with --target-kl the epochs stop once the
  last minibatch's approximate KL exceeds it. num_iterations = total_timesteps // (num_envs * num_steps).
- Networks: separate actor and critic Tanh MLPs (64x64 at `small`), orthogonal initialisation (gain sqrt 2,
  heads 0.01 and 1.0), a state-independent log-std initialised to 0, built in CleanRL's order (critic
  first) so that a seed gives the same initial weights. Seeding as CleanRL: python, numpy and torch with
  --seed, cudnn deterministic, sub-env i reset with seed + i.

gymnasium 1.4 also has vector wrappers (`gymnasium.wrappers.vector.NormalizeObservation` /
`NormalizeReward`) that keep one set of statistics for all sub-envs, update them with the whole batch and,
under SAME_STEP autoreset, see only the observations `step` returns, so they never update with (nor
normalise) a final observation. CleanRL does not use them and neither does this file. gymnasium 1.4
requires TransformObservation's observation-space argument, which CleanRL's call omits; the clip does not
change the space, so it is passed unchanged (no numerical effect).

What differs from CleanRL's script, exactly:

- `--bootstrap-truncation` (off by default): a truncated step is bootstrapped from V(final_obs), the
  wrapper-normalised infos["final_obs"]; only a termination is terminal; the GAE recursion still never
  crosses the reset step.
- Evaluation: CleanRL's training script does not evaluate (its optional post-training `cleanrl_utils`
  evaluation rebuilds the wrapped env with fresh, updating statistics and samples stochastic actions).
  Here evaluations run at step 0, every --eval-every steps and at the end, on separate envs without the
  normalisers: the deterministic mean action clipped to the action bounds, observations normalised with
  the training statistics frozen (the sub-envs' statistics merged by Chan's formula, which for --num-envs 1
  are sub-env 0's own), raw (unscaled) episode returns. Evaluation draws from no global RNG, so it does not
  change training.
- Logging: train.csv and TensorBoard `losses/` hold means over all minibatches of an update (CleanRL logs
  the last minibatch's values and the mean clipfrac); steps/s leaves out the step-0 evaluation.
- Checkpoints (CleanRL saves only the final weights): networks, optimisers, RNG states and every sub-env's
  wrapper state (observation and return statistics, the accumulator G). A resume resets the envs, since
  simulator states are not saved: episodes in progress are cut and the reset observations enter the
  statistics, as any reset's do.
- Input checks: a configuration whose minibatches would hold fewer than 2 samples is refused (CleanRL
  would normalise a single advantage into NaN); `--device` replaces CleanRL's `--cuda`.

PPO losses on a minibatch (ratio rho = pi(a|s) / pi_old(a|s), A normalised per minibatch):

    L_pi = mean(max(-A rho, -A clip(rho, 1 - eps, 1 + eps)))
    L_V  = 0.5 mean(max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2))     (--clip-vloss)
    L    = L_pi - c_ent H[pi] + c_V L_V
    delta_t = r_t + gamma (1 - done_t) V(s_{t+1}) - V(s_t)                                    (default, CleanRL)
    delta_t = r_t + gamma (1 - term_t) V'_{t+1} - V(s_t),  V'_{t+1} = V(final_obs_t) if trunc_t else V(s_{t+1})
                                                                                       (--bootstrap-truncation)
    A_t = delta_t + gamma lambda (1 - done_t) A_{t+1},    R_t = A_t + V(s_t)

(s_{t+1} is the observation `step` returned, the next episode's first one where step t ended an episode;
r_t is the scaled reward.)

`--mb-rep` adds an encoder z = phi(s) (Linear-LayerNorm-ELU, twice, as MR.Q's state encoder) read by the
actor and critic heads, an action embedding z_a = ELU(W a) and a latent model g(z, z_a) -> (z', r, d).
On windows of H consecutive rollout steps (s_0, a_0..a_{H-1}, r, term, done, s'_1..s'_H) it unrolls the
model on its own predictions, against an EMA target encoder phi_bar, masking steps after an episode end:

    z_0 = phi(s_0);  (z_{i+1}, r_i^, d_i^) = g(z_i, a_i);  m_0 = 1, m_{i+1} = m_i (1 - done_i)
    L_rep = sum_i mean_B m_i [ 1.0 |z_{i+1} - phi_bar(s'_{i+1})|^2 / dim(z) + 0.1 (r_i^ - r_i)^2 + 0.1 (d_i^ - term_i)^2 ]

(weights 1 / 0.1 / 0.1 as MR.Q; r is the scaled reward PPO trains on, predicted by regression rather than
MR.Q's two-hot classification because scaled rewards are clipped to +-10 and near unit variance).
`--rep-optimizer separate` (default) trains phi and g with their own Adam on L_rep only and gives the heads
z.detach(), as MR.Q does (value and policy never shape its encoder). It is the default because summing the
losses under PPO's global norm clip (0.5) lets the representation gradient decide how far the policy moves.
`--rep-optimizer joint` adds `--rep-coef * L_rep` to the PPO loss under one optimiser and lets the PPO
gradient reach phi as well. One representation update per PPO minibatch, on as many windows as the
minibatch has samples, drawn from the current rollout; phi_bar <- lerp(phi_bar, phi, --rep-tau) after each.
The environment pipeline, the PPO update and the evaluation are the same in both modes; the
representation's successor targets s'_i are the wrapper-normalised final observations at episode ends.

Model sizes (`--model-size`; the actor and critic trunks are identical in both modes: `layers` Tanh layers
of width `hidden` each; `latent` is the width of z, of the encoder and of the latent model, whose action
embedding has latent/2 units). Parameters (HalfCheetah-v4: obs 17, action 6; Humanoid-v4: obs 376, action 17),
printed at start:

| size   | hidden | layers | latent | HalfCheetah plain | HalfCheetah --mb-rep (encoder + model) | Humanoid plain | Humanoid --mb-rep |
|--------|--------|--------|--------|-------------------|----------------------------------------|----------------|-------------------|
| small  | 64     | 2      | 64     | 11.1k             | 37.8k (20.7k)                          | 57.8k          | 61.9k             |
| medium | 128    | 2      | 128    | 38.5k             | 145.2k (78.3k)                         | 131.9k         | 193.3k            |
| large  | 256    | 2      | 256    | 142.6k            | 569.0k (304.0k)                        | 329.3k         | 665.1k            |
| xlarge | 512    | 2      | 512    | 547.3k            | 2.25M (1.20M)                          | 920.6k         | 2.44M             |

Doubling the width roughly quadruples the hidden layers' parameters (3.5-4x per step on HalfCheetah); on
Humanoid the input layer dominates the small sizes, so plain PPO grows 2.3-2.8x per step there. Under --mb-rep
the heads read the latent instead of the state, so their first layer has latent instead of obs inputs.

Default hyperparameters (source: CleanRL `ppo_continuous_action.py` unless marked):

| flag | default | | flag | default |
|---|---|---|---|---|
| --num-envs | 1 | | --clip-coef | 0.2 |
| --num-steps | 2048 | | --clip-vloss | True |
| --learning-rate | 3e-4 (Adam, eps 1e-5) | | --ent-coef | 0.0 |
| --anneal-lr | True (linear to 0) | | --vf-coef | 0.5 |
| --gamma | 0.99 | | --max-grad-norm | 0.5 |
| --gae-lambda | 0.95 | | --target-kl | None |
| --num-minibatches | 32 | | --total-timesteps | 1,000,000 |
| --update-epochs | 10 | | --rep-horizon | 5 (MR.Q enc_horizon) |
| --norm-adv | True | | --rep-lr / --rep-tau | 3e-4 (this project) / 0.01 (ScaleMRL EMA) |
| --eval-every | 50,000 (this project) | | --eval-episodes | 10 (MR.Q) |
| --bootstrap-truncation | False (= CleanRL) | | | |

Outputs (run dir): config.json, eval.csv (`step,wallclock_s,task,suite,episode_return,score,success`; task =
env id; score = MMBench score for the two gym envs whose protocol MMBench keeps exactly, HalfCheetah-v4 ->
clip(R,0,15000)/15000 and Reacher-v4 -> 1 + clip(R,-50,0)/50, suite "mujoco"; otherwise suite "gym" and score
empty), train.csv, TensorBoard, checkpoints/{latest,step_N}.pt (networks, optimisers, every sub-env's
normalisation state, counters, RNG states; a resume needs the same --num-envs and resets the envs). The last
line printed is `final: step=<N> avg_score=<X.XXX>` where avg_score is the MMBench score when the env has one
and the mean evaluation return otherwise.

Usage: python ppo_mbrep.py --env-id Humanoid-v4 --model-size large --mb-rep
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import importlib.metadata
import io
import json
import math
import os
import random
import subprocess
import sys
import time
import typing
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from gymnasium.wrappers.utils import update_mean_var_count_from_moments
from torch.distributions.normal import Normal
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

warnings.filterwarnings("ignore", message=".*is out of date.*")


@dataclass
class Args:
    """PPO (CleanRL's continuous-action PPO) with or without a model-based representation (--mb-rep).
    The last line printed is `final: step=<N> avg_score=<X.XXX>`: the MMBench score of the last evaluation
    for HalfCheetah-v4 and Reacher-v4, the mean evaluation return for every other env."""

    exp_name: str = "ppo_mbrep"
    """name of the experiment (used in the default run dir)"""
    env_id: str = "HalfCheetah-v4"
    """gymnasium continuous-action env id (HalfCheetah-v4 and Humanoid-v4 are the paper's; -v5 accepted)"""
    model_size: Literal["small", "medium", "large", "xlarge"] = "small"
    """network widths (table in the module docstring); small is CleanRL's 64x64"""
    mb_rep: bool = False
    """actor and critic read a representation trained with model-based objectives (--no-mb-rep: plain PPO)"""
    seed: int = 1
    """seeds python, numpy, torch and the envs"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """`auto` = CUDA when available"""
    total_timesteps: int = 1_000_000
    """environment steps over all envs (rounded down to whole rollouts)"""
    num_envs: int = 1
    """parallel environments in the vector env"""
    num_steps: int = 2048
    """steps per environment per rollout"""
    learning_rate: float = 3e-4
    """Adam learning rate of the PPO optimiser"""
    anneal_lr: bool = True
    """anneal every learning rate linearly to 0 over the run"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """lambda of GAE"""
    num_minibatches: int = 32
    """minibatches per epoch"""
    update_epochs: int = 10
    """epochs over each rollout"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    clip_coef: float = 0.2
    """surrogate (and value) clipping coefficient"""
    clip_vloss: bool = True
    """use the clipped value loss"""
    ent_coef: float = 0.0
    """entropy bonus coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """global gradient-norm clip (for each optimiser)"""
    target_kl: float | None = None
    """stop the epochs of an update early when the approximate KL exceeds this"""
    bootstrap_truncation: bool = False
    """bootstrap a truncated step from V(final observation) (off = CleanRL: a truncation ends the return)"""
    rep_optimizer: Literal["separate", "joint"] = "separate"
    """--mb-rep: `separate` trains the encoder on L_rep alone with its own Adam (heads read z.detach());
    `joint` adds rep_coef * L_rep to the PPO loss under one optimiser"""
    rep_coef: float = 1.0
    """--mb-rep, joint: weight of the representation loss in the PPO loss"""
    rep_lr: float = 3e-4
    """--mb-rep, separate: Adam learning rate of the encoder and latent model"""
    rep_horizon: int = 5
    """--mb-rep: steps the latent model is unrolled on its own predictions"""
    rep_tau: float = 0.01
    """--mb-rep: EMA rate of the target encoder, per representation update"""
    eval_every: int = 50_000
    """env steps between evaluations, checked after each rollout (0 = only at the start and end)"""
    eval_episodes: int = 10
    """deterministic (mean-action) evaluation episodes, run in parallel"""
    save_every: int = 100_000
    """env steps between checkpoints, checked after each rollout (the last one is always written)"""
    run_dir: str | None = None
    """default runs/{exp_name}__{env_id}__{seed}__{unix time}; a resume defaults to the checkpoint's"""
    checkpoint: str | None = None
    """resume from this checkpoint (same env, size and mode)"""
    eval_only: bool = False
    """with --checkpoint: evaluate and exit"""
    track: bool = False
    """log to Weights & Biases (needs `pip install wandb`)"""
    wandb_project: str = "ppo_mbrep"
    """Weights & Biases project"""


def tyro_cli(argv: list[str] | None = None, **kwargs) -> Args:
    """tyro.cli with its boxed error message (unknown flag, unparsable value) squeezed into one line."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            args = tyro.cli(Args, args=argv, **kwargs)
        sys.stderr.write(captured.getvalue())  # a successful parse keeps its warnings
        return args
    except SystemExit as e:
        if not e.code:  # --help
            sys.stderr.write(captured.getvalue())
            raise
        # the box's first section is the message; later sections are help text
        body = [line.strip().strip("│").strip() for line in captured.getvalue().splitlines()[1:]]
        body = [line for line in body if set(line) != {"-"}]  # tyro's dashed rules separate, they say nothing
        end = next((i for i, line in enumerate(body) if set(line) <= set("─╰╯ ")), len(body))
        print(f"error: {' '.join(dict.fromkeys(body[:end]))} (see --help)", file=sys.stderr)
        sys.exit(2)


def parse_args() -> Args:
    """tyro, with a one-line error for a bad choice (tyro's own message is a multi-line box)."""
    pre = argparse.ArgumentParser(add_help=False)
    choices = {
        f"--{name.replace('_', '-')}": [str(c) for c in typing.get_args(hint)]
        for name, hint in typing.get_type_hints(Args).items()
        if typing.get_origin(hint) is Literal
    }
    for flag in choices:
        pre.add_argument(flag)
    known, _ = pre.parse_known_args()
    for flag, valid in choices.items():
        value = getattr(known, flag[2:].replace("-", "_"))
        if value is not None and value not in valid:
            print(f"error: invalid {flag} '{value}'; valid: {', '.join(valid)}", file=sys.stderr)
            sys.exit(2)
    return tyro_cli()


MODEL_SIZES = {
    "small": {"hidden": 64, "layers": 2, "latent": 64},
    "medium": {"hidden": 128, "layers": 2, "latent": 128},
    "large": {"hidden": 256, "layers": 2, "latent": 256},
    "xlarge": {"hidden": 512, "layers": 2, "latent": 512},
}

# Envs whose gymnasium protocol MMBench keeps exactly (action repeat 1, gym's episode length):
# env id -> (MMBench task, return range mapped linearly onto a [0, 1] score).
MMBENCH_SCORES = {
    "HalfCheetah-v4": ("mujoco-halfcheetah", 0.0, 15000.0),
    "Reacher-v4": ("mujoco-reacher", -50.0, 0.0),
}

REP_LOSS_WEIGHTS = {"dynamics": 1.0, "reward": 0.1, "done": 0.1}  # MR.Q's dyn/reward/done weights

EXAMPLE_ENV_IDS = (
    "HalfCheetah-v4, Humanoid-v4, Hopper-v4, Walker2d-v4, Ant-v4, InvertedPendulum-v4, Reacher-v4"
)


class UsageError(ValueError):
    """Bad user input: reported as one line on stderr, exit status 2."""


def mmbench_score(env_id: str, returns: np.ndarray) -> np.ndarray | None:
    if env_id not in MMBENCH_SCORES:
        return None
    _, low, high = MMBENCH_SCORES[env_id]
    return (np.clip(returns, low, high) - low) / (high - low)


def layer_init(layer: nn.Linear, std: float = math.sqrt(2), bias: float = 0.0) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


def tanh_mlp(in_dim: int, hidden: int, layers: int, out_dim: int, out_std: float) -> nn.Sequential:
    dims = [in_dim] + [hidden] * layers
    modules: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:], strict=True):
        modules += [layer_init(nn.Linear(a, b)), nn.Tanh()]
    modules.append(layer_init(nn.Linear(dims[-1], out_dim), std=out_std))
    return nn.Sequential(*modules)


def normed_elu(in_dim: int, out_dim: int) -> list[nn.Module]:
    return [layer_init(nn.Linear(in_dim, out_dim)), nn.LayerNorm(out_dim), nn.ELU()]


class StateEncoder(nn.Module):
    """z = phi(s): two Linear-LayerNorm-ELU layers, as MR.Q's state encoder (its output is LN + ELU too)."""

    def __init__(self, obs_dim: int, latent: int):
        super().__init__()
        self.net = nn.Sequential(*normed_elu(obs_dim, latent), *normed_elu(latent, latent))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class LatentModel(nn.Module):
    """(z, a) -> (predicted next z, reward, termination): action embedding, then an LN-ELU MLP and one head."""

    def __init__(self, latent: int, action_dim: int):
        super().__init__()
        self.action_embedding = nn.Sequential(layer_init(nn.Linear(action_dim, latent // 2)), nn.ELU())
        self.net = nn.Sequential(
            *normed_elu(latent + latent // 2, latent),
            *normed_elu(latent, latent),
            layer_init(nn.Linear(latent, latent + 2)),
        )

    def forward(
        self, z: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out = self.net(torch.cat([z, self.action_embedding(action)], -1))
        return out[..., :-2], out[..., -2], out[..., -1]


class Agent(nn.Module):
    """Gaussian policy (state-independent log-std) and value function, optionally on top of z = phi(s)."""

    def __init__(self, obs_dim: int, action_dim: int, model_size: str, mb_rep: bool, detach_rep: bool):
        super().__init__()
        size = MODEL_SIZES[model_size]
        self.mb_rep, self.detach_rep = mb_rep, mb_rep and detach_rep
        head_in = size["latent"] if mb_rep else obs_dim
        if mb_rep:
            self.encoder = StateEncoder(obs_dim, size["latent"])
            self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False)
            self.model = LatentModel(size["latent"], action_dim)
        # critic before actor, as CleanRL builds them, so that a seed gives CleanRL's initial weights
        self.critic = tanh_mlp(head_in, size["hidden"], size["layers"], 1, out_std=1.0)
        self.actor_mean = tanh_mlp(head_in, size["hidden"], size["layers"], action_dim, out_std=0.01)
        self.actor_logstd = nn.Parameter(torch.zeros(1, action_dim))

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        if not self.mb_rep:
            return obs
        z = self.encoder(obs)
        return z.detach() if self.detach_rep else z

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(self.features(obs)).squeeze(-1)

    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor_mean(self.features(obs))

    def get_action_and_value(self, obs: torch.Tensor, action: torch.Tensor | None = None):
        z = self.features(obs)
        mean = self.actor_mean(z)
        dist = Normal(mean, self.actor_logstd.expand_as(mean).exp())
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.critic(z).squeeze(-1)

    def rep_modules(self) -> list[nn.Module]:
        return [self.encoder, self.model] if self.mb_rep else []

    def parameter_counts(self) -> dict[str, int]:
        def count(*modules) -> int:
            return sum(p.numel() for m in modules for p in m.parameters())

        counts = {"actor": count(self.actor_mean) + self.actor_logstd.numel(), "critic": count(self.critic)}
        if self.mb_rep:
            counts |= {"encoder": count(self.encoder), "latent_model": count(self.model)}
        return counts | {"total": sum(counts.values())}


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    last_value: torch.Tensor,
    terminations: torch.Tensor,
    truncations: torch.Tensor,
    gamma: float,
    gae_lambda: float,
    final_values: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns for (T, N) rollouts. Step t goes from obs[t] to obs[t+1], which is a reset
    observation if step t ended the episode; last_value (N,) is V of the observation after the rollout.
    final_values None (CleanRL): a truncation ends the return as a termination does. final_values (T, N) =
    V(final_obs), read only where truncated: a truncated step is bootstrapped from it (--bootstrap-truncation).
    Returns (advantages, returns)."""
    dones = torch.maximum(terminations, truncations)
    next_values = torch.cat([values[1:], last_value[None]], 0)
    if final_values is None:
        next_values = next_values * (1.0 - dones)
    else:
        next_values = torch.where(truncations.bool(), final_values, next_values) * (1.0 - terminations)
    deltas = rewards + gamma * next_values - values
    not_done = 1.0 - dones
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(last_value)
    for t in reversed(range(rewards.shape[0])):
        running = deltas[t] + gamma * gae_lambda * not_done[t] * running
        advantages[t] = running
    return advantages, advantages + values


def ppo_losses(
    new_logprob: torch.Tensor,
    old_logprob: torch.Tensor,
    advantages: torch.Tensor,
    new_value: torch.Tensor,
    old_value: torch.Tensor,
    returns: torch.Tensor,
    clip_coef: float,
    clip_vloss: bool,
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """Clipped surrogate and (optionally clipped) value loss; advantages come normalised or not as wanted."""
    logratio = new_logprob - old_logprob
    ratio = logratio.exp()
    pg_loss = torch.max(-advantages * ratio, -advantages * ratio.clamp(1 - clip_coef, 1 + clip_coef)).mean()
    v_loss = (new_value - returns) ** 2
    if clip_vloss:
        v_clipped = old_value + (new_value - old_value).clamp(-clip_coef, clip_coef)
        v_loss = torch.max(v_loss, (v_clipped - returns) ** 2)
    with torch.no_grad():  # http://joschu.net/blog/kl-approx.html
        stats = {
            "old_approx_kl": (-logratio).mean(),
            "approx_kl": ((ratio - 1) - logratio).mean(),
            "clipfrac": ((ratio - 1.0).abs() > clip_coef).float().mean(),
        }
    return pg_loss, 0.5 * v_loss.mean(), stats


def sample_windows(rollout: dict[str, torch.Tensor], batch: int, horizon: int) -> dict[str, torch.Tensor]:
    """`batch` windows of `horizon` consecutive steps of one sub-env: obs (B, D), the rest (B, H, ...)."""
    num_steps, num_envs = rollout["rewards"].shape
    device = rollout["rewards"].device
    start = torch.randint(0, num_steps - horizon + 1, (batch,), device=device)
    env = torch.randint(0, num_envs, (batch, 1), device=device)
    steps = start[:, None] + torch.arange(horizon, device=device)
    window = {k: rollout[k][steps, env] for k in ("actions", "rewards", "terminations", "dones", "next_obs")}
    return window | {"obs": rollout["obs"][start, env[:, 0]]}


def representation_loss(agent: Agent, window: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
    """MR.Q's encoder loss: the latent model unrolled on its own predictions over the window, against the
    EMA target encoder; steps after the end of an episode are masked out."""
    with torch.no_grad():
        targets = agent.target_encoder(window["next_obs"])
    z = agent.encoder(window["obs"])
    mask = torch.ones_like(window["rewards"][:, 0])
    losses = {"dynamics": 0.0, "reward": 0.0, "done": 0.0}
    for i in range(window["rewards"].shape[1]):
        z, reward, done = agent.model(z, window["actions"][:, i])
        losses["dynamics"] += (mask * F.mse_loss(z, targets[:, i], reduction="none").mean(-1)).mean()
        losses["reward"] += (mask * (reward - window["rewards"][:, i]) ** 2).mean()
        losses["done"] += (mask * (done - window["terminations"][:, i]) ** 2).mean()
        mask = mask * (1.0 - window["dones"][:, i])
    total = sum(REP_LOSS_WEIGHTS[k] * v for k, v in losses.items())
    return total, {f"rep_{k}_loss": v.detach() for k, v in losses.items()} | {"rep_loss": total.detach()}


def make_optimizers(agent: Agent, args: Args) -> dict[str, torch.optim.Optimizer]:
    """`ppo` over the heads (and, joint, the encoder and model); `rep` over encoder + model when separate."""
    rep_params = [p for m in agent.rep_modules() for p in m.parameters()]
    rep_ids = {id(p) for p in rep_params}
    head_params = [p for p in agent.parameters() if p.requires_grad and id(p) not in rep_ids]
    if agent.mb_rep and args.rep_optimizer == "separate":
        return {
            "ppo": torch.optim.Adam(head_params, lr=args.learning_rate, eps=1e-5),
            "rep": torch.optim.Adam(rep_params, lr=args.rep_lr, eps=1e-5),
        }
    return {"ppo": torch.optim.Adam(head_params + rep_params, lr=args.learning_rate, eps=1e-5)}


def update(agent: Agent, optimizers: dict, rollout: dict[str, torch.Tensor], args: Args) -> dict:
    """CleanRL's PPO epochs over one rollout, plus one representation step per minibatch under --mb-rep.
    Returns per-update means of the metrics as tensors (no host sync unless --target-kl asks for one)."""
    flat = {k: v.flatten(0, 1) for k, v in rollout.items()}
    batch_size = flat["rewards"].shape[0]
    minibatch = batch_size // args.num_minibatches
    joint = args.rep_optimizer == "joint"
    metrics: dict[str, list[torch.Tensor]] = {}
    order = np.arange(batch_size)
    for _ in range(args.update_epochs):
        np.random.shuffle(order)  # numpy's global RNG, reshuffling the same array each epoch, as CleanRL
        order_on_device = torch.as_tensor(order, device=flat["rewards"].device)
        for start in range(0, batch_size, minibatch):  # a remainder forms a last, smaller minibatch
            idx = order_on_device[start : start + minibatch]
            _, logprob, entropy, value = agent.get_action_and_value(flat["obs"][idx], flat["actions"][idx])
            adv = flat["advantages"][idx]
            if args.norm_adv:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            pg_loss, v_loss, stats = ppo_losses(
                logprob, flat["logprobs"][idx], adv, value, flat["values"][idx], flat["returns"][idx],
                args.clip_coef, args.clip_vloss,
            )  # fmt: skip
            entropy = entropy.mean()
            loss = pg_loss - args.ent_coef * entropy + args.vf_coef * v_loss
            stats |= {
                "policy_loss": pg_loss.detach(),
                "value_loss": v_loss.detach(),
                "entropy": entropy.detach(),
            }
            if agent.mb_rep:
                rep_loss, rep_stats = representation_loss(
                    agent, sample_windows(rollout, idx.shape[0], args.rep_horizon)
                )
                stats |= rep_stats
                if joint:
                    loss = loss + args.rep_coef * rep_loss
            for name, optimizer in optimizers.items():
                optimizer.zero_grad(set_to_none=True)
                (loss if name == "ppo" else rep_loss).backward()
                params = [p for group in optimizer.param_groups for p in group["params"]]
                nn.utils.clip_grad_norm_(params, args.max_grad_norm)
                optimizer.step()
            if agent.mb_rep:
                online, target = list(agent.encoder.parameters()), list(agent.target_encoder.parameters())
                torch._foreach_lerp_(target, online, args.rep_tau)
            for k, v in stats.items():
                metrics.setdefault(k, []).append(v)
        if args.target_kl is not None and stats["approx_kl"].item() > args.target_kl:
            break
    return {k: torch.stack(v).mean() for k, v in metrics.items()}


OBS_CLIP = REWARD_CLIP = 10.0  # CleanRL's clip of normalised observations and scaled rewards
NORM_EPS = 1e-8  # gymnasium's epsilon under the square root of both normalisers


def make_env(env_id: str, gamma: float) -> typing.Callable[[], gym.Env]:
    """One training sub-env with CleanRL's wrapper stack (gymnasium's single-env wrappers, innermost first),
    so each sub-env keeps its own observation and return statistics."""

    def thunk() -> gym.Env:
        env = gym.wrappers.FlattenObservation(gym.make(env_id))
        env = gym.wrappers.RecordEpisodeStatistics(env)  # inside the scaling: logs raw episode returns
        env = gym.wrappers.ClipAction(env)
        env = gym.wrappers.NormalizeObservation(env, epsilon=NORM_EPS)
        # gymnasium 1.x wants the output space; clipping leaves NormalizeObservation's space as it is
        env = gym.wrappers.TransformObservation(
            env, lambda obs: np.clip(obs, -OBS_CLIP, OBS_CLIP), env.observation_space
        )
        env = gym.wrappers.NormalizeReward(env, gamma=gamma, epsilon=NORM_EPS)
        return gym.wrappers.TransformReward(env, lambda reward: np.clip(reward, -REWARD_CLIP, REWARD_CLIP))

    return thunk


def make_train_envs(env_id: str, num_envs: int, gamma: float) -> gym.vector.SyncVectorEnv:
    return gym.vector.SyncVectorEnv(
        [make_env(env_id, gamma) for _ in range(num_envs)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )


def make_eval_envs(env_id: str, num_envs: int) -> gym.vector.SyncVectorEnv:
    """Envs without the normalisers: evaluation normalises with frozen training statistics, sums raw rewards."""
    return gym.vector.SyncVectorEnv(
        [lambda: gym.wrappers.FlattenObservation(gym.make(env_id)) for _ in range(num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )


def normaliser_states(envs: gym.vector.SyncVectorEnv) -> list[dict]:
    """Each sub-env's wrapper state: observation and return statistics and the reward accumulator G."""

    def moments(rms) -> dict:
        return {"mean": np.copy(rms.mean), "var": np.copy(rms.var), "count": rms.count}

    return [
        {
            "obs": moments(env.get_wrapper_attr("obs_rms")),
            "return": moments(env.get_wrapper_attr("return_rms")),
            "accumulator": np.copy(env.get_wrapper_attr("discounted_reward")),
        }
        for env in envs.envs
    ]


def restore_normalisers(envs: gym.vector.SyncVectorEnv, states: list[dict]) -> None:
    if len(states) != len(envs.envs):
        raise UsageError(
            f"checkpoint holds normalisation statistics for {len(states)} sub-envs, this run has "
            f"{len(envs.envs)}; pass --num-envs {len(states)}"
        )
    for env, state in zip(envs.envs, states, strict=True):
        for attr, key in (("obs_rms", "obs"), ("return_rms", "return")):
            rms, saved = env.get_wrapper_attr(attr), state[key]
            rms.mean, rms.var, rms.count = np.copy(saved["mean"]), np.copy(saved["var"]), saved["count"]
        env.set_wrapper_attr("discounted_reward", np.copy(state["accumulator"]))


def frozen_obs_statistics(envs: gym.vector.SyncVectorEnv) -> tuple[np.ndarray, np.ndarray]:
    """(mean, var) of the sub-envs' observation statistics combined with Chan et al.'s formula (for one
    sub-env: its own), for evaluation."""
    first, *others = [env.get_wrapper_attr("obs_rms") for env in envs.envs]
    mean, var, count = first.mean, first.var, first.count
    for rms in others:
        mean, var, count = update_mean_var_count_from_moments(mean, var, count, rms.mean, rms.var, rms.count)
    return np.copy(mean), np.copy(var)


def normalize_frozen(obs: np.ndarray, mean: np.ndarray, var: np.ndarray) -> np.ndarray:
    """NormalizeObservation's and the clip's arithmetic, without updating the statistics."""
    return np.clip(np.float32((obs - mean) / np.sqrt(var + NORM_EPS)), -OBS_CLIP, OBS_CLIP)


def check_env_id(env_id: str) -> None:
    try:
        gym.spec(env_id)
    except gym.error.Error:
        raise UsageError(
            f"unknown env id '{env_id}'; valid continuous MuJoCo ids include: {EXAMPLE_ENV_IDS}"
        ) from None
    try:
        probe = gym.make(env_id)
    except gym.error.Error as e:  # e.g. a missing optional dependency (box2d, ...)
        raise UsageError(f"cannot make env '{env_id}': {e}") from None
    space = probe.action_space
    probe.close()
    if not isinstance(space, gym.spaces.Box):
        raise UsageError(
            f"env '{env_id}' has a {type(space).__name__} action space; PPO here needs a continuous Box action space (e.g. {EXAMPLE_ENV_IDS})"
        )


@torch.no_grad()
def evaluate(
    agent: Agent, obs_stats: tuple[np.ndarray, np.ndarray], env_id: str, episodes: int, seed: int, device
) -> np.ndarray:
    """Raw returns of `episodes` deterministic (mean-action) episodes, one per parallel env, with the
    observations normalised by the frozen training statistics obs_stats = (mean, var)."""
    vec = make_eval_envs(env_id, episodes)
    low, high = vec.single_action_space.low, vec.single_action_space.high
    obs, _ = vec.reset(seed=seed)
    returns, finished = np.zeros(episodes), np.zeros(episodes, bool)
    while not finished.all():
        action = agent.mean_action(torch.as_tensor(normalize_frozen(obs, *obs_stats), device=device))
        obs, reward, term, trunc, _ = vec.step(np.clip(action.cpu().numpy(), low, high))
        returns += reward * ~finished
        finished |= term | trunc
    vec.close()
    return returns


class CsvLog:
    """Appends rows to a CSV (header written once), flushing after each row so a killed run keeps them."""

    def __init__(self, path: Path, fields: list[str]):
        new = not path.exists() or path.stat().st_size == 0
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=fields)
        if new:
            self.writer.writeheader()

    def write(self, row: dict) -> None:
        self.writer.writerow(row)
        self.file.flush()


def save_checkpoint(path: Path, agent: Agent, optimizers: dict, normalisers: list[dict], meta: dict) -> None:
    state = {
        **meta,
        "agent": agent.state_dict(),
        "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
        "normalisers": normalisers,
        "rng": {
            "python": random.getstate(),
            "numpy": np.random.get_state(),
            "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        },
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str, agent: Agent, optimizers: dict, envs, identity: dict) -> dict:
    """Restores networks, optimisers and the sub-envs' normalisation state in place; returns the checkpoint."""
    if not Path(path).is_file():
        raise UsageError(f"checkpoint '{path}' does not exist")
    state = torch.load(path, map_location="cpu", weights_only=False)
    theirs = state.get("identity", {})
    if theirs != identity:
        raise UsageError(
            f"checkpoint was made for {theirs}, this run is {identity}; pass matching --env-id/--model-size/--mb-rep/--rep-optimizer"
        )
    if "normalisers" not in state:
        raise UsageError(
            f"checkpoint '{path}' has no per-sub-env normalisation state (made by an older ppo_mbrep.py); "
            "start a fresh run"
        )
    restore_normalisers(envs, state["normalisers"])
    agent.load_state_dict(state["agent"])
    for k, o in optimizers.items():
        o.load_state_dict(state["optimizers"][k])
    return state


def restore_rng(rng: dict) -> None:
    random.setstate(rng["python"])
    np.random.set_state(rng["numpy"])
    torch.set_rng_state(rng["torch"])
    if rng["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])


def validate(args: Args) -> None:
    positive = (
        "total_timesteps",
        "num_envs",
        "num_steps",
        "num_minibatches",
        "update_epochs",
        "eval_episodes",
        "rep_horizon",
    )
    for name in positive:
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("eval_every", "save_every"):
        if getattr(args, name) < 0:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    batch_size = args.num_envs * args.num_steps
    if args.total_timesteps < batch_size:
        raise UsageError(
            f"--total-timesteps {args.total_timesteps} is less than one rollout (num_envs * num_steps = {batch_size})"
        )
    minibatch = batch_size // args.num_minibatches
    if minibatch < 2 or batch_size % minibatch == 1:  # one sample would normalise its advantage into NaN
        raise UsageError(
            f"--num-minibatches {args.num_minibatches} leaves a minibatch of fewer than 2 samples in a "
            f"{batch_size}-step rollout (minibatches of {batch_size} // {args.num_minibatches}, the remainder last)"
        )
    if args.mb_rep and args.rep_horizon > args.num_steps:
        raise UsageError(f"--rep-horizon {args.rep_horizon} exceeds --num-steps {args.num_steps}")
    if args.eval_only and args.checkpoint is None:
        raise UsageError("--eval-only needs --checkpoint")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: CUDA is not available; valid choices here: auto, cpu")
    check_env_id(args.env_id)


def crossed(step: int, advanced: int, every: int) -> bool:
    """Whether the last `advanced` steps up to `step` passed a multiple of `every` (0 = never)."""
    return every > 0 and step // every > (step - advanced) // every


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent
        )
        return out.stdout.strip() or None
    except OSError:
        return None


def run(args: Args) -> None:
    validate(args)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = True
    device = torch.device(
        "cuda" if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()) else "cpu"
    )

    batch_size = args.num_envs * args.num_steps
    num_iterations = args.total_timesteps // batch_size
    envs = make_train_envs(args.env_id, args.num_envs, args.gamma)
    obs_dim = int(np.prod(envs.single_observation_space.shape))
    action_dim = int(np.prod(envs.single_action_space.shape))
    agent = Agent(obs_dim, action_dim, args.model_size, args.mb_rep, args.rep_optimizer == "separate").to(
        device
    )
    optimizers = make_optimizers(agent, args)
    identity = {"env_id": args.env_id, "model_size": args.model_size, "mb_rep": args.mb_rep}
    identity |= {"rep_optimizer": args.rep_optimizer} if args.mb_rep else {}
    global_step, iteration, elapsed_before = 0, 0, 0.0
    if args.checkpoint is not None:
        state = load_checkpoint(args.checkpoint, agent, optimizers, envs, identity)
        global_step, iteration, elapsed_before = (
            state["global_step"],
            state["iteration"],
            state["wallclock_s"],
        )
        restore_rng(state["rng"])
    run_dir = Path(
        args.run_dir
        or (Path(args.checkpoint).resolve().parent.parent if args.checkpoint else None)
        or f"runs/{args.exp_name}__{args.env_id}__{args.seed}__{int(time.time())}"
    )
    run_dir.mkdir(parents=True, exist_ok=True)
    counts = agent.parameter_counts()
    print(
        f"{args.env_id} model_size={args.model_size} mb_rep={args.mb_rep} device={device} params: "
        + ", ".join(f"{k}={v:,}" for k, v in counts.items())
    )

    if args.track:
        try:
            import wandb
        except ImportError:
            raise UsageError("--track needs Weights & Biases: pip install wandb") from None
        wandb.init(project=args.wandb_project, config=asdict(args), name=run_dir.name, sync_tensorboard=True)
    writer = SummaryWriter(str(run_dir))
    config = asdict(args) | {
        "batch_size": batch_size,
        "minibatch_size": batch_size // args.num_minibatches,
        "num_iterations": num_iterations,
        "model": MODEL_SIZES[args.model_size],
        "parameter_counts": counts,
        "device": str(device),
        "git_commit": git_commit(),
        "versions": {"python": sys.version.split()[0], "torch": torch.__version__, "numpy": np.__version__,
                     "gymnasium": gym.__version__, "mujoco": importlib.metadata.version("mujoco")},
    }  # fmt: skip
    if not args.eval_only:
        (run_dir / "config.json").write_text(json.dumps(config, indent=2, default=str))
    eval_log = CsvLog(
        run_dir / "eval.csv", ["step", "wallclock_s", "task", "suite", "episode_return", "score", "success"]
    )
    suite = "mujoco" if args.env_id in MMBENCH_SCORES else "gym"
    start_time = time.time()

    def wallclock() -> float:
        return elapsed_before + time.time() - start_time

    def run_evaluation() -> float:
        obs_stats = frozen_obs_statistics(envs)
        returns = evaluate(agent, obs_stats, args.env_id, args.eval_episodes, args.seed + 10_000, device)
        scores = mmbench_score(args.env_id, returns)
        mean_return = float(returns.mean())
        score = None if scores is None else float(scores.mean())
        row = {"step": global_step, "wallclock_s": f"{wallclock():.1f}", "task": args.env_id, "suite": suite,
               "episode_return": f"{mean_return:.4f}", "score": "" if score is None else f"{score:.4f}", "success": ""}  # fmt: skip
        eval_log.write(row)
        avg_score = mean_return if score is None else score
        writer.add_scalar(f"eval/return/{args.env_id}", mean_return, global_step)
        if score is not None:
            writer.add_scalar(f"eval/score/{args.env_id}", score, global_step)
        writer.add_scalar("eval/avg_score", avg_score, global_step)
        return avg_score

    if args.eval_only:
        print(f"final: step={global_step} avg_score={run_evaluation():.3f}")
        return

    metric_names = ["policy_loss", "value_loss", "entropy", "approx_kl", "old_approx_kl", "clipfrac"]
    metric_names += (
        ["rep_loss", "rep_dynamics_loss", "rep_reward_loss", "rep_done_loss"] if args.mb_rep else []
    )
    train_log = CsvLog(
        run_dir / "train.csv",
        [
            "step",
            "wallclock_s",
            *metric_names,
            "explained_variance",
            "learning_rate",
            "sps",
            "avg_return",
            "avg_score",
        ],
    )

    shape = (args.num_steps, args.num_envs)
    rollout = {
        "obs": torch.zeros(shape + (obs_dim,), device=device),
        "next_obs": torch.zeros(shape + (obs_dim,), device=device),  # true successor (final obs at an episode end)
        "actions": torch.zeros(shape + (action_dim,), device=device),
        **{k: torch.zeros(shape, device=device) for k in ("logprobs", "rewards", "terminations", "truncations", "dones", "values", "final_values")},
    }  # fmt: skip
    reset_obs, _ = envs.reset(seed=args.seed + iteration)  # sub-env i gets seed + i, as CleanRL's reset
    next_obs = torch.as_tensor(reset_obs, device=device)  # already normalised by the wrappers
    # a fresh run evaluates at step 0; a resume of a finished run evaluates once so it still has a final line
    avg_score = run_evaluation() if global_step == 0 or iteration >= num_iterations else float("nan")
    # steps/s leaves out the step-0 evaluation but counts later ones, as CleanRL's SPS does
    start_step, sps_start = global_step, time.time()
    progress = tqdm(total=num_iterations * batch_size, initial=global_step, unit="step", mininterval=1.0)

    while iteration < num_iterations:
        iteration += 1
        frac = 1.0 - (iteration - 1.0) / num_iterations if args.anneal_lr else 1.0
        for name, optimizer in optimizers.items():
            optimizer.param_groups[0]["lr"] = frac * (args.rep_lr if name == "rep" else args.learning_rate)
        finished_returns: list[float] = []
        for step in range(args.num_steps):
            global_step += args.num_envs
            rollout["obs"][step] = next_obs
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
            rollout["actions"][step] = action  # unclipped, as sampled; ClipAction clips what the env gets
            rollout["logprobs"][step] = logprob
            rollout["values"][step] = value
            obs, reward, term, trunc, infos = envs.step(action.cpu().numpy())
            done = term | trunc
            next_obs = torch.as_tensor(obs, device=device)
            successor = next_obs
            # a finished episode's successor is its final observation (normalised by the wrappers too)
            if done.any():
                successor = next_obs.clone()
                final = np.stack(infos["final_obs"][done])
                successor[torch.as_tensor(done, device=device)] = torch.as_tensor(final, device=device)
                if args.bootstrap_truncation and trunc.any():  # other rows keep stale values, never read
                    with torch.no_grad():
                        rollout["final_values"][step] = torch.where(
                            torch.as_tensor(trunc, device=device), agent.value(successor), 0.0
                        )
                episodes = infos["final_info"]
                if "episode" in episodes:  # RecordEpisodeStatistics: raw return of each finished episode
                    finished_returns += episodes["episode"]["r"][episodes["_episode"]].tolist()
            rollout["next_obs"][step] = successor
            for key, x in (
                ("rewards", reward),
                ("terminations", term),
                ("truncations", trunc),
                ("dones", done),
            ):
                rollout[key][step] = torch.as_tensor(x, dtype=torch.float32, device=device)
        with torch.no_grad():
            advantages, returns = compute_gae(
                rollout["rewards"], rollout["values"], agent.value(next_obs), rollout["terminations"],
                rollout["truncations"], args.gamma, args.gae_lambda,
                rollout["final_values"] if args.bootstrap_truncation else None,
            )  # fmt: skip
        metrics = update(agent, optimizers, rollout | {"advantages": advantages, "returns": returns}, args)

        metrics = {k: float(v) for k, v in metrics.items()}
        var_returns = returns.var(correction=0)  # np.var, as CleanRL
        metrics["explained_variance"] = (
            float(1 - (returns - rollout["values"]).var(correction=0) / var_returns)
            if var_returns > 0
            else float("nan")
        )
        metrics["learning_rate"] = optimizers["ppo"].param_groups[0]["lr"]
        metrics["sps"] = (global_step - start_step) / (time.time() - sps_start)
        train_return = float(np.mean(finished_returns)) if finished_returns else float("nan")
        train_scores = mmbench_score(args.env_id, np.array(finished_returns))
        train_score = (
            float(train_scores.mean()) if train_scores is not None and finished_returns else train_return
        )
        for k, v in metrics.items():
            writer.add_scalar(("charts/" if k in ("learning_rate", "sps") else "losses/") + k, v, global_step)
        if finished_returns:
            writer.add_scalar("charts/episodic_return", train_return, global_step)
            writer.add_scalar("charts/avg_score", train_score, global_step)
        train_log.write(
            {
                "step": global_step,
                "wallclock_s": f"{wallclock():.1f}",
                **{k: f"{v:.6g}" for k, v in metrics.items()},
                "avg_return": f"{train_return:.6g}",
                "avg_score": f"{train_score:.6g}",
            }
        )

        last = iteration == num_iterations
        if last or crossed(global_step, batch_size, args.eval_every):
            avg_score = run_evaluation()
        if last or crossed(global_step, batch_size, args.save_every):
            meta = {
                "identity": identity,
                "global_step": global_step,
                "iteration": iteration,
                "wallclock_s": wallclock(),
                "args": asdict(args),
            }
            for name in (f"step_{global_step}.pt", "latest.pt"):
                save_checkpoint(
                    run_dir / "checkpoints" / name, agent, optimizers, normaliser_states(envs), meta
                )
        progress.update(batch_size)
        progress.set_postfix(sps=f"{metrics['sps']:.0f}", avg_score=f"{avg_score:.3f}")

    progress.close()
    envs.close()
    writer.close()
    print(f"final: step={global_step} avg_score={avg_score:.3f}")


def main() -> None:
    args = parse_args()
    try:
        run(args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
