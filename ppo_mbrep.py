"""PPO with and without a model-based representation, at four network sizes (single task, gymnasium MuJoCo).

The first experiment of Fujimoto et al. (2025, "Towards General-Purpose Model-Free Reinforcement Learning",
Figure 1): PPO against PPO whose actor and critic read z = phi(s) trained with MR.Q's predictive objectives.
Plain PPO (`--no-mb-rep`, the default) computes what CleanRL's `ppo_continuous_action.py` computes (Huang et
al., 2022, "The 37 Implementation Details of PPO"; vwxyzjn/cleanrl PR #516, its gymnasium-1.x port, SAME_STEP
autoreset): on CPU a seed and the same flags give weights bitwise equal to PR #516's on gymnasium 1.4 (checked
on Hopper-v4 with terminations, HalfCheetah-v4 with a truncation and a remainder minibatch). Shared with it:
each sub-env's own wrappers (observation normalisation, return-based reward scaling, both clipped to +-10;
`make_env` says what their statistics see), the sampled action stored unclipped, a truncation ending the
return as a termination does, GAE(lambda), one index array reshuffled each epoch by numpy's global RNG and
cut into minibatches of batch // num_minibatches (a remainder last), advantages normalised per minibatch
(unbiased std + 1e-8), the global grad-norm clip, Adam (eps 1e-5), the linear learning-rate anneal,
--target-kl on the last minibatch, separate Tanh MLPs with orthogonal init built critic first, the seeding.

PPO losses on a minibatch (ratio rho = pi(a|s) / pi_old(a|s), A normalised per minibatch):

    L_pi = mean(max(-A rho, -A clip(rho, 1 - eps, 1 + eps)))
    L_V  = 0.5 mean(max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2))   (--clip-vloss)
    L    = L_pi - c_ent H[pi] + c_V L_V
    delta_t = r_t + gamma (1 - done_t) V(s_{t+1}) - V(s_t)                            (default, CleanRL)
    delta_t = r_t + gamma (1 - term_t) V'_{t+1} - V(s_t)                              (--bootstrap-truncation)
    A_t = delta_t + gamma lambda (1 - done_t) A_{t+1},   R_t = A_t + V(s_t)

(s_{t+1} is the observation `step` returned: the next episode's first where step t ended one; V'_{t+1} is
V(final_obs_t) where step t was truncated and V(s_{t+1}) elsewhere; r_t is the scaled reward.)
`--mb-rep` puts MR.Q's state encoder z = phi(s) (Linear-LayerNorm-ELU, twice) under both heads and trains it
with an action embedding z_a = ELU(W a) and a latent model g(z, z_a) -> (z', r, d), unrolled on its own
predictions over windows of H rollout steps against an EMA target encoder phi_bar, masked after episode ends:

    z_0 = phi(s_0);  (z_{i+1}, r^_i, d^_i) = g(z_i, a_i);  m_0 = 1,  m_{i+1} = m_i (1 - done_i)
    L_rep = sum_i mean_B m_i [|z_{i+1} - phi_bar(s'_{i+1})|^2/dim z + 0.1 (r^_i - r_i)^2 + 0.1 (d^_i - t_i)^2]

(MR.Q's weights; t = termination; s'_i is the wrapper-normalised final observation at an episode end; the
scaled reward is regressed, not two-hot classified: it is clipped to +-10 and near unit variance.)
`--rep-optimizer separate` (default, as MR.Q) trains phi and g with their own Adam on L_rep alone and gives
the heads z.detach(): summed under PPO's global norm clip, the representation gradient would decide how far
the policy moves. `joint` adds --rep-coef * L_rep to the PPO loss under one optimiser. One representation
update per PPO minibatch, on as many windows of the rollout; phi_bar <- lerp(phi_bar, phi, --rep-tau) after.

Sizes (`--model-size`): actor and critic trunks of `layers` Tanh layers of width `hidden` in both modes; z,
the encoder and the latent model are `latent` wide (the action embedding latent/2). Parameters, printed at
start (HalfCheetah-v4: obs 17, action 6; Humanoid-v4: obs 376, action 17; under --mb-rep the heads read z):

| size   | hidden x layers | latent | HalfCheetah | --mb-rep (encoder + model) | Humanoid | --mb-rep |
|--------|-----------------|--------|-------------|----------------------------|----------|----------|
| small  | 64 x 2          | 64     | 11.1k       | 37.8k (20.7k)              | 57.8k    | 61.9k    |
| medium | 128 x 2         | 128    | 38.5k       | 145.2k (78.3k)             | 131.9k   | 193.3k   |
| large  | 256 x 2         | 256    | 142.6k      | 569.0k (304.0k)            | 329.3k   | 665.1k   |
| xlarge | 512 x 2         | 512    | 547.3k      | 2.25M (1.20M)              | 920.6k   | 2.44M    |

| flag (default: CleanRL's unless marked) | | flag | | flag | |
|---|---|---|---|---|---|
| --num-envs | 1 | --num-steps | 2048 | --total-timesteps | 1,000,000 |
| --learning-rate | 3e-4 | --anneal-lr | True (linear to 0) | --gamma / --gae-lambda | 0.99 / 0.95 |
| --num-minibatches | 32 | --update-epochs | 10 | --norm-adv | True |
| --clip-coef | 0.2 | --clip-vloss | True | --ent-coef / --vf-coef | 0.0 / 0.5 |
| --max-grad-norm | 0.5 | --target-kl | None | --bootstrap-truncation | False |
| --rep-horizon | 5 (MR.Q enc_horizon) | --rep-lr | 3e-4 (this project) | --rep-tau | 0.01 (ScaleMRL EMA) |
| --eval-every | 50,000 (this project) | --eval-episodes | 10 (MR.Q) | | |

Deliberate deviations from CleanRL's script:
- `--bootstrap-truncation` (off): a truncated step bootstraps from V(final_obs); GAE still stops at the reset.
- Evaluation (the training script has none): at step 0, every --eval-every steps and at the end, on envs
  without the normalisers: the mean action clipped to the bounds, observations normalised with the training
  statistics frozen (the sub-envs' merged by Chan's formula), raw returns; it draws from no global RNG.
- train.csv and TensorBoard `losses/` hold means over all minibatches of an update (CleanRL: the last one's,
  the mean clipfrac); steps/s leaves out the step-0 evaluation; checkpoints and resume (CleanRL saves only
  the final weights); a minibatch under 2 samples is refused (its advantage would normalise to NaN).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import difflib
import importlib.metadata
import importlib.util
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
from typing import Annotated, Literal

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
    learning_rate: Annotated[float, tyro.conf.arg(aliases=("--lr",))] = 3e-4
    """Adam learning rate of the PPO optimiser"""
    anneal_lr: bool = True
    """anneal every learning rate linearly to 0 over the run"""
    gamma: Annotated[float, tyro.conf.arg(aliases=("--discount",))] = 0.99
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
    wandb_project_name: Annotated[str, tyro.conf.arg(aliases=("--wandb-project",))] = "ppo_mbrep"
    """Weights & Biases project"""
    wandb_entity: str | None = None
    """Weights & Biases entity (team); None: your default"""
    torch_deterministic: bool = True
    """torch.backends.cudnn.deterministic, as CleanRL sets it"""


# --- sizes and tables ---------------------------------------------------------------------------------------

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


# --- networks -----------------------------------------------------------------------------------------------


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

    def forward(self, z: torch.Tensor, action: torch.Tensor):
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


# --- losses and the update ----------------------------------------------------------------------------------


def compute_gae(rollout: dict[str, torch.Tensor], last_value: torch.Tensor, args: Args):
    """(advantages, returns), each (T, N), of a rollout of T steps of N sub-envs. Step t goes from obs[t] to
    obs[t+1], which is a reset observation if step t ended the episode; last_value (N,) is V of the observation
    after the rollout. By default (CleanRL) a truncation ends the return as a termination does;
    --bootstrap-truncation bootstraps a truncated step from rollout["final_values"] = V(final_obs), read only
    where truncated."""
    rewards, values = rollout["rewards"], rollout["values"]
    terminations, truncations = rollout["terminations"], rollout["truncations"]
    dones = torch.maximum(terminations, truncations)
    next_values = torch.cat([values[1:], last_value[None]], 0)
    if args.bootstrap_truncation:
        next_values = torch.where(truncations.bool(), rollout["final_values"], next_values)
        next_values = next_values * (1.0 - terminations)
    else:
        next_values = next_values * (1.0 - dones)
    deltas = rewards + args.gamma * next_values - values
    not_done = 1.0 - dones
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(last_value)
    for t in reversed(range(rewards.shape[0])):
        running = deltas[t] + args.gamma * args.gae_lambda * not_done[t] * running
        advantages[t] = running
    return advantages, advantages + values


def ppo_losses(new_logprob, old_logprob, advantages, new_value, old_value, returns, args: Args):
    """(L_pi, L_V, stats) of a minibatch (tensors of shape (B,)): the clipped surrogate and the (--clip-vloss:
    clipped) value loss; the advantages come normalised or not as wanted."""
    clip_coef = args.clip_coef
    logratio = new_logprob - old_logprob
    ratio = logratio.exp()
    pg_loss = torch.max(-advantages * ratio, -advantages * ratio.clamp(1 - clip_coef, 1 + clip_coef)).mean()
    v_loss = (new_value - returns) ** 2
    if args.clip_vloss:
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
            mb = {k: v[order_on_device[start : start + minibatch]] for k, v in flat.items()}
            _, logprob, entropy, value = agent.get_action_and_value(mb["obs"], mb["actions"])
            adv = mb["advantages"]
            if args.norm_adv:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            pg_loss, v_loss, stats = ppo_losses(
                logprob, mb["logprobs"], adv, value, mb["values"], mb["returns"], args
            )
            entropy = entropy.mean()
            loss = pg_loss - args.ent_coef * entropy + args.vf_coef * v_loss
            losses = {"policy_loss": pg_loss, "value_loss": v_loss, "entropy": entropy}
            stats |= {k: v.detach() for k, v in losses.items()}
            if agent.mb_rep:
                rep_loss, rep_stats = representation_loss(
                    agent, sample_windows(rollout, len(mb["rewards"]), args.rep_horizon)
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


# --- environments: CleanRL's wrapper stack ------------------------------------------------------------------

OBS_CLIP = REWARD_CLIP = 10.0  # CleanRL's clip of normalised observations and scaled rewards
NORM_EPS = 1e-8  # gymnasium's epsilon under the square root of both normalisers


def make_env(env_id: str, gamma: float) -> typing.Callable[[], gym.Env]:
    """One training sub-env with CleanRL's wrapper stack (gymnasium's single-env wrappers, innermost first),
    so each sub-env keeps its own statistics. The observation statistics (Chan et al.'s parallel update from
    mean 0, variance 1, count 1e-4) see every observation before it is normalised: the first reset, each
    step's and, at an episode end, both the final and the next reset observation (SAME_STEP autoreset passes
    through the wrappers). The return statistics see G <- gamma (1 - term) G + r every step, and r' = r /
    sqrt(var_G + 1e-8); G is never reset, a terminal step leaves G = r (gymnasium 0.29.1 and 1.4 agree; gym's
    wrapper, used by CleanRL's first versions, and early gymnasium releases zeroed G at every episode end).
    gymnasium 1.4's vector wrappers would share one set of statistics and never see a final observation, so
    neither CleanRL nor this file uses them."""

    def thunk() -> gym.Env:
        env = gym.wrappers.FlattenObservation(gym.make(env_id))
        env = gym.wrappers.RecordEpisodeStatistics(env)  # inside the scaling: logs raw episode returns
        env = gym.wrappers.ClipAction(env)
        env = gym.wrappers.NormalizeObservation(env, epsilon=NORM_EPS)
        # gymnasium 1.x wants the output space (CleanRL's call omits it); the clip leaves the space as it is
        env = gym.wrappers.TransformObservation(
            env, lambda obs: np.clip(obs, -OBS_CLIP, OBS_CLIP), env.observation_space
        )
        env = gym.wrappers.NormalizeReward(env, gamma=gamma, epsilon=NORM_EPS)
        return gym.wrappers.TransformReward(env, lambda reward: np.clip(reward, -REWARD_CLIP, REWARD_CLIP))

    return thunk


def make_train_envs(env_id: str, num_envs: int, gamma: float) -> gym.vector.SyncVectorEnv:
    thunks = [make_env(env_id, gamma) for _ in range(num_envs)]
    return gym.vector.SyncVectorEnv(thunks, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


# --- evaluation ---------------------------------------------------------------------------------------------


def mmbench_score(env_id: str, returns: np.ndarray) -> np.ndarray | None:
    if env_id not in MMBENCH_SCORES:
        return None
    _, low, high = MMBENCH_SCORES[env_id]
    return (np.clip(returns, low, high) - low) / (high - low)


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


@torch.no_grad()
def evaluate(agent: Agent, obs_stats: tuple, env_id: str, episodes: int, seed: int, device) -> np.ndarray:
    """Raw returns of `episodes` deterministic (mean-action) episodes, one per parallel env without the
    normalisers, with the observations normalised by the frozen training statistics obs_stats = (mean, var)."""
    thunks = [lambda: gym.wrappers.FlattenObservation(gym.make(env_id)) for _ in range(episodes)]
    vec = gym.vector.SyncVectorEnv(thunks, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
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


# --- the training loop --------------------------------------------------------------------------------------


@dataclass
class Run:
    """What a run holds: built by `setup`, advanced by `main`'s loop."""

    args: Args
    device: torch.device
    envs: gym.vector.SyncVectorEnv
    agent: Agent
    optimizers: dict[str, torch.optim.Optimizer]
    identity: dict  # what a checkpoint must have been made for to be resumed by this run
    rollout: dict[str, torch.Tensor]  # (num_steps, num_envs, ...) each; the loop adds advantages and returns
    batch_size: int
    num_iterations: int
    global_step: int = 0
    iteration: int = 0
    elapsed_before: float = 0.0  # wallclock seconds of the runs this one resumes
    run_dir: Path = Path()
    writer: SummaryWriter | None = None
    eval_log: CsvLog | None = None
    train_log: CsvLog | None = None  # None under --eval-only
    start_time: float = 0.0
    sps_start: tuple[int, float] = (0, 0.0)  # (step, time) steps/s counts from
    progress: tqdm | None = None
    avg_score: float = float("nan")  # of the last evaluation

    def wallclock(self) -> float:
        return self.elapsed_before + time.time() - self.start_time


def setup(args: Args) -> Run:
    """Seeds as CleanRL, builds the envs, the agent, its optimisers and the rollout storage, resumes a
    checkpoint and opens the outputs. Bad input is refused here, in one line with exit 2."""
    validate(args)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    cuda = args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())
    device = torch.device("cuda" if cuda else "cpu")
    envs = make_train_envs(args.env_id, args.num_envs, args.gamma)
    obs_dim = int(np.prod(envs.single_observation_space.shape))
    action_dim = int(np.prod(envs.single_action_space.shape))
    agent = Agent(obs_dim, action_dim, args.model_size, args.mb_rep, args.rep_optimizer == "separate")
    agent = agent.to(device)
    identity = {"env_id": args.env_id, "model_size": args.model_size, "mb_rep": args.mb_rep}
    identity |= {"rep_optimizer": args.rep_optimizer} if args.mb_rep else {}
    shape = (args.num_steps, args.num_envs)
    rollout = {
        "obs": torch.zeros(shape + (obs_dim,), device=device),
        "next_obs": torch.zeros(shape + (obs_dim,), device=device),  # true successor: final obs at an end
        "actions": torch.zeros(shape + (action_dim,), device=device),
    }
    for key in ("logprobs", "rewards", "terminations", "truncations", "dones", "values", "final_values"):
        rollout[key] = torch.zeros(shape, device=device)
    batch_size = args.num_envs * args.num_steps
    optimizers = make_optimizers(agent, args)
    num_iterations = args.total_timesteps // batch_size
    run = Run(args, device, envs, agent, optimizers, identity, rollout, batch_size, num_iterations)
    if args.checkpoint is not None:
        resume(run)
    open_outputs(run)
    return run


def collect_rollout(run: Run, next_obs: torch.Tensor) -> tuple[torch.Tensor, list[float]]:
    """num_steps steps of every sub-env into run.rollout; returns the observation after the last one and the
    raw returns of the episodes that ended."""
    args, rollout, device = run.args, run.rollout, run.device
    finished_returns: list[float] = []
    for step in range(args.num_steps):
        run.global_step += args.num_envs
        rollout["obs"][step] = next_obs
        with torch.no_grad():
            action, logprob, _, value = run.agent.get_action_and_value(next_obs)
        rollout["actions"][step] = action  # unclipped, as sampled; ClipAction clips what the env gets
        rollout["logprobs"][step] = logprob
        rollout["values"][step] = value
        obs, reward, term, trunc, infos = run.envs.step(action.cpu().numpy())
        done = term | trunc
        next_obs = torch.as_tensor(obs, device=device)  # already normalised by the wrappers
        successor = next_obs
        # a finished episode's successor is its final observation (normalised by the wrappers too)
        if done.any():
            successor = next_obs.clone()
            final = np.stack(infos["final_obs"][done])
            successor[torch.as_tensor(done, device=device)] = torch.as_tensor(final, device=device)
            if args.bootstrap_truncation and trunc.any():  # other rows keep stale values, never read
                truncated = torch.as_tensor(trunc, device=device)
                with torch.no_grad():
                    rollout["final_values"][step] = torch.where(truncated, run.agent.value(successor), 0.0)
            episodes = infos["final_info"]
            if "episode" in episodes:  # RecordEpisodeStatistics: raw return of each finished episode
                finished_returns += episodes["episode"]["r"][episodes["_episode"]].tolist()
        rollout["next_obs"][step] = successor
        for key, x in (("rewards", reward), ("terminations", term), ("truncations", trunc), ("dones", done)):
            rollout[key][step] = torch.as_tensor(x, dtype=torch.float32, device=device)
    return next_obs, finished_returns


def log_evaluation(run: Run) -> None:
    """Evaluates, writes eval.csv and TensorBoard's eval/, and sets run.avg_score: the MMBench score where
    the env has one, the mean evaluation return otherwise."""
    args, step = run.args, run.global_step
    obs_stats = frozen_obs_statistics(run.envs)
    returns = evaluate(run.agent, obs_stats, args.env_id, args.eval_episodes, args.seed + 10_000, run.device)
    scores = mmbench_score(args.env_id, returns)
    mean_return = float(returns.mean())
    score = None if scores is None else float(scores.mean())
    suite = "mujoco" if args.env_id in MMBENCH_SCORES else "gym"
    row = {"step": step, "wallclock_s": f"{run.wallclock():.1f}", "task": args.env_id, "suite": suite}
    row |= {"episode_return": f"{mean_return:.4f}", "score": "" if score is None else f"{score:.4f}"}
    run.eval_log.write(row | {"success": ""})
    run.avg_score = mean_return if score is None else score
    run.writer.add_scalar(f"eval/return/{args.env_id}", mean_return, step)
    if score is not None:
        run.writer.add_scalar(f"eval/score/{args.env_id}", score, step)
    run.writer.add_scalar("eval/avg_score", run.avg_score, step)


def log_train(run: Run, metrics: dict, finished_returns: list[float]) -> float:
    """One train.csv row and TensorBoard's losses/ and charts/ for the update just made; returns steps/s."""
    args, step, returns = run.args, run.global_step, run.rollout["returns"]
    metrics = {k: float(v) for k, v in metrics.items()}
    var_returns = returns.var(correction=0)  # np.var, as CleanRL
    explained = 1 - (returns - run.rollout["values"]).var(correction=0) / var_returns
    metrics["explained_variance"] = float(explained) if var_returns > 0 else float("nan")
    metrics["learning_rate"] = run.optimizers["ppo"].param_groups[0]["lr"]
    metrics["sps"] = (step - run.sps_start[0]) / (time.time() - run.sps_start[1])
    train_return = float(np.mean(finished_returns)) if finished_returns else float("nan")
    train_scores = mmbench_score(args.env_id, np.array(finished_returns))
    has_score = train_scores is not None and finished_returns
    train_score = float(train_scores.mean()) if has_score else train_return
    for k, v in metrics.items():
        run.writer.add_scalar(("charts/" if k in ("learning_rate", "sps") else "losses/") + k, v, step)
    if finished_returns:
        run.writer.add_scalar("charts/episodic_return", train_return, step)
        run.writer.add_scalar("charts/avg_score", train_score, step)
    row = {"step": step, "wallclock_s": f"{run.wallclock():.1f}"} | {
        k: f"{v:.6g}" for k, v in metrics.items()
    }
    run.train_log.write(row | {"avg_return": f"{train_return:.6g}", "avg_score": f"{train_score:.6g}"})
    return metrics["sps"]


def crossed(step: int, advanced: int, every: int) -> bool:
    """Whether the last `advanced` steps up to `step` passed a multiple of `every` (0 = never)."""
    return every > 0 and step // every > (step - advanced) // every


def teardown(run: Run) -> None:
    if run.progress is not None:
        run.progress.close()
    run.envs.close()
    run.writer.close()
    print(f"final: step={run.global_step} avg_score={run.avg_score:.3f}")


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    run = setup(args)
    if args.eval_only:
        log_evaluation(run)
        teardown(run)
        return
    reset_obs, _ = run.envs.reset(seed=args.seed + run.iteration)  # sub-env i gets seed + i, as CleanRL's
    next_obs = torch.as_tensor(reset_obs, device=run.device)  # already normalised by the wrappers
    # a fresh run evaluates at step 0; a resume of a finished run evaluates once so it still has a final line
    if run.global_step == 0 or run.iteration >= run.num_iterations:
        log_evaluation(run)
    # steps/s leaves out the step-0 evaluation but counts later ones, as CleanRL's SPS does
    run.sps_start = (run.global_step, time.time())
    total = run.num_iterations * run.batch_size
    # a log file (stderr no terminal) gets a frame every 30 s, not tqdm's 10 a second
    run.progress = tqdm(
        total=total, initial=run.global_step, unit="step", mininterval=0.1 if sys.stderr.isatty() else 30
    )
    while run.iteration < run.num_iterations:
        run.iteration += 1
        frac = 1.0 - (run.iteration - 1.0) / run.num_iterations if args.anneal_lr else 1.0
        for name, optimizer in run.optimizers.items():
            optimizer.param_groups[0]["lr"] = frac * (args.rep_lr if name == "rep" else args.learning_rate)
        next_obs, finished_returns = collect_rollout(run, next_obs)
        rollout = run.rollout
        with torch.no_grad():
            rollout["advantages"], rollout["returns"] = compute_gae(rollout, run.agent.value(next_obs), args)
        metrics = update(run.agent, run.optimizers, rollout, args)
        sps = log_train(run, metrics, finished_returns)
        last = run.iteration == run.num_iterations
        if last or crossed(run.global_step, run.batch_size, args.eval_every):
            log_evaluation(run)
        if last or crossed(run.global_step, run.batch_size, args.save_every):
            save(run)
        run.progress.update(run.batch_size)
        run.progress.set_postfix(sps=f"{sps:.0f}", avg_score=f"{run.avg_score:.3f}")
    teardown(run)


# ==============================================================================================================
# Running it: outputs, checkpoints, validation, the command line (a reader may skip this part)
# ==============================================================================================================


# --- outputs ------------------------------------------------------------------------------------------------


def open_outputs(run: Run) -> None:
    """The run dir (a resume's defaults to its checkpoint's), config.json, TensorBoard, W&B, the CSV logs."""
    args = run.args
    resumed = Path(args.checkpoint).resolve().parent.parent if args.checkpoint else None
    default = f"runs/{args.exp_name}__{args.env_id}__{args.seed}__{int(time.time())}"
    run.run_dir = Path(args.run_dir or resumed or default)
    run.run_dir.mkdir(parents=True, exist_ok=True)
    counts = run.agent.parameter_counts()
    params = "params: " + ", ".join(f"{k}={v:,}" for k, v in counts.items())
    print(f"{args.env_id} model_size={args.model_size} mb_rep={args.mb_rep} device={run.device} {params}")
    if args.track:
        import wandb

        where = dict(entity=args.wandb_entity, name=run.run_dir.name)
        wandb.init(project=args.wandb_project_name, config=asdict(args), sync_tensorboard=True, **where)
    run.writer = SummaryWriter(str(run.run_dir))
    if not args.eval_only:
        versions = {m.__name__: m.__version__ for m in (torch, np, gym)} | {"python": sys.version.split()[0]}
        versions["mujoco"] = importlib.metadata.version("mujoco")
        sizes = dict(batch_size=run.batch_size, minibatch_size=run.batch_size // args.num_minibatches)
        sizes |= dict(num_iterations=run.num_iterations, model=MODEL_SIZES[args.model_size])
        config = asdict(args) | sizes | dict(parameter_counts=counts, device=str(run.device))
        config |= dict(git_commit=git_commit(), versions=versions)
        (run.run_dir / "config.json").write_text(json.dumps(config, indent=2, default=str))
        metric_names = ["policy_loss", "value_loss", "entropy", "approx_kl", "old_approx_kl", "clipfrac"]
        rep_names = ["rep_loss", "rep_dynamics_loss", "rep_reward_loss", "rep_done_loss"]
        metric_names += rep_names if args.mb_rep else []
        fields = ["step", "wallclock_s", *metric_names, "explained_variance", "learning_rate", "sps"]
        run.train_log = CsvLog(run.run_dir / "train.csv", fields + ["avg_return", "avg_score"])
    fields = ["step", "wallclock_s", "task", "suite", "episode_return", "score", "success"]
    run.eval_log = CsvLog(run.run_dir / "eval.csv", fields)
    run.start_time = time.time()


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


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent
        )
        return out.stdout.strip() or None
    except OSError:
        return None


# --- checkpoints --------------------------------------------------------------------------------------------


def save(run: Run) -> None:
    """checkpoints/step_N.pt and latest.pt, the same state in both."""
    meta = {"identity": run.identity, "global_step": run.global_step, "iteration": run.iteration}
    meta |= {"wallclock_s": run.wallclock(), "args": asdict(run.args)}
    for name in (f"step_{run.global_step}.pt", "latest.pt"):
        path = run.run_dir / "checkpoints" / name
        save_checkpoint(path, run.agent, run.optimizers, normaliser_states(run.envs), meta)


def save_checkpoint(path: Path, agent: Agent, optimizers: dict, normalisers: list[dict], meta: dict) -> None:
    """Networks, optimisers, every sub-env's normalisation state and the RNG states, written atomically."""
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


def resume(run: Run) -> None:
    """Restores --checkpoint into the run: networks, optimisers, normalisers, counters and RNG states. The
    simulator states are not saved: the loop resets the envs, which cuts the episodes in progress."""
    state = load_checkpoint(run.args.checkpoint, run.agent, run.optimizers, run.envs, run.identity)
    run.global_step, run.iteration = state["global_step"], state["iteration"]
    run.elapsed_before = state["wallclock_s"]
    random.setstate(state["rng"]["python"])
    np.random.set_state(state["rng"]["numpy"])
    torch.set_rng_state(state["rng"]["torch"])
    if state["rng"]["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["rng"]["cuda"])


def load_checkpoint(path: str, agent: Agent, optimizers: dict, envs, identity: dict) -> dict:
    """Restores networks, optimisers and the sub-envs' normalisation state in place; returns the checkpoint."""
    if not Path(path).is_file():
        fail(f"checkpoint '{path}' does not exist")
    state = torch.load(path, map_location="cpu", weights_only=False)
    theirs = state.get("identity", {})
    if theirs != identity:
        fail(
            f"checkpoint was made for {theirs}, this run is {identity}; pass matching --env-id/--model-size/--mb-rep/--rep-optimizer"
        )
    if "normalisers" not in state:
        fail(
            f"checkpoint '{path}' has no per-sub-env normalisation state (made by an older ppo_mbrep.py); start a fresh run"
        )
    restore_normalisers(envs, state["normalisers"])
    agent.load_state_dict(state["agent"])
    for k, o in optimizers.items():
        o.load_state_dict(state["optimizers"][k])
    return state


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
        fail(
            f"checkpoint holds normalisation statistics for {len(states)} sub-envs, this run has "
            f"{len(envs.envs)}; pass --num-envs {len(states)}"
        )
    for env, state in zip(envs.envs, states, strict=True):
        for attr, key in (("obs_rms", "obs"), ("return_rms", "return")):
            rms, saved = env.get_wrapper_attr(attr), state[key]
            rms.mean, rms.var, rms.count = np.copy(saved["mean"]), np.copy(saved["var"]), saved["count"]
        env.set_wrapper_attr("discounted_reward", np.copy(state["accumulator"]))


# --- the command line and its checks ------------------------------------------------------------------------

# Every flag or value tyro would refuse is refused here first, in one line with exit 2 (an unknown flag with a
# "did you mean", a value outside a Literal's choices, a number that does not parse); tyro then parses with its
# console output off, so no box of help text reaches the terminal, whatever COLUMNS or PYTHON_TYRO_UTF8_BOXES say.


def fail(message: str):
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def check_flags(argv: list[str]) -> None:
    """Exits 2 with one line at the first flag or value of argv that Args does not take."""
    hints = typing.get_type_hints(Args)
    kinds = {"--" + f.name.replace("_", "-"): hints[f.name] for f in dataclasses.fields(Args)}
    # tyro's aliases (CleanRL's names) take the same values
    for name, hint in typing.get_type_hints(Args, include_extras=True).items():
        for meta in getattr(hint, "__metadata__", ()):
            kinds |= dict.fromkeys(getattr(meta, "aliases", None) or (), hints[name])
    switches = {flag for flag, kind in kinds.items() if kind is bool}  # --x / --no-x, no value
    switches |= {"--no-" + flag[2:] for flag in switches}
    for i, token in enumerate(argv):
        if not token.startswith("--") or token == "--help":
            continue
        flag, _, value = token.partition("=")
        flag = flag.replace("_", "-")
        if flag not in kinds and flag not in switches:
            close = difflib.get_close_matches(flag, [*kinds, *switches], n=1)
            fail(f"unknown flag {flag}{f'; did you mean {close[0]}?' if close else ''} (see --help)")
        if flag in switches:
            continue
        kind, value = kinds[flag], value or (argv[i + 1] if i + 1 < len(argv) else "")
        if type(None) in typing.get_args(kind):  # X | None also takes "None"
            if value == "None":
                continue
            kind = next(t for t in typing.get_args(kind) if t is not type(None))
        choices = typing.get_args(kind) if typing.get_origin(kind) is Literal else None
        if kind is bool:  # bool | None takes a value
            choices = ("True", "False")
        if choices and value not in choices:
            fail(f"invalid {flag} '{value}'; valid: {', '.join(map(str, choices))}")
        if kind in (int, float):
            try:
                kind(value.replace("_", ""))
            except ValueError:
                fail(f"{flag} takes {'an integer' if kind is int else 'a number'}, got '{value}'")


def parse_args(argv: list[str] | None = None) -> Args:
    """The command line (sys.argv without argv) as Args."""
    argv = list(sys.argv[1:] if argv is None else argv)
    check_flags(argv)
    try:  # tyro prints --help; its errors are the ones check_flags did not foresee
        return tyro.cli(Args, args=argv, console_outputs={"-h", "--help"} & set(argv) != set())
    except SystemExit as e:
        if e.code:
            fail(f"cannot parse the command line '{' '.join(argv)}' (see --help)")
        raise


def validate(args: Args) -> None:
    """Every value check, before anything is built: one line and exit 2 at the first that fails."""
    positive = "total_timesteps num_envs num_steps num_minibatches update_epochs eval_episodes rep_horizon"
    for name, low in [(name, 1) for name in positive.split()] + [("eval_every", 0), ("save_every", 0)]:
        if getattr(args, name) < low:
            fail(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(args, name)}")
    batch_size = args.num_envs * args.num_steps
    if args.total_timesteps < batch_size:
        fail(f"--total-timesteps {args.total_timesteps} < one rollout: num_envs * num_steps = {batch_size}")
    minibatch = batch_size // args.num_minibatches
    if minibatch < 2 or batch_size % minibatch == 1:  # one sample would normalise its advantage into NaN
        fail(
            f"--num-minibatches {args.num_minibatches} leaves a minibatch of fewer than 2 samples in a "
            f"{batch_size}-step rollout (minibatches of {batch_size} // {args.num_minibatches}, the remainder last)"
        )
    if args.mb_rep and args.rep_horizon > args.num_steps:
        fail(f"--rep-horizon {args.rep_horizon} exceeds --num-steps {args.num_steps}")
    if args.eval_only and args.checkpoint is None:
        fail("--eval-only needs --checkpoint")
    if args.device == "cuda" and not torch.cuda.is_available():
        fail("--device cuda: CUDA is not available; valid choices here: auto, cpu")
    if args.track and importlib.util.find_spec("wandb") is None:
        fail("--track needs Weights & Biases: pip install wandb")
    check_env_id(args.env_id)


def check_env_id(env_id: str) -> None:
    """A registered gymnasium env that can be made here and has a continuous (Box) action space."""
    examples = "HalfCheetah-v4, Humanoid-v4, Hopper-v4, Walker2d-v4, Ant-v4, InvertedPendulum-v4, Reacher-v4"
    try:
        gym.spec(env_id)
    except gym.error.Error:
        fail(f"unknown env id '{env_id}'; valid continuous MuJoCo ids include: {examples}")
    try:
        probe = gym.make(env_id)
    except gym.error.Error as e:  # e.g. a missing optional dependency (box2d, ...)
        fail(f"cannot make env '{env_id}': {e}")
    space = probe.action_space
    probe.close()
    if not isinstance(space, gym.spaces.Box):
        fail(
            f"env '{env_id}' has a {type(space).__name__} action space; PPO here needs a continuous Box action space (e.g. {examples})"
        )


if __name__ == "__main__":
    main()
