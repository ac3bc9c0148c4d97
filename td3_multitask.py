"""Encoder-free multitask TD3: the "no predictive representation" ablation of multitask MR.Q on MMBench.

TD3 (Fujimoto, van Hoof & Meger, 2018, "Addressing Function Approximation Error in Actor-Critic Methods")
learns a deterministic policy pi(s, e) and an ensemble of critics Q_i(s, e, a) directly on the raw
zero-padded state s (128 dims) and the frozen task embedding e (MMBench's own 512-d vector of the task by
default, so the input is the paper's "512 + d_obs"). It is multitask MR.Q (Fujimoto et al., 2025; multitask
port johanobandoc/ScaleMRL) with the encoder, the state-action embedding and the model head removed: the
critics see [s, e, a] where MR.Q's see zsa, the actor [s, e] where MR.Q's sees [zs, e]. Everything else follows
MR.Q's `mmbench` preset and mrq_multitask.py (ensemble member rule, replay, metrics, flags), so a row of this
script's eval.csv can be read next to a row of mrq_multitask.py's.

Losses, for a replay window s_0, a_0, r_0..r_{H-1}, s_H of one episode of task k (discount g = gamma_k):
    a'  = clip(tanh(pi_targ(s_H, e)) + clip(eps, -c, c), -1, 1) * mask_k,   eps ~ N(0, sigma_targ^2)
    y   = sum_{t<H} g^t alive_t r_t + alive_H g^H min(Q_targ_i, Q_targ_j)(s_H, e, a'),  {i, j} ~ 2 random members
          (alive_t = prod_{u<t} (1 - terminated_u); MMBench never terminates, so alive = 1 there)
    L_Q = mean_i CE(Q_i(s_0, e, a_0 * mask_k), twohot(symlog y))   (or mean_i (Q_i - y)^2 with --no-distributional)
    L_pi = -mean( mean(Q_i, Q_j)(s_0, e, tanh(pre) * mask_k) / S ) + w_pre * mean_valid(pre^2),  pre = pi(s_0, e)
          S = RunningScale of Q: S <- S + 0.01 (max(P95 - P5, 1) - S) on the batch's Q, before use
Only the two drawn members are evaluated, for the target and for the actor (both members when num_q = 2), as
MR.Q does. Every `policy_delay` critic updates the actor takes one step and the targets move by Polyak averaging,
theta_targ <- theta_targ + tau (theta - theta_targ). Acting: a = clip(tanh(pi(s, e)) + N(0, sigma_expl^2), -1, 1)
* mask_k while training, tanh(pi(s, e)) * mask_k in evaluation; uniform random (unmasked) actions while seeding.

Defaults and where they come from (ScaleMRL = MR.Q's `mmbench` preset, johanobandoc/ScaleMRL `tdmpc2/config.py`):

| hyperparameter | value | source / reason |
|---|---|---|
| task embedding | MMBench's fixed 512-d CLIP text vector of each task | Newt / ScaleMRL (`--embedding minilm` for others) |
| batch, optimizer | 1024 windows; AdamW, lr 3e-4, weight decay 1e-4 (actor and critic) | ScaleMRL |
| discount, horizon H | per task from envs.py (0.99 / 0.95 for 500 / 100-step tasks); H = 5 | ScaleMRL / MMBench |
| replay sampling | a stored episode uniformly, then a window start in it (`--sampling windows`: all alike) | torchrl's SliceSampler (Newt / ScaleMRL) |
| replay capacity | min(total timesteps, 10M) env steps, at least one longest episode per env | ScaleMRL |
| critic | 101-bin two-hot on symlog in [-10, 10], soft CE (`--no-distributional`: scalar, MSE as TD3) | ScaleMRL |
| ensemble, target / policy Q | MR.Q's size (3, 5, 5, 7); min / mean of 2 random members, fresh each update | ScaleMRL, mrq_multitask.py |
| target noise / clip; exploration | 0.2 / 0.3; 0.2 (TD3 paper: 0.1) | TD3 and ScaleMRL |
| policy delay d, target update | d = 1; Polyak tau 0.01 on every actor step | ScaleMRL (TD3: d = 2, `--policy-delay 2`) |
| pre-activation penalty | 1e-5 mean(pre^2) over the task's real action dims | ScaleMRL (padded dims enter no loss) |
| gradient clipping | 20 on the critic, none on the actor | ScaleMRL |
| networks | Linear -> LayerNorm -> Mish hidden layers, plain Linear output, trunc-normal(0.02) init | Newt / ScaleMRL |
| UTD, seeding | 0.075 updates per env step summed over envs; 5 x num_envs x max episode length random steps | ScaleMRL |
| evaluation | every 10,000 x num_envs env steps, 2 deterministic episodes per task | Newt / ScaleMRL |

Model sizes. The actor and every critic keep the depth of MR.Q's policy and Q networks (two hidden layers); the
one width per size is the multiple of 32 whose total (actor + critic ensemble) is closest to MR.Q's total (encoder
+ za + zsa + model head + Q ensemble + policy, Newt's size table) with the 512-d embedding; both are printed.

| size | hidden width x layers | members | TD3 params (mmbench) | MR.Q params (mmbench) |
|---|---|---|---|---|
| small | 352 x 2 | 3 | 1.53M | 1.53M |
| base | 640 x 2 | 5 | 5.32M | 5.23M |
| large | 1280 x 2 | 5 | 15.56M | 15.45M |
| xlarge | 2560 x 2 | 7 | 67.80M | 67.07M |

Pixels (`--obs rgb`): as Newt's encoder input ([s, e, f], nicklashansen/newt `tdmpc2/common/world_model.py`), the
networks take f, the frozen DINOv2 CLS features of the last `--frame-stack` 224 x 224 frames, beside the state:
the actor sees [s, f, e] and every critic [s, f, e, a]; only the first layers grow (and MR.Q's printed count adds
the same inputs to its encoder). The replay stores the features, never pixels.

Metrics (the functions of mrq_multitask.py): at every evaluation after seeding, srank / pca95 of `input` = [s, e]
and `critic_hidden` (member 0's last hidden layer on [s, e, pi(s, e)]) and the dormant fractions (tau 0, 0.025) of
the actor's and the critic's hidden units, on `--probe-size` replay states per task drawn once.

UTD is counted over all envs, so a single-task run gets only 0.075 updates per env step (1,312 updates in 20k
steps; cartpole-balance scored 0.38 there); the learning check (tests/test_td3.py, slow) uses `--utd 0.5
--batch-size 128`, about the preset's samples per env step (64 vs 77).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import difflib
import json
import math
import os
import platform
import random
import subprocess
import sys
import time
import typing
from dataclasses import asdict, dataclass
from datetime import timedelta
from importlib import metadata
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.distributed as tdist
import torch.nn as nn
import torch.nn.functional as F
import tyro

import envs


@dataclass
class Args:
    exp_name: str = Path(__file__).stem
    """name of the experiment (first part of the default run dir)"""
    suite: str = "dmcontrol"
    """MMBench suite to train on (dmcontrol, dmcontrol-ext, mujoco, metaworld)"""
    tasks: list[str] | None = None
    """explicit task list; overrides --suite (one task = a single-task run)"""
    embedding: Literal["mmbench", "minilm", "clip", "onehot"] = "mmbench"
    """task conditioning: MMBench's 512-d vectors, MiniLM / CLIP vectors of the instructions, or one-hot"""
    model_size: Literal["small", "base", "large", "xlarge"] = "base"
    """network widths and ensemble size (table in the module docstring)"""
    envs_per_task: int = 1
    """parallel training envs per task"""
    utd: float = 0.075
    """gradient updates per environment step, counted over all parallel envs; fractions accumulate"""
    total_timesteps: int = 10_000_000
    """environment steps over all envs"""
    learning_starts: int | None = None
    """env steps of uniform random actions first (default 5 x num_envs x longest episode; >= num_envs x (H + 2))"""
    batch_size: int = 1024
    """replay windows per gradient update"""
    buffer_size: int | None = None
    """replay capacity in env steps (default min(total timesteps, 10M)); at least one longest episode per env"""
    sampling: Literal["episodes", "windows"] = "episodes"
    """replay windows: an episode uniformly, then a start in it (Newt / ScaleMRL); or all windows alike"""
    lr: float = 3e-4
    """AdamW learning rate of actor and critic"""
    weight_decay: float = 1e-4
    """AdamW weight decay of actor and critic"""
    q_horizon: int = 5
    """multi-step return length H (transitions per replay window)"""
    tau: float = 0.01
    """Polyak coefficient of the target networks"""
    exploration_noise: float = 0.2
    """std of the Gaussian noise added to training actions"""
    target_policy_noise: float = 0.2
    """std of the target policy smoothing noise"""
    noise_clip: float = 0.3
    """target policy smoothing noise is clipped to [-noise_clip, noise_clip]"""
    policy_delay: int = 1
    """critic updates per actor (and target) update; TD3 uses 2, ScaleMRL-style MR.Q 1"""
    distributional: bool = True
    """101-bin symlog two-hot critic with soft cross-entropy (False: scalar critic with MSE)"""
    pre_activ_weight: float = 1e-5
    """weight of the actor's pre-tanh activation penalty"""
    value_grad_clip: float = 20.0
    """max gradient norm of the critic"""
    seed: int = 1
    """seed of python, numpy, torch and the envs"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """training device; auto = CUDA when available"""
    torch_threads: int = 0
    """CPU threads for torch (0: torch's default, i.e. OMP_NUM_THREADS or all cores)"""
    eval_every: int | None = None
    """env steps between evaluations (0 = only at the end; default 10,000 x num_envs)"""
    eval_episodes: int = 2
    """evaluation episodes per task (one eval env per task)"""
    log_every: int = 5_000
    """env steps between train.csv rows (metrics are read from the device only then)"""
    save_every: int | None = None
    """env steps between checkpoints (default 5 x eval interval); the last one is always written"""
    run_dir: str | None = None
    """output folder (default runs/{exp_name}__{suite or task}__{seed}__{unix time})"""
    checkpoint: str | None = None
    """checkpoint to resume (latest.pt: same tasks, sizes), or to finetune / evaluate (latest.pt or step_N.pt)"""
    finetune: bool = False
    """with --checkpoint: load the network weights only and start a fresh run on --tasks"""
    eval_only: bool = False
    """with --checkpoint: evaluate and exit"""
    track: bool = False
    """log to Weights & Biases"""
    wandb_project: str = "mmbench"
    """Weights & Biases project"""
    compile: bool = False
    """torch.compile the whole update (losses, backward, clip, optimizer steps, target and scale updates), acting"""
    cudagraphs: bool = False
    """replay the update and acting as CUDA graphs (CUDA, one process; with or without --compile)"""
    bf16: bool = False
    """bf16 autocast around the networks' forward passes (weights, optimizer state, gradients stay float32)"""
    matmul_precision: Literal["highest", "high", "medium"] = "highest"
    """float32 matmul precision: highest = exact fp32; high/medium allow TF32 on CUDA, medium bf16 on CPU"""
    probe_size: int = 256
    """probe states per task (drawn once from the replay buffer) for the representation metrics"""
    save_features: bool = False
    """write the probe features with their task ids to <run_dir>/features.npz at the end of the run"""
    dist_timeout: float = 600.0
    """seconds a process waits for the others in a collective before the whole job fails (torchrun only)"""
    obs: Literal["state", "rgb"] = "state"
    """network input: the padded state, or (rgb) the state and frozen DINOv2 features of 224 x 224 frames"""
    vision_model: str = envs.VISION_MODEL
    """--obs rgb: a folder with config.json and the weights, or a model in the local Hugging Face cache"""
    frame_stack: int = 1
    """--obs rgb: feature vectors of the last k frames per observation (Newt stacks features; Newt's default 1)"""
    vision_bf16: bool = False
    """--obs rgb: run the frozen encoder under bf16 autocast (CUDA only; Newt runs it in float32)"""
    capture_video: bool = False
    """MP4 of the first evaluation episode of every task: runs/<run>/videos/<task>/step_N.mp4, TensorBoard, wandb"""
    video_every: int = 1
    """with --capture-video: record every k-th evaluation (the first is always recorded)"""


# Encoder-free widths matched to MR.Q's parameter count (module docstring); num_q is MR.Q's ensemble size.
MODEL_SIZES = {
    "small": dict(hidden_dim=352, num_layers=2, num_q=3),
    "base": dict(hidden_dim=640, num_layers=2, num_q=5),
    "large": dict(hidden_dim=1280, num_layers=2, num_q=5),
    "xlarge": dict(hidden_dim=2560, num_layers=2, num_q=7),
}
# MR.Q's online parameters (mrq_multitask.py's networks on Newt's size table), only to print beside ours: the count
# without task embedding and image features, and the weights each embedding / feature dim adds. Those inputs
# enter only two first layers: the encoder's (enc_dim wide) and the policy's (mlp_dim wide).
MRQ_PARAMS = {
    "small": (1_331_621, 128 + 256, 128),
    "base": (4_837_999, 256 + 512, 256),
    "large": (14_404_975, 1024 + 1024, 1024),
    "xlarge": (64_969_337, 2048 + 2048, 2048),
}
NUM_BINS, VMIN, VMAX = 101, -10.0, 10.0
SEEDING_ROUNDS = 5
SCALE_TAU = 0.01  # RunningScale's own rate (Newt), independent of the target tau
Q_SCALE_QUANTILES = (0.05, 0.95)  # RunningScale's spread: P95 - P5 of the batch's Q
EVAL_SEED_OFFSET = 10_000  # evaluation at step N resets its envs with seed + 10,000 + N (as mrq_multitask.py)
DEFAULT_BUFFER_STEPS = 10_000_000
FREE_MEMORY_SHARE = 0.9  # of the device's free memory the buffer may take (the rest: networks, batches)


def mrq_param_count(size: str, task_dim: int, feature_dim: int = 0) -> int:
    base, per_task_dim, per_feature_dim = MRQ_PARAMS[size]
    return base + task_dim * per_task_dim + feature_dim * per_feature_dim


# ----------------------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------------------


def symlog(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.expm1(x.abs())


def two_hot(x: torch.Tensor) -> torch.Tensor:
    """(...,) scalars -> (..., NUM_BINS) two-hot weights on a uniform grid in symlog space."""
    pos = (symlog(x).clamp(VMIN, VMAX) - VMIN) / ((VMAX - VMIN) / (NUM_BINS - 1))
    low = pos.floor().clamp(max=NUM_BINS - 1)
    frac = (pos - low).unsqueeze(-1)
    low = low.long().unsqueeze(-1)
    out = torch.zeros(*x.shape, NUM_BINS, device=x.device, dtype=x.dtype)
    out.scatter_(-1, low, 1 - frac)
    return out.scatter_add(-1, (low + 1).clamp(max=NUM_BINS - 1), frac)


def init_weights(module: nn.Module) -> None:
    """Truncated-normal(0.02) weights and zero biases, as Newt/ScaleMRL initialise every linear layer."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        nn.init.zeros_(module.bias)
    elif isinstance(module, CriticEnsemble):
        for w in module.weights:
            nn.init.trunc_normal_(w, std=0.02)
        for b in module.biases:
            nn.init.zeros_(b)


def mlp(in_dim: int, hidden_dim: int, num_layers: int, out_dim: int) -> nn.Sequential:
    """Newt's mlp: `num_layers` x (Linear -> LayerNorm -> Mish), then a plain Linear."""
    layers, dims = [], [in_dim] + [hidden_dim] * num_layers
    for a, b in zip(dims[:-1], dims[1:], strict=True):
        layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.Mish()]
    layers.append(nn.Linear(hidden_dim, out_dim))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """pi([s, e]) -> pre-tanh action (B, 16); s is `obs_dim` wide (128, or 128 + image features under rgb)."""

    def __init__(self, task_dim: int, hidden_dim: int, num_layers: int, obs_dim: int = envs.MAX_OBS_DIM):
        super().__init__()
        self.net = mlp(obs_dim + task_dim, hidden_dim, num_layers, envs.MAX_ACTION_DIM)

    def forward(self, obs_task: torch.Tensor) -> torch.Tensor:
        return self.net(obs_task)


class CriticEnsemble(nn.Module):
    """num_q Newt mlps on [s, e, a] with stacked weights (E, in, out): one batched matmul per layer. `members`
    evaluates only those (the target and the actor loss need two), as MR.Q's QEnsemble does. Output (E, B,
    NUM_BINS) logits, or (E, B, 1) for a scalar critic."""

    def __init__(self, task_dim, hidden_dim, num_layers, num_q, out_dim, obs_dim=envs.MAX_OBS_DIM):
        super().__init__()
        self.num_q = num_q
        dims = [obs_dim + task_dim + envs.MAX_ACTION_DIM] + [hidden_dim] * num_layers + [out_dim]
        pairs = list(zip(dims[:-1], dims[1:], strict=True))
        self.weights = nn.ParameterList(nn.Parameter(torch.empty(num_q, a, b)) for a, b in pairs)
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(num_q, 1, b)) for b in dims[1:])
        hidden = [(num_q, 1, hidden_dim)] * num_layers
        self.ln_weights = nn.ParameterList(nn.Parameter(torch.ones(shape)) for shape in hidden)
        self.ln_biases = nn.ParameterList(nn.Parameter(torch.zeros(shape)) for shape in hidden)
        self.act = nn.Mish()  # one module for all hidden layers: the dormant-unit hook sees a call per layer

    def hidden(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        """(B, in) -> (E, B, hidden): the last hidden layer of the chosen members (all when None)."""
        pick = (lambda p: p) if members is None else (lambda p: p[members])
        h = x.expand(self.num_q if members is None else len(members), *x.shape)
        layers = zip(self.weights[:-1], self.biases[:-1], self.ln_weights, self.ln_biases, strict=True)
        for w, b, ln_w, ln_b in layers:
            h = torch.baddbmm(pick(b), h, pick(w))
            h = self.act(torch.addcmul(pick(ln_b), F.layer_norm(h, h.shape[-1:]), pick(ln_w)))
        return h

    def forward(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        pick = (lambda p: p) if members is None else (lambda p: p[members])
        return torch.baddbmm(pick(self.biases[-1]), self.hidden(x, members), pick(self.weights[-1]))


# ----------------------------------------------------------------------------------------------------------
# The agent: critic loss, actor loss, update
# ----------------------------------------------------------------------------------------------------------


def smoothed_action(mean_action: torch.Tensor, mask: torch.Tensor, std: float, clip: float) -> torch.Tensor:
    """TD3's target policy smoothing: clipped Gaussian noise, clipped action, padded dims zeroed."""
    noise = (torch.randn_like(mean_action) * std).clamp(-clip, clip)
    return (mean_action + noise).clamp(-1.0, 1.0) * mask


def nstep_target(reward, terminated, discount, next_q) -> torch.Tensor:
    """y = sum_t g^t alive_t r_t + alive_H g^H min_i next_q_i; reward, terminated (B, H), next_q (E, B)."""
    horizon = reward.shape[1]
    powers = discount[:, None] ** torch.arange(horizon + 1, device=reward.device)
    alive = torch.cumprod(torch.cat([torch.ones_like(terminated[:, :1]), 1 - terminated], 1), 1)
    ret = (powers[:, :-1] * alive[:, :-1] * reward).sum(1)
    return ret + alive[:, -1] * powers[:, -1] * next_q.min(0).values


def two_members(num_q: int, generator: torch.Generator) -> torch.Tensor | None:
    """Two distinct random ensemble members (Newt's Q reduction); None (= both) for a twin critic, as MR.Q.

    From the agent's own generator, seeded from --seed on every rank, so all ranks of a torchrun job evaluate the
    same members without a collective. update() draws them outside the compiled / captured step and passes them
    in (a CUDA graph would need the generator registered), so every path draws the same members."""
    return None if num_q == 2 else torch.randperm(num_q, generator=generator, device=generator.device)[:2]


def quantiles(x: torch.Tensor, levels: tuple[float, ...]) -> list[torch.Tensor]:
    """torch.quantile(x, q) of a 1-D x for each q (its linear rule, in float32) from one sort and host-side
    indices: no host sync (torch.quantile checks q on the host), so a CUDA graph can hold it."""
    ordered, out = x.sort().values, []
    for q in levels:
        rank = np.float32(q) * np.float32(x.shape[0] - 1)  # torch.quantile's float32 position
        below, above = int(np.floor(rank)), int(np.ceil(rank))
        out.append(torch.lerp(ordered[below], ordered[above], float(rank - below)))
    return out


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


class TD3Agent(nn.Module):
    """Actor, critic ensemble, their targets and optimizers; `update` is the training step, `act` the policy.

    `tables` are the task embeddings, action masks and discounts of the task list, `size` a MODEL_SIZES entry.
    Neither update nor act syncs with the host; under --compile / --cudagraphs they run compiled and / or as CUDA
    graphs, so every piece of state (parameters, targets, optimizer state, q_scale) changes in place."""

    def __init__(self, tables, args: Args, size: dict, device="cpu", dist=None, obs_dim=envs.MAX_OBS_DIM):
        super().__init__()
        self.args, self.num_updates, self.dist = args, 0, dist or Dist()
        self.member_gen = torch.Generator(device=device).manual_seed(args.seed)
        for name, table in zip(("task_emb", "action_mask", "discount"), tables, strict=True):
            self.register_buffer(name, torch.as_tensor(table, dtype=torch.float32))
        self.register_buffer("q_scale", torch.ones(()))
        self.register_buffer("bins", torch.linspace(VMIN, VMAX, NUM_BINS))
        task_dim, hidden, layers = self.task_emb.shape[1], size["hidden_dim"], size["num_layers"]
        self.actor = Actor(task_dim, hidden, layers, obs_dim)
        out_dim = NUM_BINS if args.distributional else 1
        self.critic = CriticEnsemble(task_dim, hidden, layers, size["num_q"], out_dim, obs_dim)
        self.apply(init_weights)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.to(device)
        self.device_type = torch.device(device).type
        # capturable: the optimizers' step counts live on the device, so a CUDA graph advances them
        fused = self.device_type in ("cpu", "cuda")
        opt = dict(lr=args.lr, weight_decay=args.weight_decay, fused=fused, capturable=args.cudagraphs)
        self.actor_params, self.critic_params = list(self.actor.parameters()), list(self.critic.parameters())
        self.actor_opt = torch.optim.AdamW(self.actor_params, **opt)
        self.critic_opt = torch.optim.AdamW(self.critic_params, **opt)
        self.act_fn, self.update_fn = self._act, self._update
        if args.compile:  # static shapes: one graph per acting shape (train / eval envs)
            self.act_fn, self.update_fn = (torch.compile(f, dynamic=False) for f in (self._act, self._update))
        if args.cudagraphs:
            self.act_fn, self.update_fn = CudaGraphed(self.act_fn), CudaGraphed(self.update_fn)

    def autocast(self) -> torch.autocast:
        """bf16 autocast of the networks' forward passes under --bf16 (a no-op otherwise); no weight cache, which
        a CUDA graph could not hold across replays."""
        return torch.autocast(self.device_type, torch.bfloat16, enabled=self.args.bf16, cache_enabled=False)

    def q_values(self, out: torch.Tensor) -> torch.Tensor:
        """Critic outputs (E, B, bins) -> scalar Q (E, B)."""
        return symexp(torch.softmax(out, -1) @ self.bins) if self.args.distributional else out[..., 0]

    def _act(self, obs: torch.Tensor, task: torch.Tensor, explore: bool) -> torch.Tensor:
        with self.autocast():
            pre = self.actor(torch.cat([obs, self.task_emb[task]], -1)).float()
        action = torch.tanh(pre)
        if explore:
            action = (action + torch.randn_like(action) * self.args.exploration_noise).clamp(-1.0, 1.0)
        return action * self.action_mask[task]

    @torch.no_grad()
    def act(self, obs: torch.Tensor, task: torch.Tensor, explore: bool) -> torch.Tensor:
        return self.act_fn(obs, task, explore)

    def critic_loss(self, batch: dict, members: torch.Tensor | None) -> tuple[torch.Tensor, dict]:
        """L_Q: every critic's two-hot cross-entropy (or squared error) to the n-step clipped double-Q target."""
        a, task = self.args, batch["task"]
        emb, mask = self.task_emb[task], self.action_mask[task]
        with torch.no_grad():
            next_state = torch.cat([batch["next_obs"], emb], -1)
            with self.autocast():
                mean_action = torch.tanh(self.actor_target(next_state).float())
            next_action = smoothed_action(mean_action, mask, a.target_policy_noise, a.noise_clip)
            with self.autocast():
                next_out = self.critic_target(torch.cat([next_state, next_action], -1), members).float()
            next_q = self.q_values(next_out)
            target = nstep_target(batch["reward"], batch["terminated"], self.discount[task], next_q)
        with self.autocast():
            out = self.critic(torch.cat([batch["obs"], emb, batch["action"] * mask], -1)).float()
        if a.distributional:
            loss = -(two_hot(target) * F.log_softmax(out, -1)).sum(-1).mean()
        else:
            loss = (out[..., 0] - target).pow(2).mean()
        return loss, {"q_mean": self.q_values(out.detach()).mean(), "target_mean": target.mean()}

    def policy_q(self, batch: dict, members: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        """(the two members' mean Q of the policy's actions (B,), the pre-tanh actions, the action masks)."""
        mask = self.action_mask[batch["task"]]
        state = torch.cat([batch["obs"], self.task_emb[batch["task"]]], -1)
        with self.autocast():
            pre = self.actor(state).float()
            out = self.critic(torch.cat([state, torch.tanh(pre) * mask], -1), members).float()
        return self.q_values(out).mean(0), pre, mask

    def actor_loss(self, q, pre, mask, q_scale, action_dims) -> torch.Tensor:
        """L_pi: -Q / S plus the pre-activation penalty over the real action dims of the (global) batch."""
        return -(q / q_scale).mean() + self.args.pre_activ_weight * (pre.pow(2) * mask).sum() / action_dims

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One critic step; every `policy_delay`-th call also one actor step and the target update.

        Under torchrun `batch` is this rank's equal share of the global batch: gradients are averaged over the
        ranks before clipping and stepping, and the actor's batch statistics are the global batch's, so every rank
        takes the single-process step. Under --cudagraphs the metrics are the graph's outputs: read (or copy)
        them before the next call."""
        actor_step = self.num_updates % self.args.policy_delay == 0
        critic_members = two_members(self.critic.num_q, self.member_gen)
        actor_members = two_members(self.critic.num_q, self.member_gen) if actor_step else None
        metrics = self.update_fn(batch, critic_members, actor_members, actor_step)
        self.num_updates += 1
        return metrics

    def _update(self, batch, critic_members, actor_members, actor_step: bool) -> dict[str, torch.Tensor]:
        """The step update() compiles / captures: the critic's, then (actor_step) the actor's and the targets'."""
        loss, metrics = self.critic_loss(batch, critic_members)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        world = self.dist.world_size
        if world > 1:
            all_reduce_mean(self.critic_params, self.dist)  # before the clip: the global batch's gradient
        metrics["critic_grad_norm"] = nn.utils.clip_grad_norm_(self.critic_params, self.args.value_grad_clip)
        self.critic_opt.step()
        metrics["value_loss"] = loss.detach()
        if not actor_step:
            return metrics
        q, pre, mask = self.policy_q(batch, actor_members)
        with torch.no_grad():
            # the statistics of the global batch, in one collective under torchrun: the P5 / P95 of Q over every
            # rank's share for the running scale, and the number of real action dims for the penalty
            shares = torch.cat([q, mask.sum()[None]])
            shares = (all_ranks(shares, self.dist) if world > 1 else shares).view(world, -1)
            low, high = quantiles(shares[:, :-1].flatten(), Q_SCALE_QUANTILES)
            q_scale = torch.lerp(self.q_scale, (high - low).clamp(min=1.0), SCALE_TAU)
            action_dims = shares[:, -1].sum() / world  # per rank: the ranks' mean loss is the global batch's
        loss = self.actor_loss(q, pre, mask, q_scale, action_dims)
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward(inputs=self.actor_params)
        if world > 1:
            all_reduce_mean(self.actor_params, self.dist)
        self.actor_opt.step()
        self.q_scale.copy_(q_scale)
        metrics["policy_loss"] = loss.detach()
        soft_update(self.actor_target, self.actor, self.args.tau)
        soft_update(self.critic_target, self.critic, self.args.tau)
        return metrics

    @torch.no_grad()
    def probe_metrics(self, obs: torch.Tensor, task: torch.Tensor) -> tuple[dict, dict]:
        """Representation metrics (METRIC_COLUMNS) and the features on the probe states (eval mode)."""
        was_training = self.training
        self.eval()
        inp = torch.cat([obs, self.task_emb[task]], -1)
        critic_in = torch.cat([inp, torch.tanh(self.actor(inp)) * self.action_mask[task]], -1)
        feats = {"input": inp, "critic_hidden": self.critic.hidden(critic_in)[0]}
        metrics = {}
        for name, f in feats.items():
            metrics[f"srank_{name}"], metrics[f"pca95_{name}"] = srank(f), pca_dim(f)
        for name, forward in (("actor", lambda: self.actor(inp)), ("critic", lambda: self.critic(critic_in))):
            for tau, frac in dormant_fractions(getattr(self, name), forward).items():
                metrics[f"dormant_tau{tau:g}_{name}"] = frac
        self.train(was_training)
        return metrics, feats

    def networks_state(self) -> dict:
        return {
            k: getattr(self, k).state_dict() for k in ("actor", "critic", "actor_target", "critic_target")
        }

    def load_networks(self, state: dict) -> None:
        for k, v in state.items():
            getattr(self, k).load_state_dict(v)


# ----------------------------------------------------------------------------------------------------------
# Representation and training-dynamics metrics (the code of mrq_multitask.py), on a fixed probe set
# ----------------------------------------------------------------------------------------------------------


def srank(features: torch.Tensor, delta: float = 0.01) -> int:
    """Effective rank (Kumar et al., 2021): the fewest singular values whose sum reaches 1 - delta of the total."""
    s = torch.linalg.svdvals(features.double())
    cum = torch.cumsum(s, 0) / s.sum().clamp_min(1e-12)
    return min(int((cum < 1 - delta - 1e-12).sum()) + 1, len(s))


def pca_dim(features: torch.Tensor, share: float = 0.95) -> int:
    """Fewest principal components of the centred features that explain `share` of the variance."""
    s = torch.linalg.svdvals((features - features.mean(0)).double())
    cum = torch.cumsum(s**2, 0) / (s**2).sum().clamp_min(1e-12)
    return min(int((cum < share - 1e-12).sum()) + 1, len(s))


DORMANT_TAUS = (0.0, 0.025)


def dormant_fractions(net: nn.Module, forward, taus=DORMANT_TAUS) -> dict[float, float]:
    """Fraction of hidden units with normalised score s_i = mean_x |h_i| / mean_j mean_x |h_j| <= tau (Sokar et al.).

    Hooks every Mish of `net` (a module used by several layers reports each call as one layer) while `forward()`
    runs the network. A batched-ensemble activation (E, B, H) counts each (member, unit) as a unit, normalised
    within its member's layer."""
    scores: list[torch.Tensor] = []

    def hook(_m, _i, out):
        a = out.detach().abs()
        a = a.mean(-2) if a.dim() == 3 else a.flatten(0, -2).mean(0, keepdim=True)  # (members, units)
        scores.append(a / a.mean(-1, keepdim=True).clamp_min(1e-12))

    hooks = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, nn.Mish)]
    try:
        with torch.no_grad():
            forward()
    finally:
        for h in hooks:
            h.remove()
    total = sum(s.numel() for s in scores)
    return {tau: sum(int((s <= tau).sum()) for s in scores) / max(total, 1) for tau in taus}


METRIC_COLUMNS = [f"{m}_{f}" for f in ("input", "critic_hidden") for m in ("srank", "pca95")]
METRIC_COLUMNS += [f"dormant_tau{t:g}_{n}" for n in ("actor", "critic") for t in DORMANT_TAUS]


# ----------------------------------------------------------------------------------------------------------
# Replay buffer
# ----------------------------------------------------------------------------------------------------------


def take(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """t[idx] for an index tensor of any shape, via index_select: 1.5-3.5x faster than advanced indexing on CPU."""
    return t.index_select(0, idx.flatten()).view(*idx.shape, *t.shape[1:])


class ReplayBuffer:
    """All envs in one device buffer (as mrq_multitask.py's): a ring of `capacity` records per env, flat index
    env * capacity + slot.

    A record is one step (obs_t, a_t * mask_k, r_t, terminated_t); an episode's last observation gets a record of
    its own (action and reward 0), so no observation is stored twice. `valid` marks the window starts whose
    `horizon` steps and next observation lie in one episode (after a termination the last starts stay valid: the
    alive mask drops what follows). `episode_starts` holds, at the first valid start of every stored episode, its
    number of valid starts (the open episode of each env: those it has so far); an int32 cumulative sum over
    these marks draws an episode, a uniform offset the start. Overwriting the oldest record of a ring removes at
    most that start, and the count moves one slot on. Observations come and go at the networks' width (the
    padded state, then the image features under --obs rgb); a record keeps the first `obs_dim` state dims (the
    mixture's widest) and the features; actions are kept `action_dim` wide."""

    # (width, dtype) of every per-record tensor; None = one value per record; obs / action widths are per buffer
    FIELDS = dict(obs=(0, torch.float32), action=(0, torch.float32), reward=(None, torch.float32))
    FIELDS |= dict(
        terminated=(None, torch.bool), valid=(None, torch.bool), episode_starts=(None, torch.int32)
    )
    SAMPLING_BYTES = 4  # per record: the int32 cumulative sum of a draw
    HOST = ("pos", "ep_len", "ep_first", "count")  # per-env counters, on the host

    def __init__(
        self, num_envs, capacity, horizon, env_tasks, obs_dim, action_dim, sampling, device, feature_dim=0
    ):
        self.num_envs, self.capacity, self.horizon, self.sampling = num_envs, capacity, horizon, sampling
        self.obs_dim, self.action_dim, self.feature_dim = obs_dim, action_dim, feature_dim
        self.device = torch.device(device)
        for name, (width, dtype) in self.FIELDS.items():
            width = {"obs": obs_dim + feature_dim, "action": action_dim}.get(name, width)
            shape = (num_envs * capacity,) if width is None else (num_envs * capacity, width)
            setattr(self, name, torch.zeros(shape, dtype=dtype, device=self.device))
        self.env_tasks = torch.as_tensor(np.asarray(env_tasks), dtype=torch.long, device=self.device)
        self.base = np.arange(num_envs) * capacity
        self.pos = np.zeros(num_envs, dtype=np.int64)  # next slot to write, per env
        self.ep_len = np.zeros(num_envs, dtype=np.int64)  # steps of the open episode, per env
        self.ep_first = np.zeros(num_envs, dtype=np.int64)  # slot of the open episode's first step
        self.count = np.zeros(num_envs, dtype=np.int64)  # records written per env, up to the capacity
        self.marks_csum = None  # cumulative count of the sampled marks, kept until the buffer changes

    @classmethod
    def nbytes(cls, num_envs: int, capacity: int, obs_dim: int, action_dim: int, feature_dim: int = 0) -> int:
        """Bytes of the buffer's tensors (what __init__ allocates)."""
        widths = {"obs": obs_dim + feature_dim, "action": action_dim}
        sizes = [
            (widths.get(k, w) or 1) * torch.empty((), dtype=d).element_size()
            for k, (w, d) in cls.FIELDS.items()
        ]
        return num_envs * capacity * sum(sizes)

    def _t(self, x, dtype=torch.float32) -> torch.Tensor:
        x = x if isinstance(x, torch.Tensor) else np.asarray(x)
        return torch.as_tensor(x, dtype=dtype, device=self.device)

    def _stored(self, obs, rows: np.ndarray | None = None) -> torch.Tensor:
        """Network-width observations (an array, or a tensor under --obs rgb) -> the stored columns."""
        obs = obs if isinstance(obs, torch.Tensor) else np.asarray(obs)
        if rows is not None:
            obs = obs[torch.as_tensor(rows) if isinstance(obs, torch.Tensor) else rows]
        if not self.feature_dim:
            return self._t(obs[:, : self.obs_dim])
        obs = self._t(obs)
        return torch.cat([obs[:, : self.obs_dim], obs[:, envs.MAX_OBS_DIM :]], 1)

    def _widen(self, obs: torch.Tensor) -> torch.Tensor:
        """Stored observations (..., obs_dim + feature_dim) -> the networks' (..., 128 + feature_dim)."""
        state = F.pad(obs[..., : self.obs_dim], (0, envs.MAX_OBS_DIM - self.obs_dim))
        return torch.cat([state, obs[..., self.obs_dim :]], -1) if self.feature_dim else state

    def _overwrite(self, slot: torch.Tensor) -> None:
        """The records at `slot` (one per env, a ring's oldest) are about to be replaced: their window starts leave.
        An old episode loses its first start and its count moves to the next slot; no read back to the host."""
        nxt = slot - slot % self.capacity + (slot % self.capacity + 1) % self.capacity
        left = self.episode_starts[slot] - 1
        self.episode_starts[nxt] = torch.where(left > 0, left, self.episode_starts[nxt])
        self.episode_starts[slot] = 0
        self.valid[slot] = False

    def add(self, obs, action, reward, terminated, truncated, final_obs) -> None:
        """One vector-env step: obs[j] is the observation a_j was taken in; final_obs[j] ends an episode."""
        terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
        self.marks_csum = None
        slot = self._t(self.base + self.pos, torch.long)
        self._overwrite(slot)
        self.obs[slot] = self._stored(obs)
        self.action[slot] = self._t(np.asarray(action)[:, : self.action_dim])
        self.reward[slot], self.terminated[slot] = self._t(reward), self._t(terminated, torch.bool)
        self.ep_len += 1
        ready = np.flatnonzero(self.ep_len > self.horizon)  # the window ending at this record is complete
        if len(ready):
            start = self.base[ready] + (self.pos[ready] - self.horizon) % self.capacity
            self.valid[self._t(start, torch.long)] = True
            first = self._t(self.base[ready] + self.ep_first[ready], torch.long)
            self.episode_starts[first] = self._t(self.ep_len[ready] - self.horizon, torch.int32)
        last = self.pos.copy()
        self.pos = (self.pos + 1) % self.capacity
        self.count = np.minimum(self.count + 1, self.capacity)
        done = np.flatnonzero(terminated | truncated)
        if len(done):
            self._end_episodes(done, last, terminated[done], final_obs)

    def _end_episodes(self, done: np.ndarray, last: np.ndarray, term: np.ndarray, final_obs) -> None:
        """The final observations of the envs `done` (their last steps at slots `last`) get records of their own."""
        final = self._t(self.base[done] + self.pos[done], torch.long)
        self._overwrite(final)
        self.obs[final] = self._stored(final_obs, done)
        self.action[final], self.reward[final], self.terminated[final] = 0.0, 0.0, False
        # the final observation completes the window of start last - (horizon - 1); after a termination the
        # later starts count too (their steps past the end are masked)
        ep_len = self.ep_len[done]
        for k in range(self.horizon):
            ok = (ep_len > k) & (term | (k == self.horizon - 1))
            start = self.base[done] + (last[done] - k) % self.capacity
            self.valid[self._t(start[ok], torch.long)] = True
        valid_starts = np.where(term, ep_len, np.maximum(ep_len - self.horizon + 1, 0))
        has = valid_starts > 0
        first = self._t(self.base[done][has] + self.ep_first[done][has], torch.long)
        self.episode_starts[first] = self._t(valid_starts[has], torch.int32)
        self.pos[done] = (self.pos[done] + 1) % self.capacity
        self.count[done] = np.minimum(self.count[done] + 1, self.capacity)
        self.ep_len[done] = 0
        self.ep_first[done] = self.pos[done]

    def sample_starts(self, batch_size: int) -> torch.Tensor:
        """(B,) flat indices of window starts: a stored episode, then a start in it; or any valid start."""
        if self.marks_csum is None:  # O(records): once per env step, shared by that step's updates
            marks = self.episode_starts > 0 if self.sampling == "episodes" else self.valid
            self.marks_csum = marks.cumsum(0, dtype=torch.int32)
        total = self.marks_csum[-1].long()
        k = (torch.rand(batch_size, dtype=torch.float64, device=self.device) * total).long()
        k = torch.minimum(k, total - 1)  # rand * total can round up to total
        idx = torch.searchsorted(self.marks_csum, k.int(), right=True)  # the (k+1)-th marked record
        if self.sampling == "windows":
            return idx
        n = self.episode_starts[idx].long()
        offset = (torch.rand(batch_size, dtype=torch.float64, device=self.device) * n).long()
        slot = (idx % self.capacity + torch.minimum(offset, n - 1)) % self.capacity
        return idx - idx % self.capacity + slot

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        """Windows at the networks' widths: obs, next_obs (B, 128 + feature_dim); action (B, 16); reward,
        terminated (B, H); task (B,)."""
        start = self.sample_starts(batch_size)
        env, slot = start // self.capacity, start % self.capacity
        steps = (slot[:, None] + torch.arange(self.horizon + 1, device=self.device)) % self.capacity
        rows = env[:, None] * self.capacity + steps
        obs = self._widen(take(self.obs, torch.stack([rows[:, 0], rows[:, -1]])))
        action = F.pad(take(self.action, start), (0, envs.MAX_ACTION_DIM - self.action_dim))
        reward, terminated = take(self.reward, rows[:, :-1]), take(self.terminated, rows[:, :-1]).float()
        batch = dict(obs=obs[0], action=action, reward=reward, terminated=terminated, next_obs=obs[1])
        return batch | {"task": self.env_tasks[env]}

    def probe(self, per_task: int, seed: int) -> dict[str, torch.Tensor]:
        """Up to `per_task` stored states per task, uniformly over its written records (own RNG), padded."""
        gen = torch.Generator().manual_seed(seed)
        written = (torch.arange(self.capacity) < torch.as_tensor(self.count)[:, None]).flatten()
        env_task = self.env_tasks.cpu().repeat_interleave(self.capacity)
        obs, task = [], []
        for k in env_task.unique().tolist():
            idx = torch.nonzero(written & (env_task == k)).squeeze(1)
            pick = idx[torch.randperm(len(idx), generator=gen)[:per_task]].to(self.device)
            obs.append(self._widen(self.obs[pick]))
            task.append(torch.full((len(pick),), k, dtype=torch.long, device=self.device))
        return {"obs": torch.cat(obs), "task": torch.cat(task)}

    def _rings(self, name: str) -> torch.Tensor:
        t = getattr(self, name)
        return t.view(self.num_envs, self.capacity, *t.shape[1:])

    def state_dict(self) -> dict:
        """The written part of every env's ring and the host counters."""
        filled = int(self.count.max())
        state = {k: self._rings(k)[:, :filled].cpu().clone() for k in self.FIELDS}
        return dict(state, capacity=self.capacity, **{k: getattr(self, k).copy() for k in self.HOST})

    def load_state_dict(self, state: dict) -> None:
        shape = (self.num_envs, self.capacity, self.obs_dim + self.feature_dim, self.action_dim)
        saved = (*state["obs"].shape[:1], state["capacity"], state["obs"].shape[2], state["action"].shape[2])
        if saved != shape:
            raise ValueError(f"checkpoint buffer: envs x records x obs x action {saved}, this run's {shape}")
        for k in self.FIELDS:
            self._rings(k)[:, : state[k].shape[1]] = state[k].to(self.device)
        for k in self.HOST:
            setattr(self, k, state[k].copy())
        self.marks_csum = None

    def close_episodes(self) -> None:
        """After a resume the envs start new episodes; the open ones just stop with the windows they have."""
        self.ep_len[:] = 0
        self.ep_first[:] = self.pos


# ----------------------------------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------------------------------


def run_episodes(agent: TD3Agent, env, episodes: int, seed: int, record: bool = False):
    """Deterministic episodes until every env has finished `episodes`: one row per task of the env (means over
    its episodes; under torchrun the env holds this rank's tasks only), `success` NaN for tasks without one;
    and with `record` the MP4 of each task's first episode ({task: bytes}, envs' recorder)."""
    to_device, task = HostToDevice(agent.bins.device), torch.as_tensor(env.task_ids, device=agent.bins.device)
    if record:
        env.record_videos()
    obs = to_device(env.reset(seed=env_seeds(seed, env.task_ids, 1))[0])
    finished = [[] for _ in range(env.num_envs)]
    while min(len(f) for f in finished) < episodes:
        obs, _, _, _, infos = env.step(agent.act(obs, task, explore=False).cpu().numpy())
        obs = to_device(obs)
        if "final_info" in infos:
            info = infos["final_info"]
            for j in np.flatnonzero(info["_score"]):
                if len(finished[j]) < episodes:
                    finished[j].append((info["episode_return"][j], info["score"][j], info["success"][j]))
    rows = []
    for i in np.unique(env.task_ids):
        name, spec = env.task_names[i], envs.TASKS[env.task_names[i]]
        ret, score, success = np.mean([e for j in np.flatnonzero(env.task_ids == i) for e in finished[j]], 0)
        success = success if spec.has_success else float("nan")
        rows.append(dict(task=name, suite=spec.suite, episode_return=ret, score=score, success=success))
    return rows, env.pop_videos()


def evaluate(run: Run) -> None:
    """Every rank evaluates its own tasks (and records them with --capture-video, every --video-every-th time);
    rank 0 writes the rows and videos of all, then the representation metrics on the probe states."""
    args, dist, step = run.args, run.dist, run.counters["global_step"]
    evaluations = run.counters.get("evaluations", 0)
    run.counters["evaluations"] = evaluations + 1
    record = args.capture_video and evaluations % args.video_every == 0
    seed = args.seed + EVAL_SEED_OFFSET + step
    results = gather_to_main(run_episodes(run.agent, run.eval_env, args.eval_episodes, seed, record), dist)
    if run.probe is None and run.buffer is not None and step >= run.learning_starts:
        run.probe = draw_probe(run)
    run.last_eval_step = step
    if not dist.is_main:
        return
    rows, videos = results if dist.world_size == 1 else ([], {})
    for part_rows, part_videos in results if dist.world_size > 1 else ():  # each rank's tasks
        rows, videos = rows + part_rows, videos | part_videos
    rows.sort(key=lambda r: run.tasks.index(r["task"]))  # the task list's order, as a single process has them
    log_videos(run, step, videos)
    wall = round(run.elapsed0 + time.time() - run.start_time, 2)
    for row in rows:
        run.eval_log.write(dict(step=step, wallclock_s=wall, **row))
        run.writer.add_scalar(f"eval/score/{row['task']}", row["score"], step)
        run.writer.add_scalar(f"eval/return/{row['task']}", row["episode_return"], step)
    for suite in sorted({r["suite"] for r in rows}):
        suite_score = np.mean([r["score"] for r in rows if r["suite"] == suite])
        run.writer.add_scalar(f"eval/suite_score/{suite}", suite_score, step)
    run.avg_score = float(np.mean([r["score"] for r in rows]))
    run.writer.add_scalar("eval/avg_score", run.avg_score, step)
    if run.bar is not None:
        run.bar.set_postfix(score=f"{run.avg_score:.3f}")
    if run.probe is not None and not args.eval_only:
        metrics, run.features = run.agent.probe_metrics(run.probe["obs"], run.probe["task"])
        run.train_log.write(dict(step=step, wallclock_s=wall, **metrics))
        for k, v in metrics.items():
            run.writer.add_scalar(f"repr/{k}", v, step)


def draw_probe(run: Run) -> dict[str, torch.Tensor]:
    """The probe states, drawn once: each rank's from its own tasks' replay; rank 0 keeps every rank's, by task
    id as a single process draws them (the other ranks keep theirs, only to know the probe is drawn)."""
    probe = run.buffer.probe(run.args.probe_size, run.args.seed + run.dist.rank)
    parts = gather_to_main({k: v.cpu() for k, v in probe.items()}, run.dist)
    if run.dist.world_size == 1 or not run.dist.is_main:
        return probe
    whole = {k: torch.cat([part[k] for part in parts]) for k in probe}
    order = torch.argsort(whole["task"], stable=True)
    return {k: v[order].to(run.device) for k, v in whole.items()}


# ----------------------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------------------

# the first eight as in mrq_multitask.py's train.csv; the metric columns fill the one row per evaluation
LOG_COLUMNS = ["step", "wallclock_s", "sps", "avg_score", "updates", "value_loss", "policy_loss", "q_mean"]
LOG_COLUMNS += ["policy_scale", "target_mean", "critic_grad_norm"]
TRAIN_COLUMNS = LOG_COLUMNS + METRIC_COLUMNS
EVAL_COLUMNS = ["step", "wallclock_s", "task", "suite", "episode_return", "score", "success"]


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    run = setup(args)
    if args.eval_only:
        evaluate(run)
        return teardown(run)
    agent, buffer, env, c = run.agent, run.buffer, run.train_env, run.counters
    if c["global_step"] == 0 and run.eval_every > 0:  # --eval-every 0: only at the end, as mrq_multitask.py
        evaluate(run)
    env_tasks, action_masks = torch.as_tensor(env.task_ids, device=run.device), env.action_masks[env.task_ids]
    obs, _ = env.reset(seed=env_seeds(args.seed + c["global_step"], env.task_ids, args.envs_per_task))
    obs = run.to_device(obs)  # each step's observations go to the device once, for acting and the replay
    while c["global_step"] < args.total_timesteps:
        if c["global_step"] < run.learning_starts:
            action = np.random.uniform(-1.0, 1.0, (env.num_envs, envs.MAX_ACTION_DIM)).astype(np.float32)
        else:
            action = agent.act(obs, env_tasks, explore=True).cpu().numpy()
        next_obs, reward, terminated, truncated, infos = env.step(action)
        if "final_info" in infos:
            info = infos["final_info"]
            run.train_scores += [float(info["score"][j]) for j in np.flatnonzero(info["_score"])]
        buffer.add(obs, action * action_masks, reward, terminated, truncated, infos.get("final_obs"))
        obs = run.to_device(next_obs)
        c["global_step"] += run.num_envs  # every rank counts the steps of all ranks' envs
        run.bar.update(run.num_envs)
        for _ in range(updates_due(run)):
            batch = buffer.sample(args.batch_size // run.dist.world_size)  # this rank's share of the batch
            accumulate(run.sums, agent.update(batch))
        if due(run, "log"):
            log_train(run)
        if due(run, "eval"):
            evaluate(run)
        if c["global_step"] < args.total_timesteps and due(run, "save"):
            save(run)
    if run.last_eval_step != c["global_step"]:
        evaluate(run)
    save(run)
    teardown(run)


def updates_due(run: Run) -> int:
    """The updates this env step brings: --utd per env step of all ranks' envs, fractions carried on."""
    c, count = run.counters, 0
    if c["global_step"] >= run.learning_starts:
        c["update_tokens"] += run.num_envs * run.args.utd
        while c["update_tokens"] >= 1.0:
            c["update_tokens"] -= 1.0
            count += 1
    return count


def accumulate(sums: dict, metrics: dict[str, torch.Tensor]) -> None:
    """Adds an update's metrics to (sum, count) pairs on the device (read back only when a row is logged); a
    copy first: under --cudagraphs the metrics are the graph's outputs, rewritten by the next update."""
    for k, v in metrics.items():
        sums[k] = (sums[k][0] + v, sums[k][1] + 1) if k in sums else (v.clone(), 1)


def due(run: Run, event: str) -> bool:
    """Whether the step has reached the next log / eval / save step; if so, that moves on."""
    c, every = run.counters, dict(log=run.args.log_every, eval=run.eval_every, save=run.save_every)[event]
    if c["global_step"] < c[f"next_{event}"]:
        return False
    c[f"next_{event}"] = next_multiple(c["global_step"], every)
    return True


def next_multiple(step: int, every: int) -> float:
    """The first multiple of `every` after `step` (never, for every = 0)."""
    return (step // every + 1) * every if every > 0 else math.inf


def log_train(run: Run) -> None:
    """A train.csv row: the means of the update metrics since the last row (over the ranks, in one collective)."""
    step = run.counters["global_step"]
    sps = (step - run.log_step) / max(time.time() - run.log_time, 1e-9)
    run.log_time, run.log_step = time.time(), step
    means = torch.stack([total / n for total, n in run.sums.values()]) if run.sums else None
    if means is not None and run.dist.world_size > 1:
        tdist.all_reduce(means)
        means /= run.dist.world_size
    values = dict(zip(run.sums, means.tolist() if run.sums else [], strict=True))
    train_scores, run.sums, run.train_scores = run.train_scores, {}, []
    if not run.dist.is_main:
        return
    score = float(np.mean(train_scores)) if train_scores else float("nan")
    wall = round(run.elapsed0 + time.time() - run.start_time, 2)
    row = dict(step=step, wallclock_s=wall, sps=round(sps, 1), avg_score=score, updates=run.agent.num_updates)
    row["policy_scale"] = run.agent.q_scale.item()
    row.update({k: values.get(k, float("nan")) for k in LOG_COLUMNS if k not in row})
    run.train_log.write(row)
    for k in LOG_COLUMNS[2:]:
        if not math.isnan(row[k]):
            group = "losses" if k.endswith(("loss", "norm")) else "charts"
            run.writer.add_scalar(f"{group}/{k}", row[k], step)
    run.bar.set_postfix(sps=f"{sps:.0f}", score=f"{run.avg_score:.3f}")


class CSVLog:
    """Append-only CSV with a fixed header; every row is flushed so a killed run keeps it."""

    def __init__(self, path: Path, columns: list[str]):
        new = not path.exists() or path.stat().st_size == 0
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=columns)
        if new:
            self.writer.writeheader()

    def write(self, row: dict) -> None:
        self.writer.writerow({k: "" if isinstance(v, float) and math.isnan(v) else v for k, v in row.items()})
        self.file.flush()


# ==============================================================================================================
# Running it: checkpoints, torchrun, CUDA graphs, validation (a reader may skip this part)
# ==============================================================================================================


@dataclass
class Run:
    """Everything the training loop touches: `setup` builds it, `teardown` closes it."""

    args: Args
    dist: Dist
    tasks: list[str]
    device: torch.device
    num_envs: int  # over all ranks: what a single process steps
    info: dict  # config.json's "resolved": the sizes, widths and counts the run derived from its flags
    vision: typing.Any = None  # --obs rgb: the frozen envs.VisionEncoder
    config: dict = None  # what a checkpoint must match (CONFIG_KEYS, and RESUME_KEYS to resume)
    agent: TD3Agent = None
    train_env: typing.Any = None
    eval_env: typing.Any = None
    buffer: ReplayBuffer | None = None
    counters: dict = None  # global_step, update_tokens, next log / eval / save steps, elapsed, evaluations
    learning_starts: int = 0
    eval_every: int = 0
    save_every: int = 0
    to_device: HostToDevice = None
    run_dir: Path = None
    writer: typing.Any = None  # rank 0: TensorBoard and the CSV logs
    eval_log: CSVLog = None
    train_log: CSVLog = None
    bar: typing.Any = None  # the progress bar (shown by rank 0)
    probe: dict | None = None  # the fixed probe states {"obs", "task"}, drawn at the first eval after seeding
    features: dict | None = None  # their features at the latest evaluation (--save-features)
    sums: dict = dataclasses.field(default_factory=dict)  # update metrics since the last train.csv row
    train_scores: list = dataclasses.field(default_factory=list)  # episode scores since the last row
    avg_score: float = float("nan")  # of the latest evaluation (rank 0)
    last_eval_step: int | None = None
    start_time: float = 0.0
    elapsed0: float = 0.0  # seconds the run had taken before a resume
    log_time: float = 0.0
    log_step: int = 0


def setup(args: Args) -> Run:
    """Checks every input and builds the run on each rank before it joins torchrun's process group: a bad input
    stops every rank alike, in one line with exit 2, and no rank waits in a collective for one that failed."""
    dist = Dist.from_env()
    try:  # the input checks, envs.NotAvailableError (missing weights or vectors), a checkpoint that does not fit
        run, ckpt = plan(args, dist)
        build(run, ckpt)
    except ValueError as e:
        fail(str(e))
    join(dist, run.device, args.dist_timeout)
    open_outputs(run)
    return run


def plan(args: Args, dist: Dist) -> tuple[Run, dict | None]:
    """The tasks, device, checkpoint, vision encoder, replay size and task embeddings of the run, each checked."""
    tasks = validate(args, dist.world_size)
    device = torch.device("cpu")
    if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()):
        device = torch.device("cuda" if dist.world_size == 1 else f"cuda:{dist.local_rank}")
        if dist.world_size > 1:
            torch.cuda.set_device(device)
    run = Run(args, dist, tasks, device, len(tasks) * args.envs_per_task, {})
    ckpt = read_checkpoint(args, dist) if args.checkpoint else None
    resuming = ckpt is not None and not (args.finetune or args.eval_only)
    if args.obs == "rgb":  # missing weights: envs.NotAvailableError with its one line
        dtype = torch.bfloat16 if device.type == "cuda" and args.vision_bf16 else None
        run.vision = envs.VisionEncoder(args.vision_model, device=device, dtype=dtype)
    feature_dim = run.vision.feature_dim * args.frame_stack if run.vision else 0
    obs_dim = max(envs.TASKS[t].obs_dim for t in tasks)  # the buffer stores the mixture's widest task
    action_dim = max(envs.TASKS[t].action_dim for t in tasks)
    run.info = dict(tasks=tasks, num_envs=run.num_envs, world_size=dist.world_size, device=str(device))
    run.info.update(buffer_size=None, buffer_records_per_env=None, buffer_bytes=0, buffer_obs_dim=obs_dim)
    run.info.update(buffer_action_dim=action_dim, buffer_feature_dim=feature_dim)
    run.info.update(buffer_bytes_per_record=ReplayBuffer.nbytes(1, 1, obs_dim, action_dim, feature_dim))
    if not args.eval_only:  # sized and checked before any env is built or stepped
        plan_buffer(run, ckpt["config"]["buffer_size"] if resuming else None)
    run.task_embeddings = envs.task_embeddings(tasks, args.embedding)  # once (CLIP runs a model)
    task_dim = run.task_embeddings.shape[1]
    run.config = dict(tasks=tasks, model_size=args.model_size, distributional=args.distributional)
    run.config.update(obs=args.obs)
    run.config.update(embedding=args.embedding, task_dim=task_dim, q_horizon=args.q_horizon)
    run.config.update(envs_per_task=args.envs_per_task, buffer_size=run.info["buffer_size"])
    run.config.update(frame_stack=args.frame_stack, vision_dim=run.vision.feature_dim if run.vision else 0)
    if ckpt is not None:
        check_checkpoint(ckpt, args.checkpoint, run.config, resuming)
    if args.track and dist.is_main:
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise ValueError("--track needs Weights & Biases: pip install wandb") from None
    return run, ckpt


def plan_buffer(run: Run, saved_steps: int | None) -> None:
    """The replay's capacity (env steps over all envs; a resume keeps its own) and ring size, printed; refused if
    the device cannot hold it."""
    args, info, dist = run.args, run.info, run.dist
    lengths = [envs.TASKS[t].episode_length for t in run.tasks]
    one_episode_each = run.num_envs * max(lengths)  # a ring never overwrites the episode it is collecting
    if args.buffer_size is not None and args.buffer_size < one_episode_each:
        raise ValueError(f"--buffer-size must hold one longest episode per env: >= {one_episode_each:,}")
    default = max(min(args.total_timesteps, DEFAULT_BUFFER_STEPS), one_episode_each)
    steps = args.buffer_size or saved_steps or default
    per_env = -(-steps // run.num_envs)
    records = per_env + -(-per_env // min(lengths)) + 1  # its steps and the final records of their episodes
    if run.num_envs * records >= 2**31:  # int32 cumulative sums index the records
        raise ValueError(f"--buffer-size must be below {2**31 - 2 * run.num_envs:,} steps, got {steps:,}")
    # each rank's buffer holds its own envs' rings, of the single-process size
    local_envs = len(envs.shard_tasks(len(run.tasks), dist.rank, dist.world_size)) * args.envs_per_task
    widths = info["buffer_obs_dim"], info["buffer_action_dim"], info["buffer_feature_dim"]
    nbytes = ReplayBuffer.nbytes(local_envs, records, *widths)
    info.update(buffer_size=steps, buffer_records_per_env=records, buffer_bytes=nbytes)
    if dist.is_main:
        width = f"obs {widths[0]}" + (f" + features {widths[2]}" if widths[2] else "")
        print(
            f"replay {'buffer' if dist.world_size == 1 else 'per rank'}: {steps * local_envs // run.num_envs:,} "
            f"steps ({local_envs} envs x {records:,} records, {width}, action {widths[1]}) = {nbytes:,} bytes "
            f"({nbytes / 2**30:.2f} GiB) on {run.device}; {info['buffer_bytes_per_record']:,} bytes per record"
        )
    need, free = nbytes + local_envs * records * ReplayBuffer.SAMPLING_BYTES, free_memory(run.device)
    if free is not None and need > FREE_MEMORY_SHARE * free:
        raise ValueError(
            f"the replay buffer needs {need:,} bytes with its sampling workspace, {run.device} has "
            f"{free:,} free ({FREE_MEMORY_SHARE:.0%} may go to it): lower --buffer-size ({steps:,})"
        )


def build(run: Run, ckpt: dict | None) -> None:
    """The envs, the agent and its replay, and what the checkpoint restores; seeded as a single process is."""
    args, dist, device, info = run.args, run.dist, run.device, run.info
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    # the envs' own embeddings are never read (onehot costs nothing); each rank builds its own tasks' envs
    shard = dict(encoder="onehot", rank=dist.rank, world_size=dist.world_size)
    shard.update(obs=args.obs, vision=run.vision, frame_stack=args.frame_stack)
    if not args.eval_only:
        run.train_env = envs.make_multitask_env(run.tasks, args.seed, args.envs_per_task, **shard)
    run.eval_env = envs.make_multitask_env(run.tasks, args.seed + EVAL_SEED_OFFSET, **shard)
    if args.obs == "rgb" or args.capture_video:  # a domain without a renderer fails here, in one line
        run.eval_env.reset(seed=args.seed)
        run.eval_env.render_rgb(envs.RENDER_SIZE)
    torch.set_float32_matmul_precision(args.matmul_precision)
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    longest = max(envs.TASKS[t].episode_length for t in run.tasks)
    starts = SEEDING_ROUNDS * run.num_envs * longest if args.learning_starts is None else args.learning_starts
    run.learning_starts = max(starts, run.num_envs * (args.q_horizon + 2))  # every ring holds a full window
    run.eval_every = 10_000 * run.num_envs if args.eval_every is None else args.eval_every
    default_save = 5 * (run.eval_every or 10_000 * run.num_envs)
    run.save_every = default_save if args.save_every is None else args.save_every
    tables = run.task_embeddings, run.eval_env.action_masks, run.eval_env.discounts
    obs_width = envs.MAX_OBS_DIM + info["buffer_feature_dim"]
    run.agent = TD3Agent(tables, args, MODEL_SIZES[args.model_size], device, dist, obs_width)
    if dist.rank:  # the same networks on every rank; then each rank a random stream of its own
        random.seed(args.seed + dist.rank)
        np.random.seed(args.seed + dist.rank)
        torch.manual_seed(args.seed + dist.rank)
    run.counters = dict(global_step=0, update_tokens=0.0, next_log=args.log_every, elapsed=0.0)
    run.counters.update(
        next_eval=run.eval_every or math.inf, next_save=run.save_every or math.inf
    )  # 0: never
    if not args.eval_only:
        env, widths = run.train_env, (info["buffer_obs_dim"], info["buffer_action_dim"])
        sizes = env.num_envs, info["buffer_records_per_env"], args.q_horizon, env.task_ids, *widths
        run.buffer = ReplayBuffer(*sizes, args.sampling, device, info["buffer_feature_dim"])
    if ckpt is not None and not (args.finetune or args.eval_only):  # a resume, from this rank's own file
        run.counters = resume(ckpt, run.agent, run.buffer)
        run.probe = None if ckpt["probe"] is None else {k: v.to(device) for k, v in ckpt["probe"].items()}
    elif ckpt is not None:  # task embeddings are inputs: new tasks need no new weights
        run.agent.load_networks(ckpt["networks"])
        run.counters["global_step"] = ckpt["counters"]["global_step"] if args.eval_only else 0
    describe(run)


def describe(run: Run) -> None:
    """config.json's sizes and counts; rank 0 prints the embedding, the parameter counts and the vision encoder."""
    args, v, info, size = run.args, run.vision, run.info, MODEL_SIZES[run.args.model_size]
    actor, critic = (sum(p.numel() for p in m.parameters()) for m in (run.agent.actor, run.agent.critic))
    task_dim, feature_dim = run.config["task_dim"], info["buffer_feature_dim"]
    mrq = mrq_param_count(args.model_size, task_dim, feature_dim)
    info.update(learning_starts=run.learning_starts, eval_every=run.eval_every, save_every=run.save_every)
    info.update(embedding=args.embedding, task_dim=task_dim, **size, td3_params=actor + critic)
    info.update(mrq_params=mrq, network_obs_dim=envs.MAX_OBS_DIM + feature_dim, obs=args.obs)
    info.update(
        vision_model=v and v.name, vision_params=v and v.num_parameters, frame_stack=v and args.frame_stack
    )
    info.update(vision_feature_dim=v and v.feature_dim)
    if not run.dist.is_main:
        return
    print(f"task embedding: {args.embedding} ({task_dim}-d)")
    features = f", features {feature_dim}" if feature_dim else ""
    print(
        f"params ({args.model_size}, task_dim {task_dim}{features}): td3 {actor + critic:,} (actor {actor:,} + "
        f"{size['num_q']} critics {critic:,}) | mrq {mrq:,}"
    )
    if v is not None:
        print(
            f"vision encoder: {v.name} ({v.num_parameters:,} params, {v.feature_dim}-d features x "
            f"{args.frame_stack} frames, frozen, on {run.device}{', bf16 autocast' if v.autocast else ''})"
        )


def open_outputs(run: Run) -> None:
    """The run dir (the same on every rank) and the progress bar; on rank 0 config.json, TensorBoard, wandb and
    the CSV logs."""
    args, dist = run.args, run.dist
    resuming = bool(args.checkpoint) and not (args.finetune or args.eval_only)
    label = run.tasks[0] if len(run.tasks) == 1 else f"{len(run.tasks)}tasks"
    label = label if args.tasks else args.suite
    name = broadcast_object(f"{args.exp_name}__{label}__{args.seed}__{int(time.time())}", dist)
    run.run_dir = Path("runs") / name
    if args.run_dir or resuming:
        run.run_dir = Path(args.run_dir) if args.run_dir else Path(args.checkpoint).resolve().parent.parent
    run.info.update(run_dir=str(run.run_dir), resumed_from=args.checkpoint if resuming else None)
    run.to_device = HostToDevice(run.device)
    run.start_time, run.elapsed0 = time.time(), run.counters["elapsed"]
    run.log_time, run.log_step = time.time(), run.counters["global_step"]
    if not args.eval_only:
        from tqdm import tqdm

        initial = min(run.counters["global_step"], args.total_timesteps)
        bar = dict(unit="step", dynamic_ncols=True, disable=not dist.is_main)
        run.bar = tqdm(total=args.total_timesteps, initial=initial, **bar)
    if not dist.is_main:
        return
    meta = dict(args=asdict(args), resolved=run.info, versions=package_versions(), git_commit=git_commit())
    run.run_dir.mkdir(parents=True, exist_ok=True)
    (run.run_dir / "config.json").write_text(json.dumps(meta, indent=2, default=str))
    from torch.utils.tensorboard import SummaryWriter  # slow import, after input checks

    if args.track:
        import wandb

        folder = str(run.run_dir)
        wandb.init(
            project=args.wandb_project, name=run.run_dir.name, config=meta, sync_tensorboard=True, dir=folder
        )
    run.writer = SummaryWriter(str(run.run_dir))
    if args.capture_video and not tensorboard_video_support():
        print(
            "--capture-video: MP4s under videos/ only; TensorBoard's add_video needs moviepy 1.x "
            "(pip install moviepy==1.0.3), so no videos go to TensorBoard"
        )
    run.eval_log = CSVLog(run.run_dir / "eval.csv", EVAL_COLUMNS)
    run.train_log = None if args.eval_only else CSVLog(run.run_dir / "train.csv", TRAIN_COLUMNS)


def teardown(run: Run) -> None:
    """Closes the envs and logs; rank 0 writes features.npz (--save-features) and prints the final line."""
    args, dist = run.args, run.dist
    for item in (run.train_env, run.eval_env, run.bar):
        if item is not None:
            item.close()
    if dist.is_main and args.save_features and not args.eval_only:
        if run.features is None:
            print("--save-features: no probe set yet (the run ended in the seeding phase); nothing written")
        else:
            arrays = {k: v.float().cpu().numpy() for k, v in run.features.items()}
            task_ids, names = run.probe["task"].cpu().numpy().astype(np.int64), np.array(run.tasks, dtype=str)
            np.savez(run.run_dir / "features.npz", **arrays, task_ids=task_ids, task_names=names)
    if dist.is_main:
        run.writer.close()
        if args.track:
            import wandb

            wandb.finish()
        print(f"final: step={run.counters['global_step']} avg_score={run.avg_score:.3f}")
    if dist.world_size > 1:
        tdist.destroy_process_group()


def log_videos(run: Run, step: int, videos: dict[str, bytes]) -> None:
    """Rank 0 writes videos/<task>/step_N.mp4 of every rank's recorded tasks, and logs them to TensorBoard, wandb."""
    videos = dict(sorted(videos.items(), key=lambda item: run.tasks.index(item[0])))
    for name, path in envs.write_videos(run.run_dir / "videos", step, videos).items():
        if tensorboard_video_support():  # read back: the MP4 is what every rank sent; (N, T, C, H, W)
            import imageio

            clip = np.stack(imageio.mimread(str(path), format="FFMPEG", memtest=False))
            run.writer.add_video(f"videos/{name}", clip.transpose(0, 3, 1, 2)[None], step, fps=envs.VIDEO_FPS)
        if run.args.track:
            import wandb

            wandb.log({f"videos/{name}": wandb.Video(str(path), format="mp4"), "global_step": step})


def tensorboard_video_support() -> bool:
    """SummaryWriter.add_video imports `moviepy.editor`, which only moviepy 1.x has (torch prints and skips)."""
    import importlib.util

    try:
        return all(importlib.util.find_spec(m) is not None for m in ("moviepy", "moviepy.editor"))
    except (ImportError, ValueError):
        return False


# --- checkpoints ------------------------------------------------------------------------------------------

# must match to load networks (the observation keys set the networks' input width); RESUME_KEYS also to resume
CONFIG_KEYS = ("model_size", "distributional", "embedding", "task_dim", "obs", "frame_stack", "vision_dim")
CONFIG_DEFAULTS = {"obs": "state", "frame_stack": 1, "vision_dim": 0}  # of checkpoints written before --obs
RESUME_KEYS = ("tasks", "q_horizon", "envs_per_task", "buffer_size")


def rng_state() -> dict:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    return state | ({"cuda": torch.cuda.get_rng_state_all()} if torch.cuda.is_available() else {})


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def checkpoint_state(config: dict, agent: TD3Agent, counters: dict, probe: dict | None = None) -> dict:
    """What step_N.pt holds: networks, optimizers, scale, counters, this process's RNG states, the probe."""
    state = dict(world_size=agent.dist.world_size, config=config, networks=agent.networks_state())
    state["optimizers"] = {"actor": agent.actor_opt.state_dict(), "critic": agent.critic_opt.state_dict()}
    state.update(q_scale=agent.q_scale.clone(), num_updates=agent.num_updates)
    state.update(member_rng=agent.member_gen.get_state())
    probe = None if probe is None else {k: v.cpu() for k, v in probe.items()}
    return state | dict(counters=dict(counters), rng=rng_state(), probe=probe)


def save(run: Run) -> None:
    """Rank 0 writes step_N.pt (no replay) and latest.pt (with its replay); rank r > 0 writes latest.rank{r}.pt
    beside it, with its own replay and RNG states and the same agent state (nothing is gathered)."""
    run.counters["elapsed"] = run.elapsed0 + time.time() - run.start_time
    state = checkpoint_state(run.config, run.agent, run.counters, run.probe)
    folder = run.run_dir / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    if run.dist.is_main:
        atomic_save(state, folder / f"step_{run.counters['global_step']}.pt")
    latest = "latest.pt" if run.dist.is_main else f"latest.rank{run.dist.rank}.pt"
    atomic_save({**state, "buffer": run.buffer.state_dict()}, folder / latest)


def atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    """The checkpoint's contents; a missing, truncated or foreign file is a ValueError."""
    if not Path(path).is_file():
        raise ValueError(f"checkpoint '{path}' does not exist")
    try:  # memory-mapped: evaluating or finetuning never reads latest.pt's replay buffer
        state = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
        state["config"], state["networks"]
    except Exception as e:  # a truncated or foreign file
        raise ValueError(
            f"cannot read '{path}' as a td3_multitask.py checkpoint: {type(e).__name__}"
        ) from None
    return state


def read_checkpoint(args: Args, dist: Dist) -> dict:
    """The checkpoint this rank starts from: --checkpoint, or to resume under torchrun on rank r > 0 the
    latest.rank{r}.pt beside it (its replay and RNG states), which must be of the same run and step."""
    state = load_checkpoint(args.checkpoint)
    if args.finetune or args.eval_only:
        return state
    world = state.get("world_size", 1)  # checkpoints from before torchrun support: one process
    if world != dist.world_size:
        launch = f"torchrun --nproc-per-node {world}" + (" or no torchrun" if world == 1 else "")
        raise ValueError(
            f"checkpoint '{args.checkpoint}' was written by {world} process(es), this run has "
            f"{dist.world_size}: resume with {launch}, or use --finetune / --eval-only"
        )
    path = Path(args.checkpoint).with_name(f"{Path(args.checkpoint).stem}.rank{dist.rank}.pt")
    if dist.rank == 0:
        return state
    if not path.is_file():
        raise ValueError(f"rank {dist.rank} resumes from its own '{path}', which does not exist")
    own = load_checkpoint(path)
    if (own.get("world_size"), own["counters"]["global_step"]) != (world, state["counters"]["global_step"]):
        raise ValueError(
            f"'{path}' (step {own['counters']['global_step']}, world size {own.get('world_size')}) "
            f"is not of the run of '{args.checkpoint}' (step {state['counters']['global_step']})"
        )
    return own


def check_checkpoint(state: dict, path: str, config: dict, resuming: bool) -> None:
    """The checkpoint must fit this run's networks (and its tasks, envs and buffer, to resume)."""
    for key in CONFIG_KEYS + (RESUME_KEYS if resuming else ()):
        theirs, mine = (c.get(key, CONFIG_DEFAULTS.get(key)) for c in (state["config"], config))
        if theirs != mine:
            flag = dict(task_dim="--embedding", vision_dim="--vision-model").get(
                key, f"--{key.replace('_', '-')}"
            )
            hint = "resume with the same --tasks, or use --finetune" if key == "tasks" else f"pass its {flag}"
            raise ValueError(
                f"checkpoint '{path}' was made with {key}={theirs}; this run has {key}={mine} ({hint})"
            )
    if resuming and "buffer" not in state:
        raise ValueError(
            f"checkpoint '{path}' holds no replay buffer (only latest.pt does): resume from latest.pt, "
            "or use --finetune / --eval-only"
        )


def resume(state: dict, agent: TD3Agent, buffer: ReplayBuffer) -> dict:
    """Restores what checkpoint_state saved and the replay of latest.pt (or this rank's latest.rank{r}.pt), so
    the run continues as if uninterrupted; returns the step counters."""
    agent.load_networks(state["networks"])
    for opt, name in ((agent.actor_opt, "actor"), (agent.critic_opt, "critic")):
        opt.load_state_dict(state["optimizers"][name])
        for group in opt.param_groups:  # loading adopts the saved flag: this run's --cudagraphs decides
            group["capturable"] = bool(agent.args.cudagraphs)
    agent.q_scale.copy_(state["q_scale"])
    agent.num_updates = state["num_updates"]
    if "member_rng" in state:  # not in checkpoints written before the members had their own generator
        agent.member_gen.set_state(state["member_rng"])
    buffer.load_state_dict(state["buffer"])
    buffer.close_episodes()  # the envs restart their episodes
    set_rng_state(state["rng"])
    return dict(state["counters"])


def package_versions() -> dict:
    def version(name):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    names = ("torch", "numpy", "gymnasium", "mujoco", "dm-control", "metaworld", "tyro")
    return {"python": platform.python_version()} | {name: version(name) for name in names}


def git_commit() -> str | None:
    try:
        cmd, folder = ["git", "rev-parse", "HEAD"], Path(__file__).parent
        out = subprocess.run(cmd, cwd=folder, capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


# --- torchrun ---------------------------------------------------------------------------------------------


@dataclass
class Dist:
    """This process's place in a torchrun job, read from torchrun's environment (rank 0 of 1 without it)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    group: typing.Any = None  # the gloo group of the object collectives (rows, videos, probe), once joined

    @classmethod
    def from_env(cls) -> Dist:
        env = os.environ
        return cls(int(env.get("RANK", 0)), int(env.get("WORLD_SIZE", 1)), int(env.get("LOCAL_RANK", 0)))

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def join(dist: Dist, device: torch.device, timeout_s: float) -> None:
    """Joins the torchrun job: NCCL on CUDA, gloo on CPU; a hung rank fails the job after `timeout_s`."""
    if dist.world_size > 1:
        timeout, cuda = timedelta(seconds=timeout_s), device.type == "cuda"
        tdist.init_process_group(backend="nccl" if cuda else "gloo", timeout=timeout)
        dist.group = tdist.new_group(backend="gloo", timeout=timeout) if cuda else tdist.group.WORLD


@torch.compiler.disable  # dynamo breaks the compiled update around the collective
def all_reduce_mean(params: list[torch.Tensor], dist: Dist) -> None:
    """The ranks' mean gradient in place, in one flat all-reduce (a missing gradient counts as zeros)."""
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    flat = torch.cat([p.grad.flatten() for p in params])
    tdist.all_reduce(flat)
    flat /= dist.world_size
    for p, g in zip(params, flat.split([p.numel() for p in params]), strict=True):
        p.grad.copy_(g.view_as(p))


@torch.compiler.disable
def all_ranks(x: torch.Tensor, dist: Dist) -> torch.Tensor:
    """Every rank's x (the same shape on all) concatenated along dim 0 in rank order."""
    out = x.new_empty((dist.world_size * x.shape[0], *x.shape[1:]))
    tdist.all_gather_single(out, x.contiguous())  # all_gather_into_tensor's name since torch 2.13
    return out


def gather_to_main(obj, dist: Dist):
    """A list of every rank's `obj` on rank 0 (None elsewhere); `obj` itself in a single process."""
    if dist.world_size == 1:
        return obj
    out = [None] * dist.world_size if dist.is_main else None
    tdist.gather_object(obj, out, dst=0, group=dist.group)
    return out


def broadcast_object(obj, dist: Dist):
    """Rank 0's `obj` on every rank (the default run dir's name)."""
    box = [obj]
    if dist.world_size > 1:
        tdist.broadcast_object_list(box, src=0, group=dist.group)
    return box[0]


def env_seeds(seed: int, task_ids: np.ndarray, envs_per_task: int) -> list[int]:
    """reset() seeds of a vector env that may hold only this rank's share of the envs: each env gets the seed
    it has in the single-process env (gymnasium's reset(seed=s) seeds sub-env j with s + j)."""
    index = np.asarray(task_ids) * envs_per_task + np.arange(len(task_ids)) % envs_per_task
    return (seed + index).tolist()


# --- one GPU: CUDA graphs and the upload of observations ----------------------------------------------------


class CudaGraphed:
    """`fn(*args)` replayed as one CUDA graph per key: the non-tensor arguments and the tensors' shapes and dtypes
    (a dict argument, the replay batch, gives its values).

    The first `warmup` calls of a key run eagerly on a side stream (they create the optimizers' lazy state and the
    cuBLAS workspaces, and compile under --compile); the next call captures fn on static copies of its tensor
    arguments and replays the graph, so it updates as any call; later calls copy their tensors into those static
    inputs and replay. The outputs are the graph's own tensors, overwritten by the next call of the same key. fn
    must update its state in place (a rebound attribute would stay frozen in the graph) and never sync with the
    host. Each graph has a memory pool of its own: graphs that share one could hand one graph's buffers (a
    gradient another capture dropped) to another's outputs; private pools cost memory, not correctness."""

    def __init__(self, fn, warmup: int = 3):
        self.fn, self.warmup = fn, warmup
        self.graphs: dict = {}  # key -> (graph, static input leaves, static outputs)
        self.calls: dict = {}  # key -> eager calls so far

    @staticmethod
    def _leaves(args) -> list:
        return [x for a in args for x in (a.values() if isinstance(a, dict) else (a,))]

    def __call__(self, *args):
        leaves = self._leaves(args)
        key = tuple((x.shape, x.dtype) if isinstance(x, torch.Tensor) else x for x in leaves)
        if key in self.graphs:
            graph, static_leaves, out = self.graphs[key]
            for dst, src in zip(static_leaves, leaves, strict=True):
                if isinstance(dst, torch.Tensor):
                    dst.copy_(src)
            graph.replay()
            return out
        if self.calls.get(key, 0) < self.warmup:
            self.calls[key] = self.calls.get(key, 0) + 1
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                out = self.fn(*args)
            torch.cuda.current_stream().wait_stream(side)
            return out
        static = [{k: v.clone() for k, v in a.items()} if isinstance(a, dict) else a for a in args]
        static = [a.clone() if isinstance(a, torch.Tensor) else a for a in static]
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = self.fn(*static)
        self.graphs[key] = (graph, self._leaves(static), out)
        graph.replay()  # capturing ran nothing: this call's work
        return out


class HostToDevice:
    """The one place host observations go to the device: on CUDA through a pinned host buffer and a non-blocking
    copy, the buffer rewritten only after the previous copy's event; elsewhere a copy (the tensor outlives the
    env's next step). A tensor (the --obs rgb observations) passes through."""

    def __init__(self, device: torch.device):
        self.device, self.pinned, self.copied = device, None, None

    def __call__(self, x) -> torch.Tensor:
        if isinstance(x, torch.Tensor):
            return x
        if self.device.type != "cuda":
            return torch.tensor(x, dtype=torch.float32, device=self.device)
        x = np.asarray(x, dtype=np.float32)
        if self.pinned is None or self.pinned.shape != x.shape:
            self.pinned, self.copied = torch.empty(x.shape, pin_memory=True), torch.cuda.Event()
        else:
            self.copied.synchronize()
        self.pinned.numpy()[...] = x
        out = self.pinned.to(self.device, non_blocking=True)
        self.copied.record()
        return out


# --- validation and the command line ----------------------------------------------------------------------


def validate(args: Args, world_size: int = 1) -> list[str]:
    """The value checks: a ValueError with a one-line message for a bad input; returns the resolved task list."""
    for name in "total_timesteps learning_starts utd eval_every save_every seed".split():
        if (getattr(args, name) or 0) < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    positive = (
        "batch_size buffer_size q_horizon eval_episodes log_every policy_delay probe_size envs_per_task"
    )
    for name in positive.split() + ["frame_stack", "video_every"]:
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not args.dist_timeout > 0:
        raise ValueError(f"--dist-timeout must be > 0, got {args.dist_timeout}")
    if not 0.0 < args.tau <= 1.0:
        raise ValueError(f"--tau must be in (0, 1], got {args.tau}")
    if (args.finetune or args.eval_only) and not args.checkpoint:
        raise ValueError("--finetune and --eval-only need --checkpoint PATH")
    if args.finetune and args.eval_only:
        raise ValueError("choose one of --finetune and --eval-only")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda but CUDA is not available; valid here: auto, cpu")
    if args.cudagraphs and world_size > 1:
        raise ValueError("--cudagraphs runs in one process; under torchrun use --compile")
    if args.cudagraphs and (args.device == "cpu" or not torch.cuda.is_available()):
        raise ValueError("--cudagraphs needs CUDA (this run's device is cpu); on CPU use --compile")
    tasks = envs.resolve_tasks(None if args.tasks else args.suite, args.tasks)
    shortest = min(envs.TASKS[t].episode_length for t in tasks)
    if args.q_horizon > shortest:
        raise ValueError(f"--q-horizon must be <= the shortest episode ({shortest}), got {args.q_horizon}")
    if args.batch_size % world_size:
        raise ValueError(f"--batch-size must divide among the {world_size} processes, got {args.batch_size}")
    envs.shard_tasks(len(tasks), 0, world_size)  # more processes than tasks is a ValueError with its line
    return tasks


def free_memory(device: torch.device) -> int | None:
    """Bytes the device can still allocate (CUDA: free device memory; CPU: MemAvailable); None if unknown."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    try:
        with open("/proc/meminfo") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration):
        return None


def fail(message: str):
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def check_flags(argv: list[str]) -> None:
    """Exits 2 with one line at the first flag or value of argv that Args does not take."""
    hints = typing.get_type_hints(Args)
    kinds = {"--" + f.name.replace("_", "-"): hints[f.name] for f in dataclasses.fields(Args)}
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
    """The command line as Args."""
    argv = list(sys.argv[1:] if argv is None else argv)
    check_flags(argv)
    try:  # tyro prints --help; its errors are the ones check_flags did not foresee
        return tyro.cli(Args, args=argv, console_outputs={"-h", "--help"} & set(argv) != set())
    except SystemExit as e:
        if e.code:
            fail(f"cannot parse the command line '{' '.join(argv)}' (see --help)")
        raise


if __name__ == "__main__":
    main()
