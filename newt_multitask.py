"""Newt: a massively multitask TD-MPC2 world model with MPPI planning, on language-conditioned MMBench mixtures.

Newt (Hansen et al., 2025, "Learning Massively Multitask World Models for Continuous Control") trains one
TD-MPC2 agent (Hansen et al., 2024, "TD-MPC2: Scalable, Robust World Models for Continuous Control") on many
tasks at once. Every network is conditioned on a frozen task embedding e (by default MMBench's own 512-d CLIP
text vector of the task, as Newt; `--embedding`). An encoder maps the padded state to a latent z on a product
of simplices (SimNorm); a latent dynamics model, a reward head and an ensemble of Q-functions are trained
jointly over a `horizon`-step latent rollout; a tanh-Gaussian policy prior is trained on the (detached)
rollout latents. Actions come from MPPI planning in latent space (sequences scored by model rewards plus a
terminal Q), warm-started from the previous step and, on Newt's schedule, constrained towards the policy
prior.

Losses (rho_t = 0.5^t normalised over t = 0..H, B = batch, all terms masked to the task's real action dims):

    z_0 = h(s_0, e),  z_{t+1} = d(z_t, a_t, e),  n_t = h(s_{t+1}, e)                      (n_t without gradient)
    y_t = r_t + gamma_task * min(Q^-_i, Q^-_j)(n_t, a'_t),  a'_t ~ pi(n_t),  {i, j} random target members
    L_model = 20 * sum_t rho_t ||z_{t+1} - n_t||^2  +  0.1 * sum_t rho_t CE(R(z_t, a_t), r_t)
              + 0.1 * (1/num_q) sum_q sum_t rho_t CE(Q_q(z_t, a_t), y_t)                  (two-hot, symlog bins)
    L_pi    = mean_B sum_{t<=H} rho_t (-alpha * H_scaled(pi(z_t)) - Q_avg(z_t, a~_t) / S)
              + prior_coef * mean_B sum_{t<H} rho_t ||a~_t - a_t||^2_mask                   (behaviour prior)
    S <- S + tau * (max(P95 - P5 of Q(z_0), 1) - S);   Q^- <- lerp(Q^-, Q, tau)

Default hyperparameters (source: nicklashansen/newt `tdmpc2/config.py`, `common/__init__.py`):

| group    | setting                                                       | value                      |
|----------|---------------------------------------------------------------|----------------------------|
| model    | size (S/B/L/XL: MODEL_SIZES); ScaleMRL runs end up at B       | base                       |
| model    | task embedding: MMBench's CLIP text vectors (tasks.json)      | mmbench, 512-d             |
| model    | num_bins, vmin, vmax (symlog space); simnorm group            | 101, -10, 10; 8            |
| model    | Q dropout (TD-MPC2: 0.01, Newt: none)                         | 0.0                        |
| update   | batch, horizon, rho                                           | 1024, 3, 0.5               |
| update   | lr (Adam), encoder lr scale, pi lr (Adam eps 1e-5)            | 3e-4, 0.3, 3e-4            |
| update   | consistency / reward / value coefficients                     | 20, 0.1, 0.1               |
| update   | entropy coef, behaviour-prior coef (online), grad clip, tau   | 1e-4, 1.0, 20, 0.01        |
| update   | running-scale rate (RunningScale uses cfg.tau)                | tau = 0.01                 |
| replay   | capacity (transitions over all envs, capped at the budget)    | 10M                        |
| replay   | sampling (torchrl SliceSampler): episode, then window in it   | episodes                   |
| schedule | utd (updates per env step over all envs)                      | 0.075                      |
| schedule | learning starts (random actions)                              | 5 x num_envs x max_T       |
| schedule | eval every / episodes; checkpoint every                       | 20 x 500 x num_envs / 2; 5 evals |
| MPPI     | iterations, samples (incl. policy), elites, policy trajs      | 6, 512, 64, 24             |
| MPPI     | min/max std, temperature                                      | 0.05, 2.0, 0.5             |
| MPPI     | constrained planning start / final (env steps); pi std        | 2M, 10M; unbiased          |

Replay (as Newt's torchrl buffer): records of T + 1 per episode (the reset observation first), windows of H + 1
records never crossing episodes; `--sampling episodes` (default) draws a stored episode uniformly and then a
window inside it, so a task's share of a batch is proportional to 1 / its episode length (on `--suite mujoco`
reacher, 50 steps, gets 69%); `--sampling windows` is uniform over windows.

Deviations from Newt, all deliberate: the replay keeps whole episodes per env in one ring each (capacity /
num_envs transitions per env, plus the episode being written) instead of one shared ring, stores observations
at the mixture's largest native size and actions at its largest native action size (zero padding restored at
sampling) and keeps task ids and masks per env instead of per record; the episode being written is sampled
too, as one more episode once it holds a window (Newt adds an episode at its end; MR.Q and TD3 here count the
open one, and the three scripts share one rule); actions are stored masked (seeding actions included) so padded
dims never enter a network; `--embedding minilm|clip|onehot` condition on this project's instructions (or a
one-hot) for tasks MMBench has no vector for. Pixels (`--obs rgb`, as Newt's obs=rgb: the frozen DINOv2's CLS
features of a 224 x 224 render, `--frame-stack` k of them stacked per env): the encoder's input is [padded state
(128), features (768 k), e] (Newt: [s, e, f]; the task block last here as in every first layer, the same
function up to a permutation of the weight's columns); every other network sees only latents. The replay
stores the features, never pixels.
"""

from __future__ import annotations

import csv
import dataclasses
import difflib
import importlib.metadata
import importlib.util
import json
import math
import os
import random
import signal
import subprocess
import sys
import time
import typing
from collections import deque
from dataclasses import asdict, dataclass
from datetime import timedelta
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import torch.distributed as torch_dist
import torch.nn as nn
import torch.nn.functional as F
import tyro

import envs


@dataclass
class Args:
    exp_name: str = "newt_multitask"
    """name of the experiment (prefix of the default run dir)"""
    suite: Literal[envs.SUITE_NAMES] = "dmcontrol"
    """MMBench suite, or mixture of suites (soup: the 200 training tasks), to train on"""
    tasks: list[str] | None = None
    """explicit task list; overrides --suite; one task = a single-task run"""
    obs: Literal["state", "rgb"] = "state"
    """what the networks observe: the padded state, or rgb (as Newt: state and frozen DINOv2 features)"""
    vision_model: str = envs.VISION_MODEL
    """--obs rgb: the frozen image encoder, a model in the local Hugging Face cache or a folder (no fetch)"""
    frame_stack: int = 1
    """--obs rgb: feature vectors stacked per env, oldest first (Newt stacks DINOv2 features, not frames; 1 as Newt)"""
    vision_bf16: bool = False
    """--obs rgb: run the frozen encoder under bf16 autocast (CUDA only; Newt runs it in float32)"""
    capture_video: bool = False
    """record one evaluation episode per task as runs/<run>/videos/<task>/step_N.mp4 (and to TensorBoard / wandb)"""
    video_every: int = 1
    """with --capture-video: record at every k-th evaluation of this process (the first one always)"""
    embedding: Literal["mmbench", "minilm", "clip", "onehot"] = "mmbench"
    """task vector: MMBench's 512-d CLIP one (as Newt), MiniLM / CLIP ones of the instructions, or one-hot"""
    envs_per_task: int = 1
    """parallel environments per task (Newt: 1)"""
    model_size: Literal["small", "base", "large", "xlarge"] = "base"
    """network widths/depths (MODEL_SIZES: Newt's S/B/L/XL)"""
    utd: float = 0.075
    """gradient updates per environment step, counted over all parallel envs; fractions accumulate"""
    total_timesteps: int = 10_000_000
    """environment steps over all envs"""
    learning_starts: int | None = None
    """env steps (over all envs) of uniform random actions before the first update; default 5 x num_envs x max_T"""
    seed: int = 1
    """seed of python, numpy, torch and the envs"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """training device; auto = CUDA when available"""
    eval_every: int | None = None
    """env steps between evaluations (0 = only at the end); default 20 x 500 x num_envs (Newt)"""
    eval_episodes: int = 2
    """evaluation episodes per task"""
    run_dir: str | None = None
    """output directory; default runs/{exp_name}__{suite or task}__{seed}__{unix time}"""
    checkpoint: str | None = None
    """checkpoint to resume (same tasks), to finetune from (--finetune) or to evaluate (--eval-only)"""
    finetune: bool = False
    """with --checkpoint: load the network weights only and start a fresh run on --tasks"""
    eval_only: bool = False
    """with --checkpoint: evaluate and exit"""
    save_every: int | None = None
    """env steps between checkpoints (the last one is always written); default 5 x eval_every"""
    keep_checkpoints: int = 0
    """checkpoints/step_N.pt files kept, the newest (0: all); latest.pt is always kept"""
    log_every: int = 5000
    """env steps between train.csv / TensorBoard training rows"""
    track: bool = False
    """log to Weights & Biases (needs `pip install wandb`)"""
    wandb_project_name: Annotated[str, tyro.conf.arg(aliases=("--wandb-project",))] = "scalable-mtrl"
    """Weights & Biases project"""
    wandb_entity: str | None = None
    """Weights & Biases entity (team); None: your default"""
    torch_deterministic: bool = True
    """torch.backends.cudnn.deterministic (CUDA convolutions, e.g. the vision encoder's patch embedding)"""
    compile: bool = False
    """torch.compile the whole update (graph breaks at the backward passes) and acting"""
    cudagraphs: bool = False
    """replay the update and acting as CUDA graphs (CUDA, one process; with or without --compile)"""
    bf16: bool = False
    """bf16 autocast of the forward passes in update and acting (weights, gradients, Adam state: float32)"""
    matmul_precision: Literal["highest", "high", "medium"] = "highest"
    """float32 matmul precision: highest = exact fp32; high/medium allow TF32 on CUDA, medium bf16 on CPU"""
    dist_timeout: float = 600.0
    """seconds a process waits for the others in a collective before the whole job fails (torchrun only)"""

    mpc: bool = True
    """act by MPPI planning; --no-mpc acts from the policy prior alone"""
    iterations: int = 6
    """MPPI iterations per acting step"""
    num_samples: int = 512
    """action sequences per env and iteration, policy sequences included"""
    num_elites: int = 64
    """sequences kept to refit the sampling distribution"""
    num_pi_trajs: int = 24
    """sequences drawn from the policy prior (fixed across iterations)"""
    horizon: int = 3
    """planning horizon and length of the training rollout"""
    min_std: float = 0.05
    """lower clamp of the MPPI standard deviation"""
    max_std: float = 2.0
    """upper clamp and initial value of the MPPI standard deviation"""
    temperature: float = 0.5
    """MPPI weights are softmax(temperature * elite values)"""
    constrained_planning: bool = True
    """blend the initial MPPI distribution with the policy prior's (Newt)"""
    constrained_start: int = 2_000_000
    """env step until which the planner starts fully at the policy prior's distribution"""
    constrained_final: int = 10_000_000
    """blend weight decays as max(0, 1 - (step - start) / max(final, 1)) after the start (Newt's divisor)"""

    batch_size: int = 1024
    """windows of horizon+1 records per update"""
    buffer_size: int = 10_000_000
    """replay capacity in transitions over all envs (capped at --total-timesteps); Newt: 10M"""
    sampling: Literal["episodes", "windows"] = "episodes"
    """replay windows: an episode uniformly, then a window in it (Newt's SliceSampler), or all alike"""
    lr: Annotated[float, tyro.conf.arg(aliases=("--learning-rate",))] = 3e-4
    """Adam learning rate of the world model and of the policy prior"""
    enc_lr_scale: float = 0.3
    """encoder learning rate = lr x enc_lr_scale"""
    grad_clip_norm: float = 20.0
    """global gradient-norm clip of each optimizer"""
    tau: float = 0.01
    """Polyak rate of the target Q ensemble and of the running Q scale S"""
    rho: float = 0.5
    """temporal weight decay over the rollout"""
    consistency_coef: float = 20.0
    """weight of the latent consistency loss"""
    reward_coef: float = 0.1
    """weight of the reward cross-entropy"""
    value_coef: float = 0.1
    """weight of the value cross-entropy"""
    entropy_coef: float = 1e-4
    """weight of the policy's scaled entropy bonus"""
    prior_coef: float = 1.0
    """weight of the behaviour prior (policy regressed onto replayed actions) in the policy loss"""
    num_bins: int = 101
    """bins of the two-hot reward/value regression"""
    vmin: float = -10.0
    """lowest bin (symlog space)"""
    vmax: float = 10.0
    """highest bin (symlog space)"""
    simnorm_dim: int = 8
    """group size of the SimNorm latent"""
    q_dropout: float = 0.0
    """dropout in the first Q layer (TD-MPC2: 0.01; Newt: off)"""
    probe_size: int = 256
    """probe states per task (drawn once from replay) for the representation / dormant-neuron metrics"""
    save_features: bool = False
    """write the probe latents z with their task ids to <run_dir>/features.npz at the end of the run"""


MODEL_SIZES = {
    "small": dict(enc_dim=128, mlp_dim=256, latent_dim=384, num_enc_layers=2, num_q=3),
    "base": dict(enc_dim=256, mlp_dim=512, latent_dim=512, num_enc_layers=2, num_q=5),
    "large": dict(enc_dim=1024, mlp_dim=1024, latent_dim=512, num_enc_layers=3, num_q=5),
    "xlarge": dict(enc_dim=2048, mlp_dim=2048, latent_dim=704, num_enc_layers=4, num_q=7),
}
LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0
EVAL_SEED_OFFSET = 10_000
LOSSES = ("total_loss", "consistency_loss", "reward_loss", "value_loss", "policy_loss")
# train.csv's columns (TensorBoard: the losses and gradient norms under losses/, the rest under charts/)
TRAIN_METRICS = (*LOSSES, "q_mean", "pi_entropy", "pi_scale", "grad_norm", "pi_grad_norm")


# --- Networks -----------------------------------------------------------------------------------------------


class SimNorm(nn.Module):
    """Softmax over consecutive groups of `dim` features: the latent lives on a product of simplices."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, x):
        # Softmax along a non-contiguous dim of size `dim`: on CPU ~8x faster than over a trailing dim of 8.
        groups = x.unflatten(-1, (-1, self.dim)).transpose(-1, -2)
        return F.softmax(groups, dim=-2).transpose(-1, -2).flatten(-2)


class Mish(nn.Mish):
    """x tanh(softplus(x)); without autograd as x n(n+2) / (n(n+2) + 2), n = e^x: one exp instead of three
    transcendentals, ~3x faster on CPU, which matters in MPPI (all no-grad forwards). Under autograd the fused
    kernel is kept, its backward being cheaper."""

    def forward(self, x):
        if x.requires_grad:
            return F.mish(x)
        n = x.clamp(max=20.0).exp()  # beyond 20, tanh(softplus(x)) is 1 in fp32
        n = n * (n + 2)
        return x * n / (n + 2)


class NormedLinear(nn.Sequential):
    """Linear -> LayerNorm -> activation (Mish unless given)."""

    def __init__(self, in_dim: int, out_dim: int, act: nn.Module | None = None):
        super().__init__(nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim), act or Mish())


def expand_task(task: torch.Tensor, lead: torch.Size) -> torch.Tensor:
    """Task ids whose shape is a prefix of `lead`, broadcast to `lead`."""
    return task.view(*task.shape, *([1] * (len(lead) - task.dim()))).expand(lead)


class TaskLinear(nn.Linear):
    """Linear over [x, e_task] called as `layer((x, task_emb, task))`:
    W [x, e] + b = W_x x + (W_e e + b)[task]. The task block is computed once per task and looked up instead
    of multiplied for every row (the embedding is half of every first layer's input, a third of the planner's
    matmul work). The weight is one (out, in + E) matrix."""

    def __init__(self, in_dim: int, task_dim: int, out_dim: int):
        super().__init__(in_dim + task_dim, out_dim)
        self.x_dim = in_dim

    def forward(self, inputs):
        x, task_emb, task = inputs
        w_x, w_e = self.weight.split([self.x_dim, task_emb.shape[-1]], dim=1)
        # an embedding lookup: its backward is a fast dense scatter (index_put's is serial on CPU)
        rows = expand_task(task, x.shape[:-1]).reshape(-1)
        per_task = F.embedding(rows, F.linear(task_emb, w_e, self.bias))
        out = torch.addmm(per_task, x.reshape(-1, self.x_dim), w_x.T)
        return out.view(*x.shape[:-1], self.out_features)


def mlp(in_dim: int, hidden: list[int], out_dim: int, out_act: nn.Module | None = None, task_dim: int = 0):
    """NormedLinear hidden layers, then NormedLinear with `out_act` if given, else a plain Linear. With
    `task_dim` the first layer is a TaskLinear and the network is called as `net((x, task_emb, task))`."""
    dims = [in_dim, *hidden]
    layers = [NormedLinear(i, o) for i, o in zip(dims[:-1], dims[1:], strict=True)]
    if task_dim:
        layers[0][0] = TaskLinear(in_dim, task_dim, hidden[0])
    last = nn.Linear(dims[-1], out_dim) if out_act is None else NormedLinear(dims[-1], out_dim, out_act)
    return nn.Sequential(*layers, last)


class QEnsemble(nn.Module):
    """`num_q` Q-networks [z, a, e] -> 2 NormedLinear(mlp_dim) -> num_bins logits, as one batched computation:
    weights stacked over members, batched matmuls. `members` picks a subset (the two random members of a min/avg
    reduction), `detach` freezes the weights (gradient only through the inputs). With `task_dim` the first
    layer's last `task_dim` input rows take the task embedding, once per task as in TaskLinear: `q(x, task_emb,
    task)` with x = [z, a]."""

    def __init__(self, num_q: int, in_dim: int, mlp_dim: int, out_dim: int, dropout: float, task_dim=0):
        super().__init__()
        dims = [in_dim + task_dim, mlp_dim, mlp_dim, out_dim]
        layers = zip(dims[:-1], dims[1:], strict=True)
        self.weights = nn.ParameterList([nn.Parameter(torch.empty(num_q, i, o)) for i, o in layers])
        self.biases = nn.ParameterList([nn.Parameter(torch.zeros(num_q, 1, o)) for o in dims[1:]])
        self.ln_weights = nn.ParameterList([nn.Parameter(torch.ones(num_q, 1, mlp_dim)) for _ in range(2)])
        self.ln_biases = nn.ParameterList([nn.Parameter(torch.zeros(num_q, 1, mlp_dim)) for _ in range(2)])
        self.num_q, self.dropout = num_q, dropout
        self.act = Mish()  # a module (no parameters) so the dormant-neuron metric can hook the hidden layers
        for w in self.weights[:-1]:
            nn.init.trunc_normal_(w, std=0.02)
        nn.init.zeros_(self.weights[-1])  # zero-initialised output, as TD-MPC2

    def forward(self, x, task_emb=None, task=None, members: torch.Tensor | None = None, detach: bool = False):
        def pick(p):
            p = p if members is None else p.index_select(0, members)
            return p.detach() if detach else p

        n = self.num_q if members is None else members.shape[0]
        lead, x_dim = x.shape[:-1], x.shape[-1]
        h = x.reshape(1, -1, x_dim).expand(n, -1, -1)
        biases, weights = [pick(b) for b in self.biases], [pick(w) for w in self.weights]
        if task_emb is not None:
            w_x, w_e = weights[0].split([x_dim, task_emb.shape[-1]], dim=1)
            per_task = torch.baddbmm(biases[0], task_emb.expand(n, -1, -1), w_e)  # (n, num_tasks, mlp_dim)
            # member k's rows sit at k * num_tasks + task in the flattened table
            index = expand_task(task, lead).reshape(1, -1)
            index = index + task_emb.shape[0] * torch.arange(n, device=x.device).unsqueeze(1)
            biases[0], weights[0] = F.embedding(index, per_task.flatten(0, 1)), w_x
        for k in range(3):
            h = torch.baddbmm(biases[k], h, weights[k])
            if k < 2:
                if k == 0 and self.dropout > 0:
                    h = F.dropout(h, self.dropout, self.training)
                h = F.layer_norm(h, h.shape[-1:]) * pick(self.ln_weights[k]) + pick(self.ln_biases[k])
                h = self.act(h)
        return h.reshape(n, *lead, h.shape[-1])


class TwoHot(nn.Module):
    """Discrete regression: scalars as two-hot vectors over symlog-spaced bins, decoded by expectation."""

    def __init__(self, num_bins: int, vmin: float, vmax: float):
        super().__init__()
        self.num_bins, self.vmin, self.bin_size = num_bins, vmin, (vmax - vmin) / (num_bins - 1)
        self.register_buffer("bins", torch.linspace(vmin, vmax, num_bins), persistent=False)

    @staticmethod
    def symlog(x):
        return torch.sign(x) * torch.log1p(x.abs())

    @staticmethod
    def symexp(x):
        return torch.sign(x) * torch.expm1(x.abs())

    def encode(self, x):
        """(..., 1) scalars -> (..., num_bins) two-hot targets."""
        y = ((self.symlog(x.squeeze(-1)) - self.vmin) / self.bin_size).clamp(0, self.num_bins - 1)
        low = y.floor().long()
        frac = (y - low).unsqueeze(-1)
        upper = F.one_hot((low + 1) % self.num_bins, self.num_bins)
        return F.one_hot(low, self.num_bins) * (1 - frac) + upper * frac

    def decode(self, logits):
        """(..., num_bins) logits -> (..., 1) scalars."""
        return self.symexp((F.softmax(logits, dim=-1) * self.bins).sum(-1, keepdim=True))

    def loss(self, logits, target):
        """Soft cross-entropy of logits (..., num_bins) against scalar targets (..., 1) -> (...)."""
        return -(self.encode(target) * F.log_softmax(logits, dim=-1)).sum(-1)


def init_linear(m: nn.Module):
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        nn.init.zeros_(m.bias)


class WorldModel(nn.Module):
    """Encoder, latent dynamics, reward, policy prior and Q ensemble (+ EMA target), all task-conditioned.
    `task` indexes rows of the task tables (embedding, action mask, discount); its shape is a prefix of the
    input's leading shape. With `rgb_dim` the encoder's input is [padded state (128), image features, e]."""

    def __init__(self, args: Args, task_emb: np.ndarray, action_masks, discounts, rgb_dim: int = 0):
        super().__init__()
        size = MODEL_SIZES[args.model_size]
        obs_dim, act_dim, emb_dim = envs.MAX_OBS_DIM, envs.MAX_ACTION_DIM, task_emb.shape[1]
        latent, hidden = size["latent_dim"], size["mlp_dim"]
        # Task tables are non-persistent buffers (not in the state dict), so a checkpoint finetunes on other tasks.
        self.register_buffer("task_emb", torch.as_tensor(task_emb), persistent=False)
        self.register_buffer("action_mask", torch.as_tensor(action_masks), persistent=False)
        self.register_buffer("discount", torch.as_tensor(discounts), persistent=False)
        simnorm = SimNorm(args.simnorm_dim)
        enc_hidden = [size["enc_dim"]] * max(size["num_enc_layers"] - 1, 1)
        self.encoder = mlp(obs_dim + rgb_dim, enc_hidden, latent, simnorm, task_dim=emb_dim)
        self.dynamics = mlp(latent + act_dim, [hidden, hidden], latent, simnorm, task_dim=emb_dim)
        self.reward_net = mlp(latent + act_dim, [hidden, hidden], args.num_bins, task_dim=emb_dim)
        self.pi_net = mlp(latent, [hidden, hidden], 2 * act_dim, task_dim=emb_dim)
        self.apply(init_linear)
        nn.init.zeros_(self.reward_net[-1].weight)
        q_dims = (size["num_q"], latent + act_dim, hidden, args.num_bins, args.q_dropout, emb_dim)
        self.qs, self.target_qs = QEnsemble(*q_dims), QEnsemble(*q_dims)
        self.target_qs.load_state_dict(self.qs.state_dict())
        self.target_qs.requires_grad_(False)
        self.twohot = TwoHot(args.num_bins, args.vmin, args.vmax)
        self.num_q = size["num_q"]

    def _in(self, x, task, *more):
        """Input of a task-conditioned net: ([x, *more], task table, task)."""
        return torch.cat([x, *more], dim=-1) if more else x, self.task_emb, task

    def mask(self, task, like):
        m = self.action_mask[task]
        return m.view(*task.shape, *([1] * (like.dim() - 1 - task.dim())), -1)

    def encode(self, obs, task):
        return self.encoder(self._in(obs, task))

    def next(self, z, a, task):
        return self.dynamics(self._in(z, task, a))

    def reward_logits(self, z, a, task):
        return self.reward_net(self._in(z, task, a))

    def reward(self, z, a, task):
        return self.twohot.decode(self.reward_logits(z, a, task))

    def pi(self, z, task):
        """Returns (sampled action, deterministic action tanh(mean), scaled entropy (..., 1))."""
        mask = self.mask(task, z)
        mean, raw = self.pi_net(self._in(z, task)).chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1)
        mean, log_std = mean * mask, log_std * mask
        eps = torch.randn_like(mean) * mask
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        action = torch.tanh(mean + eps * log_std.exp())
        # The tanh Jacobian cancels in Newt's scaled entropy: it equals -(pre-squash log-prob x valid dims).
        scaled_entropy = -log_prob * mask.sum(-1, keepdim=True)
        return action, torch.tanh(mean), scaled_entropy

    def q_logits(self, z, a, task):
        return self.qs(*self._in(z, task, a))

    def q(self, z, a, task, reduce: Literal["min", "avg"], target=False, detach=False, generator=None):
        """Decoded Q of two distinct random ensemble members (drawn from `generator`, default the global RNG),
        reduced by min or mean -> (..., 1)."""
        members = torch.randperm(self.num_q, device=z.device, generator=generator)[:2]
        net = self.target_qs if target else self.qs
        values = self.twohot.decode(net(*self._in(z, task, a), members=members, detach=detach))
        return values.min(0).values if reduce == "min" else values.mean(0)


# --- The losses and the update ------------------------------------------------------------------------------


class Agent:
    """World model, its two Adam optimizers and the running Q scale S; `update` and `act` make no host sync,
    and update every state tensor in place (so a captured CUDA graph updates the live state). Under torchrun
    `update` takes this rank's share of the global batch and makes the single-process update of the whole
    batch: gradients averaged over the ranks, the scale's percentiles over the gathered Q(z_0), and the two
    random ensemble members from `update_rng`, seeded alike on every rank (one process: the global RNG)."""

    def __init__(self, args: Args, vec, device, dist: Dist | None = None, rgb_dim: int = 0):
        self.args, self.device, self.dist = args, device, dist or SINGLE_PROCESS
        tables = (vec.task_embeddings, vec.action_masks, vec.discounts)  # per task: embedding, mask, discount
        self.model = WorldModel(args, *tables, rgb_dim).to(device)
        m = self.model
        # capturable: the Adam step counters live on the device, so a captured step advances them
        self.capturable = args.cudagraphs
        groups = [
            {"params": m.encoder.parameters(), "lr": args.lr * args.enc_lr_scale},
            {"params": [*m.dynamics.parameters(), *m.reward_net.parameters(), *m.qs.parameters()]},
        ]
        self.model_optim = torch.optim.Adam(groups, lr=args.lr, capturable=self.capturable)
        self.pi_params = list(m.pi_net.parameters())
        self.pi_optim = torch.optim.Adam(self.pi_params, lr=args.lr, eps=1e-5, capturable=self.capturable)
        self.model_params = [p for g in self.model_optim.param_groups for p in g["params"]]
        self.target_params, self.online_q_params = list(m.target_qs.parameters()), list(m.qs.parameters())
        self.scale = torch.ones((), device=device)
        self.update_rng = torch.Generator(device).manual_seed(args.seed) if self.dist.world_size > 1 else None
        rho = args.rho ** torch.arange(args.horizon + 1, dtype=torch.float32, device=device)
        self.rho = rho / rho.sum()
        self._update, self._act = self._update_impl, self._act_impl
        if args.compile:  # default mode: the graphs, if any, are CudaGraphed's
            self._update, self._act = torch.compile(self._update), torch.compile(self._act)
        if args.cudagraphs:
            self._update, self._act = CudaGraphed(self._update), CudaGraphed(self._act)

    def autocast(self):
        """--bf16: bf16 autocast of the networks' forwards (weights, gradients and optimizer state stay float32)."""
        return torch.autocast(self.device.type, torch.bfloat16, enabled=self.args.bf16)

    def model_loss(self, obs, action, reward, task):
        """L_model over the latent rollout: (total, rollout latents (detached: the policy prior loss's input),
        (consistency, reward, value) terms)."""
        a, m, rho, horizon = self.args, self.model, self.rho, action.shape[1]
        reward = reward.unsqueeze(-1)
        gamma = m.discount[task].view(-1, 1, 1)
        with torch.no_grad():
            next_z = m.encode(obs[:, 1:], task)
            next_q = m.q(next_z, m.pi(next_z, task)[0], task, "min", target=True, generator=self.update_rng)
            td_target = reward + gamma * next_q
        z, zs, consistency = m.encode(obs[:, 0], task), [], 0.0
        zs.append(z)
        for t in range(horizon):
            z = m.next(z, action[:, t], task)
            consistency = consistency + rho[t] * F.mse_loss(z, next_z[:, t])
            zs.append(z)
        zs = torch.stack(zs, dim=1)
        reward_ce = m.twohot.loss(m.reward_logits(zs[:, :-1], action, task), reward)  # (B, H)
        q_logits = m.q_logits(zs[:, :-1], action, task)
        value_ce = m.twohot.loss(q_logits, td_target.unsqueeze(0))  # (num_q, B, H)
        reward_loss = (reward_ce.mean(0) * rho[:-1]).sum()
        value_loss = (value_ce.mean(1) * rho[:-1]).sum(-1).mean()
        total = a.consistency_coef * consistency + a.reward_coef * reward_loss + a.value_coef * value_loss
        return total, zs.detach(), (consistency, reward_loss, value_loss)

    def policy_prior_loss(self, zs, action, task):
        """L_pi on detached latents: max-Q + entropy + behaviour prior, Q weights frozen (gradient only through the
        actions). Returns (loss, Q(z_0) of the batch, mean scaled entropy)."""
        a, m, rho = self.args, self.model, self.rho
        pi_action, _, entropy = m.pi(zs, task)
        q = m.q(zs, pi_action, task, "avg", detach=True, generator=self.update_rng)
        max_q = (-a.entropy_coef * entropy - q / self.scale).squeeze(-1)
        mask = m.mask(task, action)
        prior = ((pi_action[:, :-1] - action).pow(2) * mask).sum(-1) / mask.sum(-1)
        loss = ((max_q * rho).sum(1) + a.prior_coef * (prior * rho[:-1]).sum(1)).mean()
        return loss, q[:, 0, 0].detach(), entropy.detach().mean()

    def update_scale(self, q0: torch.Tensor):
        """S <- lerp(S, max(P95 - P5 of Q(z_0), 1), tau): Newt's RunningScale moves at the target rate `tau`. The
        percentiles are those of the global batch (all ranks' rows, gathered here, once per update)."""
        if self.dist.world_size > 1:  # checked here: a single process's compiled update has no graph break
            q0 = all_gather(q0)
        self.scale.lerp_(torch.clamp(percentile(q0, 95) - percentile(q0, 5), min=1.0), self.args.tau)

    def update(self, obs, action, reward, task) -> dict[str, torch.Tensor]:
        """One gradient update of the world model and the policy prior on a sampled batch; returns its metrics
        (0-dim tensors, read by the loop at log steps; under --cudagraphs valid until the next update)."""
        return self._update(obs, action, reward, task)

    def _update_impl(self, obs, action, reward, task) -> dict[str, torch.Tensor]:
        with self.autocast():
            total, zs, (consistency, reward_loss, value_loss) = self.model_loss(obs, action, reward, task)
        grad_norm = self._step(total, self.model_optim, self.model_params)
        # without no_grad the targets would turn into non-leaves holding an ever longer autograd history
        with torch.no_grad():
            torch._foreach_lerp_(self.target_params, self.online_q_params, self.args.tau)
        with self.autocast():
            pi_loss, q0, entropy = self.policy_prior_loss(zs, action, task)
        pi_grad_norm = self._step(pi_loss, self.pi_optim, self.pi_params)
        self.update_scale(q0.float())
        losses = (total, consistency, reward_loss, value_loss, pi_loss)
        metrics = {k: v.detach() for k, v in zip(LOSSES, losses, strict=True)}
        charts = dict(q_mean=q0.mean(), pi_entropy=entropy, pi_scale=self.scale.clone())
        return {**metrics, **charts, "grad_norm": grad_norm, "pi_grad_norm": pi_grad_norm}

    def _step(self, loss, optim, params):
        """zero_grad, backward, the ranks' mean gradient, clip, Adam step; returns the gradient norm."""
        optim.zero_grad(set_to_none=True)
        loss.backward()
        if self.dist.world_size > 1:
            average_gradients(params, self.dist.world_size)
        grad_norm = nn.utils.clip_grad_norm_(params, self.args.grad_clip_norm)
        optim.step()
        return grad_norm

    def act(self, obs, task, prev_mean, is_first, pi_weight, explore: bool, use_plan: bool):
        """(action (N, A), planner mean (N, H, A)); the mean is fed back as the next step's `prev_mean`."""
        return self._act(obs, task, prev_mean, is_first, pi_weight, explore, use_plan)

    def _act_impl(self, obs, task, prev_mean, is_first, pi_weight, explore: bool, use_plan: bool):
        with self.autocast():
            if use_plan:
                action, mean = plan(self.model, obs, task, prev_mean, is_first, pi_weight, explore, self.args)
            else:
                with torch.no_grad():
                    sample, deterministic, _ = self.model.pi(self.model.encode(obs, task), task)
                action, mean = (sample if explore else deterministic), prev_mean
        return action.float(), mean.float()

    def pi_weight(self, step: int) -> float:
        """Newt's constrained-planning blend towards the policy prior (1 until `start`, then linear decay)."""
        a = self.args
        if not a.constrained_planning:
            return 0.0
        if step < a.constrained_start:
            return 1.0
        # Newt divides by max(1, final) (common/math.py interp_dist): final = 0 switches the prior off at once
        return max(0.0, 1.0 - (step - a.constrained_start) / max(1, a.constrained_final))

    def state_dict(self):
        state = {"model": self.model.state_dict(), "scale": self.scale.clone()}
        state.update(model_optim=self.model_optim.state_dict(), pi_optim=self.pi_optim.state_dict())
        if self.update_rng is not None:
            state["update_rng"] = self.update_rng.get_state()
        return state

    def load_state_dict(self, state, weights_only: bool = False):
        self.model.load_state_dict(state["model"])
        if weights_only:
            return
        for optim, key in ((self.model_optim, "model_optim"), (self.pi_optim, "pi_optim")):
            optim.load_state_dict(state[key])
            # this run's `capturable` (load_state_dict adopts the saved one), and the step counters on the
            # device torch.optim keeps them on (the parameter's when capturable, else the CPU)
            for group in optim.param_groups:
                group["capturable"] = self.capturable
            for p, saved in optim.state.items():
                if "step" in saved:
                    saved["step"] = saved["step"].to(p.device if self.capturable else "cpu", torch.float32)
        self.scale.copy_(state["scale"])
        if self.update_rng is not None and "update_rng" in state:
            self.update_rng.set_state(state["update_rng"])


def percentile(x: torch.Tensor, p: float) -> torch.Tensor:
    """Linearly interpolated percentile of a 1-D tensor (torch.quantile's rule) with host-side indices only."""
    pos = p / 100 * (x.shape[0] - 1)
    low = int(pos)
    ordered = x.sort().values
    return torch.lerp(ordered[low], ordered[min(low + 1, x.shape[0] - 1)], pos - low)


# --- The planner: MPPI in latent space ----------------------------------------------------------------------


def estimate_value(wm, z, actions, task):
    """sum_t gamma^t R(z_t, a_t) + gamma^H Q_avg(z_H, pi(z_H)) for z (..., L), actions (..., H, A) -> (...)."""
    gamma = wm.discount[task].view(*task.shape, *([1] * (z.dim() - task.dim())))
    value, discount = 0.0, 1.0
    for t in range(actions.shape[-2]):
        a = actions[..., t, :]
        value = value + discount * wm.reward(z, a, task)
        z = wm.next(z, a, task)
        discount = discount * gamma
    return (value + discount * wm.q(z, wm.pi(z, task)[0], task, "avg")).squeeze(-1)


def initial_distribution(prev_mean, is_first, pi_actions, pi_weight, cfg):
    """MPPI's starting mean and std (N, H, A). Warm start: the last step's mean shifted one step earlier (zeros
    appended; envs at an episode start begin from zero), std = max_std. Constrained planning blends both with the
    policy trajectories' (N, P, H, A) mean and std by `pi_weight`; the std is the unbiased one (torch's default,
    as Newt), clamped to [min_std, max_std]."""
    n = prev_mean.shape[0]
    mean = torch.cat([prev_mean[:, 1:], torch.zeros_like(prev_mean[:, :1])], dim=1)
    mean = torch.where(is_first.view(n, 1, 1), torch.zeros_like(mean), mean)
    std = torch.full_like(mean, cfg.max_std)
    if cfg.constrained_planning and pi_actions.shape[1] > 1:
        pi_std = pi_actions.std(1).clamp(cfg.min_std, cfg.max_std)
        mean = torch.lerp(mean, pi_actions.mean(1), pi_weight)
        std = torch.lerp(std, pi_std, pi_weight)
    return mean, std


@torch.no_grad()
def plan(wm, obs, task, prev_mean, is_first, pi_weight, explore: bool, cfg):
    """MPPI over all envs at once. obs (N, 128), task (N,), prev_mean (N, H, A), is_first (N,) bool,
    pi_weight: 0-dim tensor (constrained-planning blend). Returns (action (N, A), mean (N, H, A)). `wm` needs
    encode/next/reward/pi/q and action_mask/discount tables (the WorldModel, or a hand-made model); `cfg` the
    MPPI settings of Args (iterations, num_samples, num_elites, num_pi_trajs, min/max std, temperature,
    constrained_planning)."""
    n, h, a_dim = prev_mean.shape
    s, p, k = cfg.num_samples, cfg.num_pi_trajs, cfg.num_elites
    mask = wm.action_mask[task].view(n, 1, 1, a_dim)
    z = wm.encode(obs, task)
    z_s = z.unsqueeze(1).expand(n, s, z.shape[-1])
    task_s = task.unsqueeze(1).expand(n, s)
    pi_actions = torch.empty(n, 0, h, a_dim, device=obs.device)
    if p > 0:
        zp, steps = z_s[:, :p], []
        for t in range(h):
            steps.append(wm.pi(zp, task_s[:, :p])[0])
            if t < h - 1:
                zp = wm.next(zp, steps[-1], task_s[:, :p])
        pi_actions = torch.stack(steps, dim=2)
    mean, std = initial_distribution(prev_mean, is_first, pi_actions, pi_weight, cfg)
    for _ in range(cfg.iterations):
        noise = torch.randn(n, s - p, h, a_dim, device=obs.device)
        sampled = (mean.unsqueeze(1) + std.unsqueeze(1) * noise).clamp(-1, 1)
        actions = torch.cat([pi_actions, sampled], dim=1) * mask
        value = estimate_value(wm, z_s, actions, task_s).nan_to_num(0.0)
        elite_value, elite_idx = value.topk(k, dim=1)
        elites = actions.gather(1, elite_idx.view(n, k, 1, 1).expand(n, k, h, a_dim))
        weight = F.softmax(cfg.temperature * elite_value, dim=1).view(n, k, 1, 1)
        mean = (weight * elites).sum(1)
        std = (weight * (elites - mean.unsqueeze(1)).pow(2)).sum(1).sqrt().clamp(cfg.min_std, cfg.max_std)
        mean, std = mean * mask[:, 0], std * mask[:, 0]
    # Execute one elite drawn from the MPPI weights (Gumbel-max, no host sync).
    gumbel = -torch.log(-torch.log(torch.rand(n, k, device=obs.device).clamp(1e-20, 1.0)))
    choice = (weight.view(n, k).log() + gumbel).argmax(1)
    action = elites[torch.arange(n, device=obs.device), choice, 0].clamp(-1, 1)
    if explore:
        action = (action + std[:, 0] * torch.randn_like(action)).clamp(-1, 1)
    return action, mean


# --- Replay -------------------------------------------------------------------------------------------------


def replay_slots(capacity: int, env_lengths: np.ndarray, total_envs: int | None = None) -> np.ndarray:
    """Episode slots per env: whole episodes holding its share (capacity / total_envs, by default over these
    envs; under torchrun over all ranks' envs) of transitions, plus the one being written."""
    return -(-capacity // ((total_envs or len(env_lengths)) * env_lengths)) + 1


def replay_bytes(capacity: int, env_lengths, obs_dim: int, action_dim: int, total_envs=None) -> int:
    """Bytes of an EpisodeReplay's storage: float32 observation, action and reward per record."""
    rows = int((replay_slots(capacity, env_lengths, total_envs) * (env_lengths + 1)).sum())
    return rows * (obs_dim + action_dim + 1) * 4


class EpisodeReplay:
    """Whole episodes per env in rings on the training device, sampled as (horizon+1)-record windows. Env i
    owns one contiguous region: `slots[i]` episode slots of T_i + 1 records (as Newt): record 0 is the reset
    observation, record k holds (obs_k, a_{k-1}, r_{k-1}), the last one the true last observation. Every
    MMBench episode has exactly T_i steps, so all indexing is arithmetic on per-env counters (on the host,
    mirrored on the device). Observations come and go as [padded state (128), `feature_dim` image features]
    and are stored at the mixture's largest native state size, actions at its largest native action size
    (padding restored at sampling). A finished episode has T_i - H + 1 windows, the open one pos_i - H + 1
    (the sampling rule: the module docstring). `capacity` counts transitions over `total_envs` envs (default:
    these; under torchrun each rank holds its envs' single-process share)."""

    def __init__(
        self, capacity, tasks, lengths, obs_dim, action_dim, horizon, device, total_envs=None, feature_dim=0
    ):
        """`tasks`: each env's task id, `lengths`: each task's episode length."""
        n = len(tasks)
        self.T = lengths[tasks].astype(np.int64)
        self.slots = replay_slots(capacity, self.T, total_envs)
        rows = self.slots * (self.T + 1)
        self.base = np.concatenate([[0], np.cumsum(rows)[:-1]]).astype(np.int64)  # first row of each env
        self.obs = torch.zeros(int(rows.sum()), obs_dim + feature_dim, device=device)
        self.action = torch.zeros(int(rows.sum()), action_dim, device=device)
        self.reward = torch.zeros(int(rows.sum()), device=device)
        self.obs_dim, self.action_dim, self.feature_dim = obs_dim, action_dim, feature_dim
        self.pos = np.zeros(n, dtype=np.int64)  # record index inside the current episode
        self.episodes = np.zeros(n, dtype=np.int64)  # finished episodes per env
        self.horizon, self.device, self.env_ids = horizon, device, np.arange(n)
        self._T, self._slots, self._base = (
            torch.as_tensor(x, device=device) for x in (self.T, self.slots, self.base)
        )
        self.task = torch.as_tensor(tasks, device=device)
        self._pos = torch.zeros(n, dtype=torch.long, device=device)  # refilled in place every vector step
        self._sync_counts()

    @property
    def nbytes(self) -> int:
        return sum(x.numel() * x.element_size() for x in (self.obs, self.action, self.reward))

    @property
    def available(self) -> np.ndarray:
        """Finished episodes still stored, per env."""
        return np.minimum(self.episodes, self.slots - 1)

    def _sync_counts(self):
        """Device copies of the counters; the finished-episode ones change only when an episode ends."""
        self._episodes = torch.as_tensor(self.episodes, device=self.device)
        self._available = torch.as_tensor(self.available, device=self.device)
        self._sync_open()

    def _sync_open(self):
        """Records of the open episodes (one small host-to-device copy per vector step, no device read)."""
        self._pos.copy_(torch.from_numpy(self.pos))
        finished = self.available * np.maximum(self.T - self.horizon + 1, 0)
        self.ready = bool(finished.sum() > 0 or (self.pos >= self.horizon).any())

    def _write(self, env, obs, action=None, reward=None):
        """Records at each env's position; without action and reward, an episode's first (zeros for both)."""
        episode_start = self.base[env] + (self.episodes[env] % self.slots[env]) * (self.T[env] + 1)
        rows = torch.as_tensor(episode_start + self.pos[env], device=self.device)
        if action is None:
            action, reward = np.zeros((len(env), self.action_dim), np.float32), np.zeros(len(env))
        as_float = dict(dtype=torch.float32, device=self.device)
        obs = torch.as_tensor(obs, **as_float)  # [state, features], stored without the state's zero padding
        self.obs[rows] = torch.cat([obs[:, : self.obs_dim], obs[:, envs.MAX_OBS_DIM :]], dim=-1)
        self.action[rows] = torch.as_tensor(action[:, : self.action_dim], **as_float)
        self.reward[rows] = torch.as_tensor(reward, **as_float)

    def start(self, obs):
        """Begin a new episode in every env (run start or resume) with its reset observation."""
        self.pos[:] = 0
        self._write(self.env_ids, obs)
        self._sync_open()  # the open episodes restart empty (a resume drops the interrupted ones)

    def add(self, last_obs, action, reward, done, reset_obs):
        """One vector step: `last_obs` is the true next obs (final obs where done), `reset_obs` the env's obs."""
        self.pos += 1
        self._write(self.env_ids, last_obs, action, reward)
        if not done.any():
            return self._sync_open()
        ended = np.flatnonzero(done)
        self.episodes[ended] += 1
        self.pos[ended] = 0
        self._write(ended, reset_obs[ended])
        self._sync_counts()

    def padded_obs(self, rows: torch.Tensor) -> torch.Tensor:
        """Stored observations at `rows`, the state zero-padded back to MAX_OBS_DIM (features after it)."""
        state, features = self.obs[rows].split([self.obs_dim, self.feature_dim], dim=-1)
        return torch.cat([F.pad(state, (0, envs.MAX_OBS_DIM - self.obs_dim)), features], dim=-1)

    def sample(self, batch_size: int, sampling: str = "episodes"):
        """(obs (B, H+1, 128 [+ features]), action (B, H, 16), reward (B, H), task (B,)) without host syncs,
        by the `--sampling` rule."""
        B, H, dev = batch_size, self.horizon, self.device
        per_finished = (self._T - H + 1).clamp_min(0)  # windows of a finished episode
        per_open = (self._pos - H + 1).clamp_min(0)  # windows of the episode being written
        if sampling == "episodes":  # episodes with a window, then one of them uniformly
            finished, opened = self._available * (per_finished > 0), (per_open > 0).long()
        else:  # windows, then one of them uniformly
            finished, opened = self._available * per_finished, per_open
        counts = finished + opened
        env = torch.multinomial(counts.double(), B, replacement=True)
        pick = (torch.rand(B, device=dev, dtype=torch.float64) * counts[env]).long()
        pick = torch.minimum(pick, counts[env] - 1)
        finished_part = finished[env]
        is_open = pick >= finished_part
        if sampling == "episodes":
            back = pick
            offset = torch.rand(B, device=dev, dtype=torch.float64)
            offset = (offset * torch.where(is_open, per_open[env], per_finished[env])).long()
        else:
            back = pick // per_finished[env].clamp_min(1)
            offset = torch.where(is_open, pick - finished_part, pick % per_finished[env].clamp_min(1))
        slot = torch.where(is_open, self._episodes[env], self._episodes[env] - 1 - back) % self._slots[env]
        start = self._base[env] + slot * (self._T[env] + 1) + offset
        rows = start.unsqueeze(1) + torch.arange(H + 1, device=dev)
        action = F.pad(self.action[rows[:, 1:]], (0, envs.MAX_ACTION_DIM - self.action_dim))
        return self.padded_obs(rows), action, self.reward[rows[:, 1:]], self.task[env]

    def _layout(self) -> dict:
        dims = [self.obs_dim, self.action_dim, self.feature_dim]
        return {"slots": self.slots.tolist(), "T": self.T.tolist(), "dims": dims}

    def _prefix_rows(self, used) -> torch.Tensor:
        """The first `used[i]` rows of every env's region (the rows written so far)."""
        rows = np.concatenate([b + np.arange(u) for b, u in zip(self.base, used, strict=True)])
        return torch.as_tensor(rows, device=self.device)

    def state_dict(self):
        """The layout, the counters and, per env, only the rows written so far, on the CPU."""
        used = np.minimum(self.episodes + 1, self.slots) * (self.T + 1)
        rows = self._prefix_rows(used)
        stored = {k: getattr(self, k)[rows].cpu() for k in ("obs", "action", "reward")}
        return dict(layout=self._layout(), used=used, episodes=self.episodes.copy(), **stored)

    def load_state_dict(self, state):
        if state["layout"] != self._layout():
            raise ValueError("the checkpoint's replay has another layout (envs per task or buffer size)")
        rows = self._prefix_rows(state["used"])
        for k in ("obs", "action", "reward"):
            getattr(self, k)[rows] = state[k].to(self.device)
        self.episodes[:] = state["episodes"]
        self._sync_counts()


# --- Evaluation, and representation metrics on a fixed probe set of replay states ---------------------------


DORMANT_TAUS = (0.0, 0.025)
REPR_NETS = ("actor", "critic", "model")
REPR_METRICS = ("srank_z", "pca95_z", *(f"dormant_tau{t:g}_{net}" for net in REPR_NETS for t in DORMANT_TAUS))


def srank(features: torch.Tensor, delta: float = 0.01) -> int:
    """Effective rank (Kumar et al., 2021): the fewest singular values whose sum reaches 1 - delta of the total."""
    s = torch.linalg.svdvals(features.double())
    cum = torch.cumsum(s, 0) / s.sum().clamp_min(1e-12)
    return min(int((cum < 1 - delta).sum()) + 1, s.numel())


def pca_dim(features: torch.Tensor, share: float = 0.95) -> int:
    """Fewest principal components of the centred features that explain `share` of the variance."""
    var = torch.linalg.svdvals((features - features.mean(0)).double()) ** 2
    cum = torch.cumsum(var, 0) / var.sum().clamp_min(1e-12)
    return min(int((cum < share).sum()) + 1, var.numel())


def dormant_fractions(nets: list[nn.Module], forward, taus=DORMANT_TAUS) -> dict[float, float]:
    """Fraction of hidden units with normalised score s_i = mean_x |h_i| / mean_j mean_x |h_j| <= tau (Sokar 2023).
    Hidden units are the outputs of the Mish modules inside `nets` (each call of one is a layer), recorded while
    `forward()` runs; scores are normalised within each layer. In a QEnsemble (activations (num_q, B, units)) each
    (member, unit) is a unit, normalised within its member's layer. Aggregated over all layers of `nets`."""
    scores: list[torch.Tensor] = []

    def hook(batched: bool):
        def record(_module, _inputs, out):
            a = out.detach().abs()
            a = a.flatten(1, -2).mean(1) if batched else a.flatten(0, -2).mean(0, keepdim=True)
            scores.append(a / a.mean(-1, keepdim=True).clamp_min(1e-12))

        return record

    hooks = [
        m.register_forward_hook(hook(isinstance(net, QEnsemble)))
        for net in nets
        for m in net.modules()
        if isinstance(m, (nn.Mish, nn.ReLU, nn.ELU))
    ]
    try:
        with torch.no_grad():
            forward()
    finally:
        for h in hooks:
            h.remove()
    total = max(sum(s.numel() for s in scores), 1)
    return {tau: sum(int((s <= tau).sum()) for s in scores) / total for tau in taus}


def draw_probe(buffer: EpisodeReplay, env_tasks: np.ndarray, size: int, seed: int):
    """Up to `size` stored states per task of `env_tasks` (the buffer's envs' tasks), uniform over its finished
    episodes' records; None until every task has one. Uses its own generator, so drawing the probe leaves the
    training RNG streams untouched."""
    rng, picked = np.random.default_rng(seed), []
    for t in np.unique(env_tasks):
        envs_t = [e for e in np.flatnonzero(env_tasks == t) if buffer.available[e] > 0]
        if not envs_t:
            return None
        rows = []
        for e in envs_t:  # the records of env e's stored finished episodes, newest first
            slots = (buffer.episodes[e] - 1 - np.arange(buffer.available[e])) % buffer.slots[e]
            records = slots[:, None] * (buffer.T[e] + 1) + np.arange(buffer.T[e] + 1)
            rows.append(buffer.base[e] + records.ravel())
        rows = np.concatenate(rows)
        picked.append(rng.choice(rows, min(size, len(rows)), replace=False))
    rows = np.concatenate(picked)
    env = np.searchsorted(buffer.base, rows, side="right") - 1  # the region each row lies in
    rows, env = (torch.as_tensor(x, device=buffer.device) for x in (rows, env))
    return buffer.padded_obs(rows), buffer.task[env]


def probe_metrics(model: WorldModel, obs: torch.Tensor, task: torch.Tensor) -> tuple[dict, torch.Tensor]:
    """SRank / 95%-d of the latent z and dormant fractions of actor, critic and model on the probe, in eval mode.
    The policy's action is its deterministic tanh(mean) (no sampling, so the global RNG is not consumed)."""
    was_training = model.training
    model.eval()
    with torch.no_grad():
        z = model.encode(obs, task)
        mean = model.pi_net(model._in(z, task)).chunk(2, dim=-1)[0]
        action = torch.tanh(mean * model.mask(task, mean))
        out = {"srank_z": float(srank(z)), "pca95_z": float(pca_dim(z))}

        def model_forward():
            return model.encode(obs, task), model.next(z, action, task), model.reward_logits(z, action, task)

        nets = {
            "actor": ([model.pi_net], lambda: model.pi_net(model._in(z, task))),
            "critic": ([model.qs], lambda: model.qs(*model._in(z, task, action))),
            "model": ([model.encoder, model.dynamics, model.reward_net], model_forward),
        }
        for name, (modules, forward) in nets.items():
            for tau, frac in dormant_fractions(modules, forward).items():
                out[f"dormant_tau{tau:g}_{name}"] = frac
    model.train(was_training)
    return out, z


def evaluate(agent: Agent, vec, episodes: int, seed, step: int, use_plan: bool) -> list[dict]:
    """Deterministic actions until every env of `vec` finished `episodes` episodes; one row per task of its envs,
    in task-list order (means; success None for tasks without a success notion). `seed`: the envs' reset seeds."""
    device, n, h = agent.device, vec.num_envs, agent.args.horizon
    upload = HostToDevice(device)
    obs = upload(vec.reset(seed=seed)[0])
    task = torch.as_tensor(vec.task_ids, device=device)
    prev_mean = torch.zeros(n, h, envs.MAX_ACTION_DIM, device=device)
    is_first = torch.ones(n, dtype=torch.bool, device=device)
    pi_weight = torch.tensor(agent.pi_weight(step), device=device)
    done_count = np.zeros(n, dtype=np.int64)
    results = {k: [[] for _ in range(n)] for k in ("episode_return", "score", "success")}
    while (done_count < episodes).any():
        action, prev_mean = agent.act(obs, task, prev_mean, is_first, pi_weight, False, use_plan)
        obs, _, term, trunc, infos = vec.step(action.cpu().numpy())
        obs, done = upload(obs), term | trunc
        for i in np.flatnonzero(done):
            if done_count[i] < episodes:
                for key in results:
                    results[key][i].append(float(infos["final_info"][key][i]))
            done_count[i] += 1
        is_first = torch.as_tensor(done, device=device)
    rows = []
    for k in np.unique(vec.task_ids):  # under torchrun this rank's tasks only
        name, envs_k = vec.task_names[k], np.flatnonzero(vec.task_ids == k)
        mean = {key: float(np.mean([v for i in envs_k for v in results[key][i]])) for key in results}
        if not envs.TASKS[name].has_success:  # info["success"] is 0 there; eval.csv leaves the cell empty
            mean["success"] = None
        rows.append({"task": name, "suite": envs.TASKS[name].suite, **mean})
    return rows


# --- The training loop --------------------------------------------------------------------------------------


@dataclass
class Run:
    """What the loop works on: the pieces setup() builds and the counters (env steps over all ranks' envs)."""

    args: Args
    dist: Dist
    device: torch.device
    tasks: list[str]
    vec: envs.MultitaskVectorEnv
    eval_vec: envs.MultitaskVectorEnv
    agent: Agent
    buffer: EpisodeReplay | None  # None under --eval-only
    n_global: int  # the envs of all ranks together
    train_scores: deque  # recent episodes' scores (this rank's)
    run_dir: Path | None = None
    logs: Logs | None = None  # rank 0 alone writes files
    bar: object = None
    global_step: int = 0  # global_step ... wandb_id: the checkpoint's counters (COUNTERS)
    num_updates: int = 0
    utd_tokens: float = 0.0
    evaluations: int = 0
    wandb_id: str | None = None  # --track: the W&B run a resume continues
    # a resume moves it back by the run's wallclock so far
    start_time: float = dataclasses.field(default_factory=time.time)
    last_log: tuple = (0, 0.0)  # (step, time) of the last train.csv row, for its sps
    probe: tuple | None = None  # rank 0: every task's probe states (obs, task); other ranks: their own part
    metrics: dict | None = None  # the last update's
    replay_ready: bool = False  # every rank's replay holds a window (never reverts)
    last_avg: float = float("nan")
    last_eval_step: int = -1
    resumed: bool = False
    stop_signal: int = 0  # SIGTERM / SIGUSR1 received: save and exit at the end of this step

    def wallclock(self) -> float:
        return time.time() - self.start_time

    def env_seeds(self, seed: int) -> list[int]:
        """Env k of task t resets with seed + t x envs_per_task + k, as in a single process."""
        per_task = self.args.envs_per_task
        return [seed + int(t) * per_task + i % per_task for i, t in enumerate(self.vec.task_ids)]


COUNTERS = ("global_step", "num_updates", "utd_tokens", "evaluations", "wandb_id")


def main(argv: list[str] | None = None):
    args = parse_args(argv)
    try:  # every input is checked before torchrun's process group is joined: a bad one fails every rank alike
        run = setup(args)
    except ValueError as err:  # one line, exit 2 (torchrun then stops the other ranks)
        fail(str(err))
    if args.eval_only:
        return teardown(run)  # which evaluates the checkpoint
    if args.eval_every > 0 and run.global_step == 0:  # the untrained agent (--eval-every 0: only at the end)
        log_eval(run)
    n, device, upload = run.vec.num_envs, run.device, HostToDevice(run.device)
    obs = upload(run.vec.reset(seed=run.env_seeds(args.seed + run.global_step))[0])
    run.buffer.start(obs)
    task, masks = torch.as_tensor(run.vec.task_ids, device=device), run.vec.action_masks[run.vec.task_ids]
    prev_mean = torch.zeros(n, args.horizon, envs.MAX_ACTION_DIM, device=device)
    is_first, pi_weight = torch.ones(n, dtype=torch.bool, device=device), torch.zeros((), device=device)
    next_log, next_eval, next_save = (
        (run.global_step // every + 1) * every
        for every in (args.log_every, args.eval_every or 1, args.save_every)
    )
    while run.global_step < args.total_timesteps:
        if run.global_step < args.learning_starts and not args.finetune:  # seeding the replay
            actions = np.random.uniform(-1, 1, (n, envs.MAX_ACTION_DIM)).astype(np.float32)
        else:  # MPPI (--no-mpc: the policy prior) from the end of seeding, exploring
            pi_weight.fill_(run.agent.pi_weight(run.global_step))
            use_plan = args.mpc and run.global_step >= args.learning_starts
            action, prev_mean = run.agent.act(obs, task, prev_mean, is_first, pi_weight, True, use_plan)
            actions = action.cpu().numpy()
        next_obs, rewards, term, trunc, infos = run.vec.step(actions)
        done = term | trunc
        next_obs, last_obs = observe(upload, next_obs, infos, done)  # last: the final one where done
        run.buffer.add(last_obs, actions * masks, rewards, done, next_obs)
        if done.any():
            run.train_scores.extend(infos["final_info"]["score"][done].tolist())
        obs, is_first = next_obs, torch.as_tensor(done, device=device)
        run.global_step += run.n_global
        run.bar.update(run.n_global)
        learn(run)
        if run.global_step >= next_log:
            next_log += args.log_every
            log_train(run)
        if args.eval_every and run.global_step >= next_eval:
            next_eval += args.eval_every
            log_eval(run)
        if next_save <= run.global_step < args.total_timesteps:
            next_save += args.save_every
            save(run)
        if signum := preempted(run):
            return teardown(run, signum)
    teardown(run)


def observe(upload, next_obs, infos: dict, done: np.ndarray):
    """(next observations on the device, the true next ones: where an episode ended, its last observation)."""
    next_obs = upload(next_obs)
    if not done.any():
        return next_obs, next_obs
    is_done = torch.as_tensor(done, device=next_obs.device).unsqueeze(-1)
    return next_obs, torch.where(is_done, upload(infos["final_obs"]), next_obs)


def learn(run: Run):
    """--utd updates per env step (fractions accumulate), from the end of seeding once every rank's replay holds a
    window (asked of the ranks until it does, so that all ranks update at the same vector steps)."""
    args = run.args
    if run.global_step >= args.learning_starts and not run.replay_ready:
        run.replay_ready = all(all_gather_object(run.buffer.ready, run.dist))
    if not run.replay_ready:
        return
    run.utd_tokens += run.n_global * args.utd
    batch = args.batch_size // run.dist.world_size  # this rank's share of the global batch
    for _ in range(int(run.utd_tokens)):
        run.metrics = run.agent.update(*run.buffer.sample(batch, args.sampling))
        run.num_updates += 1
    run.utd_tokens -= int(run.utd_tokens)


def log_train(run: Run):
    """A train.csv and TensorBoard row: the last update's metrics (the mean over the ranks), recent scores, sps."""
    values = {}
    if run.metrics is not None:  # one all-reduce of the stacked scalars
        stacked = torch.stack([v.detach().float().reshape(()) for v in run.metrics.values()])
        if run.dist.world_size > 1:
            torch_dist.all_reduce(stacked)
            stacked = stacked / run.dist.world_size
        values = dict(zip(run.metrics, stacked.tolist(), strict=True))
    if not run.dist.is_main:
        return
    step, now = run.global_step, time.time()
    sps = (step - run.last_log[0]) / max(now - run.last_log[1], 1e-9)
    run.last_log = (step, now)
    avg_score = float(np.mean(run.train_scores)) if run.train_scores else float("nan")
    for k, v in dict(sps=sps, avg_score=avg_score, num_updates=run.num_updates, **values).items():
        run.logs.writer.add_scalar(f"losses/{k}" if k in LOSSES or "grad" in k else f"charts/{k}", v, step)
    metrics = [fmt(values.get(k)) for k in TRAIN_METRICS]
    row = [step, f"{run.wallclock():.1f}", f"{sps:.1f}", fmt(avg_score), *metrics]
    run.logs.csv["train.csv"].writerow(row)
    run.bar.set_postfix(sps=f"{sps:.0f}", score=f"{run.last_avg:.3f}")


def log_eval(run: Run):
    """Every rank evaluates its own tasks; rank 0 writes all rows in task-list order (eval.csv, TensorBoard)
    and, with --capture-video (every --video-every-th evaluation), the videos every rank recorded of its
    tasks. Then the probe's representation metrics (repr.csv). The probe is drawn once, at the first
    evaluation past seeding with a finished episode of every task: each rank draws its own tasks' states, rank
    0 gathers them."""
    args, dist, step = run.args, run.dist, run.global_step
    record = args.capture_video and run.evaluations % args.video_every == 0
    run.evaluations += 1
    if record:  # the first episode of each task's first env (this rank's tasks), as MP4 bytes
        run.eval_vec.record_videos()
    seeds, use_plan = run.env_seeds(args.seed + EVAL_SEED_OFFSET + step), args.mpc and step > 0
    rows = evaluate(run.agent, run.eval_vec, args.eval_episodes, seeds, step, use_plan)
    gathered = gather_to_main((rows, run.eval_vec.pop_videos() if record else {}), dist)
    run.last_eval_step = step
    if dist.is_main:
        rows = sorted((r for part, _ in gathered for r in part), key=lambda r: run.tasks.index(r["task"]))
        if record:
            run.logs.videos({name: mp4 for _, part in gathered for name, mp4 in part.items()}, step)
        wall, writer = f"{run.wallclock():.1f}", run.logs.writer
        for r in rows:
            cells = [fmt(r["episode_return"]), fmt(r["score"]), fmt(r["success"])]
            run.logs.csv["eval.csv"].writerow([step, wall, r["task"], r["suite"], *cells])
            writer.add_scalar(f"eval/score/{r['task']}", r["score"], step)
            writer.add_scalar(f"eval/return/{r['task']}", r["episode_return"], step)
        for suite in sorted({r["suite"] for r in rows}):
            suite_score = np.mean([r["score"] for r in rows if r["suite"] == suite])
            writer.add_scalar(f"eval/suite_score/{suite}", suite_score, step)
        run.last_avg = float(np.mean([r["score"] for r in rows]))
        writer.add_scalar("eval/avg_score", run.last_avg, step)
        run.bar.set_postfix(score=f"{run.last_avg:.3f}")
    if run.probe is None and run.buffer is not None and step >= args.learning_starts:
        local = draw_probe(run.buffer, run.vec.task_ids, args.probe_size, args.seed + EVAL_SEED_OFFSET)
        if all(all_gather_object(local is not None, dist)):
            run.probe = local
            parts = gather_to_main(tuple(x.cpu() for x in local), dist)
            if dist.is_main:
                obs, task = (torch.cat(xs) for xs in zip(*parts, strict=True))
                order = torch.argsort(task, stable=True)  # a single process's order: task by task
                run.probe = (obs[order].to(run.device), task[order].to(run.device))
    if run.probe is not None and dist.is_main:
        values, _ = probe_metrics(run.agent.model, *run.probe)
        for k, v in values.items():
            run.logs.writer.add_scalar(f"repr/{k}", v, step)
        run.logs.csv["repr.csv"].writerow(
            [step, f"{run.wallclock():.1f}", *[fmt(values[k]) for k in REPR_METRICS]]
        )


def teardown(run: Run, signum: int = 0):
    """The last evaluation (unless the loop just made it), --save-features, the last checkpoint; closes the run.
    Preempted (`signum`: SIGTERM or SIGUSR1): the checkpoint only, a line naming it, exit 128 + signum."""
    args = run.args
    run.bar.close()
    if run.last_eval_step != run.global_step and not signum:
        log_eval(run)
    if not args.eval_only:
        if args.save_features and run.probe is not None and run.dist.is_main and not signum:
            z = probe_metrics(run.agent.model, *run.probe)[1].float().cpu().numpy()
            task_ids, names = run.probe[1].cpu().numpy().astype(np.int64), np.array(run.tasks, dtype=str)
            np.savez(run.run_dir / "features.npz", z=z, task_ids=task_ids, task_names=names)
        save(run)
    if run.logs is not None:
        run.logs.writer.close()
    run.vec.close()
    run.eval_vec.close()
    if run.dist.world_size > 1:
        torch_dist.destroy_process_group()
    latest = run.run_dir / "checkpoints" / "latest.pt"
    name = signal.Signals(signum).name if signum else ""
    stopped = f"{name}: saved {latest} at step {run.global_step}; resume: --checkpoint {latest}"
    if run.dist.is_main:  # the other ranks print only errors
        print(stopped if signum else f"final: step={run.global_step} avg_score={run.last_avg:.3f}")
    if signum:
        sys.exit(128 + signum)


# ==============================================================================================================
# Running it: checkpoints, torchrun, CUDA graphs, validation (a reader may skip this part)
# ==============================================================================================================


def setup(args: Args) -> Run:
    """Checks every input and builds the run before torchrun's process group is joined (a bad input raises a
    one-line ValueError on every rank alike), then joins it and opens the outputs."""
    env = os.environ  # torchrun's, read before anything else (nothing is joined yet)
    dist = Dist(int(env.get("RANK", "0")), int(env.get("WORLD_SIZE", "1")), int(env.get("LOCAL_RANK", "0")))
    validate(args, dist)
    device = torch.device("cpu")  # validate checked CUDA's presence; under torchrun this process's GPU
    if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()):
        device = torch.device("cuda", dist.local_rank) if dist.world_size > 1 else torch.device("cuda")
    if device.index is not None:
        torch.cuda.set_device(device)
    torch.set_float32_matmul_precision(args.matmul_precision)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    tasks = envs.resolve_tasks(args.suite, args.tasks)
    envs.shard_tasks(len(tasks), dist.rank, dist.world_size)  # more processes than tasks: one line
    if args.track and importlib.util.find_spec("wandb") is None:
        raise ValueError("--track needs Weights & Biases: pip install wandb")
    envs.task_embeddings(tasks, args.embedding)  # a missing model or vector fails here, before any env
    # DINOv2 in float32 on the training device, as Newt's PretrainedEncoder; missing weights: one line
    dtype = torch.bfloat16 if args.vision_bf16 else None  # refused off CUDA, in one line
    vision = envs.VisionEncoder(args.vision_model, device=device, dtype=dtype) if args.obs == "rgb" else None
    ckpt = read_checkpoint(args, dist, tasks) if args.checkpoint else None
    resumed = ckpt is not None and not (args.finetune or args.eval_only)
    run = build(args, dist, device, tasks, vision, ckpt["args"] if resumed else None)
    if ckpt is not None:
        try:
            run.agent.load_state_dict(ckpt["agent"], weights_only=args.finetune)
        except RuntimeError as exc:  # e.g. image features of another width (another --vision-model)
            detail = str(exc).splitlines()[-1].strip()
            raise ValueError(f"checkpoint networks do not fit this run ({detail})") from None
        if args.eval_only:
            run.global_step = ckpt["counters"]["global_step"]
    if resumed:  # the counters, this rank's replay, recent scores and probe (the RNG states: last, below)
        for key in COUNTERS:
            setattr(run, key, ckpt["counters"][key])
        run.start_time -= ckpt["counters"]["wallclock_s"]
        run.train_scores.extend(ckpt["counters"]["train_scores"])
        run.buffer.load_state_dict(ckpt["buffer"])
        run.resumed = True
        if ckpt["probe"] is not None:
            run.probe = tuple(x.to(run.device) for x in ckpt["probe"])
    if dist.world_size > 1:  # joined once everything is checked and built: NCCL on CUDA, gloo on the CPU
        timeout, cuda = timedelta(seconds=args.dist_timeout), device.type == "cuda"
        torch_dist.init_process_group(backend="nccl" if cuda else "gloo", timeout=timeout)
        dist.group = torch_dist.new_group(backend="gloo", timeout=timeout) if cuda else torch_dist.group.WORLD
    open_outputs(run, vision)
    # a scheduler's notice (SIGTERM, SIGUSR1): the loop saves and exits at its step's end
    for sig in (signal.SIGTERM, signal.SIGUSR1):
        signal.signal(sig, lambda signum, _frame: setattr(run, "stop_signal", signum))
    if resumed:  # the RNG states last, so that nothing draws from them before the loop
        rng = ckpt["rng"]
        random.setstate(rng["python"])
        np.random.set_state(rng["numpy"])
        torch.set_rng_state(rng["torch"])
        if rng["cuda"] is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state(rng["cuda"])
    return run


def build(args: Args, dist: Dist, device, tasks: list[str], vision, resumed_args: dict | None) -> Run:
    """The task-dependent defaults go into args (config.json and the checkpoints keep them) and the replay is
    sized (and refused if it does not fit) before any env is built; then, in the order of their random draws:
    the seed, the envs, the networks (identical on every rank: ranks > 0 then take seed + rank)."""
    specs = [envs.TASKS[t] for t in tasks]
    n_global = len(tasks) * args.envs_per_task  # the envs a single process steps
    if args.learning_starts is None:
        args.learning_starts = 5 * n_global * max(sp.episode_length for sp in specs)
    if args.eval_every is None:
        args.eval_every = 20 * 500 * n_global
    if args.save_every is None:
        args.save_every = 5 * args.eval_every if args.eval_every else args.total_timesteps or 1
    # a resumed run keeps its replay's layout, even when it extends the budget (the rings then wrap)
    capacity = min(args.buffer_size, args.total_timesteps or 1)
    args.buffer_size = resumed_args["buffer_size"] if resumed_args else capacity
    local_tasks = envs.shard_tasks(len(tasks), dist.rank, dist.world_size)
    lengths = np.repeat([specs[t].episode_length for t in local_tasks], args.envs_per_task)
    obs_dim, action_dim = max(sp.obs_dim for sp in specs), max(sp.action_dim for sp in specs)
    rgb_dim = 0 if vision is None else vision.feature_dim * args.frame_stack  # the columns after the state
    need = replay_bytes(args.buffer_size, lengths, obs_dim + rgb_dim, action_dim, n_global)
    if not args.eval_only and need > free_memory(device):
        raise ValueError(
            f"the replay buffer needs {need / 1e9:.2f} GB for {args.buffer_size:,} transitions but {device} "
            f"has {free_memory(device) / 1e9:.2f} GB free; lower --buffer-size"
        )
    seed_everything(args.seed)
    # --obs rgb: observations are [padded state, the frozen encoder's stacked features], a tensor on the device
    pixels = dict(obs=args.obs, vision=vision, frame_stack=args.frame_stack, encoder=args.embedding)
    shard = dict(rank=dist.rank, world_size=dist.world_size, **pixels)
    vec = envs.make_multitask_env(tasks, args.seed, args.envs_per_task, **shard)
    eval_seed = args.seed + EVAL_SEED_OFFSET  # its final frames are not encoded (evaluation never reads them)
    eval_vec = envs.make_multitask_env(tasks, eval_seed, args.envs_per_task, final_obs=False, **shard)
    agent = Agent(args, vec, device, dist, rgb_dim)
    if dist.rank:  # the networks above are every rank's; from here each rank draws numbers of its own
        seed_everything(args.seed + dist.rank)
    buffer = None
    if not args.eval_only:
        dims = (obs_dim, action_dim, args.horizon, device, n_global, rgb_dim)
        buffer = EpisodeReplay(args.buffer_size, vec.task_ids, vec.episode_lengths, *dims)
    scores = deque(maxlen=max(vec.num_envs, 10))
    return Run(args, dist, device, tasks, vec, eval_vec, agent, buffer, n_global, scores)


def open_outputs(run: Run, vision):
    """The run dir, the progress bar, and on rank 0 the start-up lines, config.json and the logs."""
    from tqdm import tqdm

    args, dist, tasks, buf = run.args, run.dist, run.tasks, run.buffer
    if args.run_dir is not None:
        run.run_dir = Path(args.run_dir)
    elif args.checkpoint and not args.finetune:  # a resume's or evaluation's: the checkpoint's run
        run.run_dir = Path(args.checkpoint).resolve().parent.parent
    else:  # named by rank 0's clock
        label = "-".join(tasks) if len(tasks) <= 2 else f"{len(tasks)}tasks"
        label = args.suite if args.tasks is None else label
        name = f"{args.exp_name}__{label}__{args.seed}__{int(time.time())}"
        run.run_dir = Path("runs") / all_gather_object(name, dist)[0]
    # a log file (stderr no terminal) gets a frame every 30 s, not tqdm's 10 a second
    hide, every = not dist.is_main or args.eval_only, 0.1 if sys.stderr.isatty() else 30
    run.bar = tqdm(
        total=args.total_timesteps, initial=run.global_step, unit="step", disable=hide, mininterval=every
    )
    run.last_log = (run.global_step, time.time())
    if not dist.is_main:
        return
    num_params = sum(p.numel() for p in run.agent.model.parameters() if p.requires_grad)
    embedding_dim, world = int(run.vec.task_embeddings.shape[1]), dist.world_size
    git = dict(capture_output=True, text=True, cwd=Path(__file__).parent, timeout=10)
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], **git).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):  # no git
        commit = None
    libraries = ("torch", "numpy", "gymnasium", "mujoco", "dm_control")
    versions = {k: importlib.metadata.version(k) for k in libraries}
    config = dict(args=asdict(args), tasks=tasks, device=str(run.device), world_size=world, git_commit=commit)
    config.update(versions=dict(python=sys.version.split()[0], **versions), num_params=num_params)
    config.update(embedding_dim=embedding_dim, replay_bytes=None if buf is None else buf.nbytes, vision=None)
    processes = f" in {world} processes" if world > 1 else ""
    print(
        f"newt: {len(tasks)} tasks, {run.n_global} envs{processes}, {num_params:,} params, {args.embedding} "
        f"task embedding ({embedding_dim}-d), run dir {run.run_dir}"
    )
    if buf is not None:
        held = f"{args.buffer_size:,} transitions"
        if world > 1:  # each rank holds its envs' single-process share
            held = f"{args.buffer_size * run.vec.num_envs // run.n_global:,} of {held} on rank 0"
        print(
            f"replay: {held}, {buf.nbytes:,} bytes on {run.device}, {buf.obs.shape[1]} floats per observation"
        )
    if vision is not None:
        print(
            f"observations: state + {args.frame_stack} x {vision.feature_dim}-d CLS features of {vision.name}"
        )
        config["vision"] = dict(
            name=vision.name, params=vision.num_parameters, feature_dim=vision.feature_dim
        )
    run.logs = Logs(run, config)


class Logs:
    """Rank 0's files: config.json, eval.csv, train.csv and repr.csv (appended, line-buffered: a killed run
    keeps every row), TensorBoard (and W&B with --track) and the videos. A resume first drops the rows and
    events a killed run logged past its checkpoint (the resumed run logs those steps again)."""

    COLUMNS = {
        "eval.csv": ["step", "wallclock_s", "task", "suite", "episode_return", "score", "success"],
        "train.csv": ["step", "wallclock_s", "sps", "avg_score", *TRAIN_METRICS],
        "repr.csv": ["step", "wallclock_s", *REPR_METRICS],
    }

    def __init__(self, run: Run, config: dict):
        from torch.utils.tensorboard import SummaryWriter

        args, folder = run.args, run.run_dir
        folder.mkdir(parents=True, exist_ok=True)
        if not args.eval_only:
            (folder / "config.json").write_text(json.dumps(config, indent=2))
        self.csv, self.track = {}, args.track
        for name in ["eval.csv"] if args.eval_only else self.COLUMNS:
            path = folder / name
            if run.resumed:
                drop_rows_after(path, run.global_step)
            new = not path.exists() or path.stat().st_size == 0
            self.csv[name] = csv.writer(open(path, "a", newline="", buffering=1))
            if new:
                self.csv[name].writerow(self.COLUMNS[name])
        if args.track:
            import wandb

            run.wandb_id = run.wandb_id or wandb.util.generate_id()
            where = dict(name=folder.name, entity=args.wandb_entity, id=run.wandb_id, resume="allow")
            wandb.init(project=args.wandb_project_name, config=config, sync_tensorboard=True, **where)
        purge = run.global_step + 1 if run.resumed else None  # TensorBoard hides a killed run's later events
        self.writer = SummaryWriter(str(folder), purge_step=purge)
        # SummaryWriter.add_video needs `moviepy.editor`, which only moviepy 1.x has (with 2.x it writes
        # nothing)
        self.tensorboard_videos = tensorboard_video_available()
        if args.capture_video and not self.tensorboard_videos:
            print("--capture-video: MP4 files only (TensorBoard's add_video needs moviepy 1.x)")
        self.folder, self.tasks = folder, run.tasks

    def videos(self, clips: dict[str, bytes], step: int):
        """runs/<run>/videos/<task>/step_N.mp4, also to TensorBoard (if it can) and W&B (--track)."""
        clips = {t: clips[t] for t in self.tasks if t in clips}
        for name, path in envs.write_videos(self.folder / "videos", step, clips).items():
            if self.tensorboard_videos:
                import imageio

                frames = np.stack(imageio.mimread(str(path), format="FFMPEG", memtest=False))
                self.writer.add_video(
                    f"videos/{name}", frames.transpose(0, 3, 1, 2)[None], step, fps=envs.VIDEO_FPS
                )
            if self.track:
                import wandb

                wandb.log({f"videos/{name}": wandb.Video(str(path), format="mp4")})


def drop_rows_after(path: Path, step: int):
    """The CSV's rows up to `step`, written aside and renamed (the resumed run writes the later ones again)."""
    if not path.exists() or path.stat().st_size == 0:
        return
    with open(path, newline="") as f:  # csv's own line ends, kept
        header, *rows = f.readlines()
    kept = [r for r in rows if r.split(",", 1)[0].isdigit() and int(r.split(",", 1)[0]) <= step]
    with open(path.with_suffix(".tmp"), "w", newline="") as f:
        f.writelines([header, *kept])
    os.replace(path.with_suffix(".tmp"), path)


def tensorboard_video_available() -> bool:
    find = importlib.util.find_spec
    return find("moviepy") is not None and find("moviepy.editor") is not None


def fmt(x: float) -> str:
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.6g}"


# --- checkpoints: {format, args, tasks, world_size, agent, counters, rng, probe}, the latest files + buffer ---

CHECKPOINT_FORMAT = 3  # 2: without the counters evaluations and wandb_id (issue 27); 1: c537015 and before
# The flags a checkpoint must share with the run that loads it (network shapes; horizon and obs: the replay)
SHAPE_FLAGS = ("model_size", "embedding", "horizon", "num_bins", "simnorm_dim", "obs", "frame_stack")


def save(run: Run):
    """step_N.pt (rank 0) and this rank's latest file (latest.pt, or latest.rank{r}.pt on rank r > 0), which
    adds this rank's replay (GBs at the references' 10M transitions: only a resume needs it). No gather."""
    counters = {key: getattr(run, key) for key in COUNTERS}
    counters.update(wallclock_s=run.wallclock(), train_scores=list(run.train_scores))
    probe = None if run.probe is None else tuple(x.cpu() for x in run.probe)
    cuda = torch.cuda.get_rng_state() if torch.cuda.is_available() else None  # this process's device's
    rng = dict(python=random.getstate(), numpy=np.random.get_state(), torch=torch.get_rng_state(), cuda=cuda)
    state = dict(format=CHECKPOINT_FORMAT, args=asdict(run.args), tasks=run.tasks, counters=counters, rng=rng)
    state.update(world_size=run.dist.world_size, agent=run.agent.state_dict(), probe=probe)
    folder, rank = run.run_dir / "checkpoints", run.dist.rank
    if rank == 0:
        save_checkpoint(folder / f"step_{run.global_step}.pt", state)
    latest = folder / (f"latest.rank{rank}.pt" if rank else "latest.pt")
    save_checkpoint(latest, {**state, "buffer": run.buffer.state_dict()})
    if rank == 0 and run.args.keep_checkpoints:  # the newest N step_N.pt files
        steps = sorted(folder.glob("step_*.pt"), key=lambda f: int(f.stem[5:]))
        for old in steps[: -run.args.keep_checkpoints]:
            old.unlink()


def preempted(run: Run) -> int:
    """The signal a rank got (0: none); under torchrun asked of every rank each step, so that all stop at one step."""
    if run.dist.world_size == 1:
        return run.stop_signal
    flag = torch.tensor([run.stop_signal], device=run.device)
    torch_dist.all_reduce(flag, op=torch_dist.ReduceOp.MAX)
    return int(flag.item())


def save_checkpoint(path: Path, state: dict):
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path.with_suffix(".tmp"))
    os.replace(path.with_suffix(".tmp"), path)  # a run killed while writing keeps the previous file


def load_checkpoint(path: Path, mmap: bool = False) -> dict:
    """On the CPU (the loaders move each part to its device)."""
    if not path.is_file():
        raise ValueError(f"checkpoint '{path}' does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    except Exception:  # unreadable or not a torch file
        ckpt = None
    if not isinstance(ckpt, dict) or "agent" not in ckpt:
        raise ValueError(f"'{path}' is not a newt_multitask checkpoint")
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"'{path}' was written by an older newt_multitask.py; start a new run")
    return ckpt


def read_checkpoint(args: Args, dist: Dist, tasks: list[str]) -> dict:
    """The checkpoint this rank starts from, if it fits this run (else a one-line ValueError): --finetune and
    --eval-only read the file named, on every rank; a resume reads this rank's latest file of one save."""
    path, resume = Path(args.checkpoint), not (args.finetune or args.eval_only)
    ckpt = load_checkpoint(path, mmap=resume and dist.rank > 0)  # rank r > 0 reads rank 0's replay no further
    for flag in SHAPE_FLAGS:
        saved, this, name = ckpt["args"][flag], getattr(args, flag), "--" + flag.replace("_", "-")
        if saved != this:
            raise ValueError(
                f"checkpoint was made with {name} {saved}, this run has {this}; pass {name} {saved}"
            )
    if not args.finetune and ckpt["tasks"] != tasks:
        raise ValueError(f"checkpoint was trained on tasks {ckpt['tasks']}; use --finetune for other tasks")
    if not resume:
        return ckpt
    if "buffer" not in ckpt:
        raise ValueError(f"'{path}' holds no replay; resume from latest.pt, or use --finetune or --eval-only")
    if ckpt["world_size"] != dist.world_size:
        raise ValueError(
            f"'{path}' was written with world size {ckpt['world_size']} and this run has {dist.world_size}: "
            f"resume with torchrun --nproc-per-node {ckpt['world_size']} (1: without torchrun), or use "
            "--finetune or --eval-only"
        )
    if dist.rank == 0:
        return ckpt
    own = path.with_name(f"{path.stem}.rank{dist.rank}{path.suffix}")
    mine, step = load_checkpoint(own), ckpt["counters"]["global_step"]
    if mine["counters"]["global_step"] != step:
        raise ValueError(
            f"'{own}' is of step {mine['counters']['global_step']} and '{path}' of step {step}: resume from "
            "the latest files of one save"
        )
    return mine


def seed_everything(seed: int):
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


# --- torchrun: data parallelism -----------------------------------------------------------------------------


@dataclass
class Dist:
    """This process's place in a torchrun job (rank 0 of 1 without it); `group`: the objects' gloo group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    group: object = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0


SINGLE_PROCESS = Dist()


@torch.compiler.disable  # a collective: dynamo graph-breaks around it and runs it eagerly
def average_gradients(params: list[torch.Tensor], world_size: int):
    """Gradients averaged over the ranks in one flat all-reduce. Every rank's loss is the mean over its equal share
    of the batch, so the average is the gradient of the global-batch mean loss (the single-process update)."""
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    flat = torch.cat([p.grad.reshape(-1) for p in params])
    torch_dist.all_reduce(flat)
    flat.div_(world_size)
    for p, mean in zip(params, flat.split([p.numel() for p in params]), strict=True):
        p.grad.copy_(mean.view_as(p))


@torch.compiler.disable  # a collective: dynamo graph-breaks around it and runs it eagerly
def all_gather(x: torch.Tensor) -> torch.Tensor:
    """Every rank's rows of a per-row tensor, concatenated in rank order (no host sync)."""
    out = x.new_empty((torch_dist.get_world_size() * x.shape[0], *x.shape[1:]))
    torch_dist.all_gather_single(out, x.contiguous())
    return out


def all_gather_object(obj, dist: Dist) -> list:
    """Every rank's `obj` (a host value), in rank order, on every rank."""
    if dist.world_size == 1:
        return [obj]
    out = [None] * dist.world_size
    torch_dist.all_gather_object(out, obj, group=dist.group)
    return out


def gather_to_main(obj, dist: Dist) -> list | None:
    """Every rank's `obj` in rank order on rank 0, None elsewhere."""
    if dist.world_size == 1:
        return [obj]
    out = [None] * dist.world_size if dist.is_main else None
    torch_dist.gather_object(obj, out, dst=0, group=dist.group)
    return out


# --- CUDA graphs, host-to-device copies ---------------------------------------------------------------------


class CudaGraphed:
    """`fn(*args)` replayed as a CUDA graph per key: the non-tensor arguments, the tensors' shapes and dtypes.
    A key's first `warmup` calls run eagerly on a side stream (optimizer state, cuBLAS workspaces,
    compilation); the next captures fn on static copies of its tensors, later ones copy theirs in. The outputs
    are the graph's own, overwritten by the key's next call. fn updates its state in place, without host
    syncs. Each graph has a memory pool of its own: graphs that share one could hand one graph's live buffers
    (a gradient another capture freed) to another's outputs; private pools cost memory, not correctness, and
    need no output copies."""

    def __init__(self, fn, warmup: int = 3):
        self.fn, self.warmup = fn, warmup
        self.graphs: dict = {}  # key -> (graph, static inputs, static outputs)
        self.calls: dict = {}  # key -> eager calls so far

    def __call__(self, *args):
        key = tuple((a.shape, a.dtype) if isinstance(a, torch.Tensor) else a for a in args)
        if key in self.graphs:
            graph, static_args, out = self.graphs[key]
            for static, arg in zip(static_args, args, strict=True):
                if isinstance(static, torch.Tensor):
                    static.copy_(arg)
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
        static_args = tuple(a.clone() if isinstance(a, torch.Tensor) else a for a in args)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = self.fn(*static_args)
        self.graphs[key] = (graph, static_args, out)
        graph.replay()  # capturing ran nothing: this call's work
        return out


class HostToDevice:
    """Host observations to the training device, in one place: on CUDA through a pinned buffer, rewritten once
    the last non-blocking copy out of it is done; elsewhere a copy (the tensor outlives the env's next step).
    A tensor (what an --obs rgb env returns) passes through."""

    def __init__(self, device):
        self.device = torch.device(device)
        self.pinned: torch.Tensor | None = None  # flat, grown to the largest call
        self.copied = torch.cuda.Event() if self.device.type == "cuda" else None

    def __call__(self, array) -> torch.Tensor:
        if isinstance(array, torch.Tensor):
            return array
        if self.copied is None:
            return torch.tensor(array, dtype=torch.float32, device=self.device)
        self.copied.synchronize()  # returns at once before the first copy
        if self.pinned is None or self.pinned.numel() < array.size:
            self.pinned = torch.empty(array.size, dtype=torch.float32, pin_memory=True)
        host = self.pinned[: array.size].view(array.shape)
        host.numpy()[...] = array
        out = host.to(self.device, non_blocking=True)
        self.copied.record()
        return out


# --- validation and the command line ------------------------------------------------------------------------


def validate(args: Args, dist: Dist):
    """Every range and combination of flags, before anything is built (a one-line ValueError)."""
    a = args
    at_least = [(0, "total_timesteps utd learning_starts eval_every constrained_start constrained_final")]
    at_least += [(0, "keep_checkpoints")]
    at_least += [(1, "save_every eval_episodes envs_per_task batch_size buffer_size log_every horizon")]
    at_least += [(1, "iterations frame_stack video_every"), (2, "num_bins")]
    for minimum, names in at_least:
        for name in names.split():
            value = getattr(args, name)
            if value is not None and value < minimum:  # None: the default
                raise ValueError(f"--{name.replace('_', '-')} must be >= {minimum}, got {value}")
    latent_dim, has_cuda = MODEL_SIZES[a.model_size]["latent_dim"], torch.cuda.is_available()
    cuda, one_process = a.device == "cuda" or (a.device == "auto" and has_cuda), dist.world_size == 1
    checks = {
        "--num-pi-trajs must be in [0, --num-samples)": 0 <= a.num_pi_trajs < a.num_samples,
        "--num-elites must be in [1, --num-samples]": 1 <= a.num_elites <= a.num_samples,
        "need 0 < --min-std <= --max-std": 0 < a.min_std <= a.max_std,
        "--tau must be in [0, 1]": 0 <= a.tau <= 1,
        "--simnorm-dim must divide the latent dim": latent_dim % a.simnorm_dim == 0,
        "--finetune and --eval-only need --checkpoint": not (a.finetune or a.eval_only) or a.checkpoint,
        "--finetune and --eval-only are exclusive": not (a.finetune and a.eval_only),
        "--dist-timeout must be > 0": a.dist_timeout > 0,
        f"--batch-size {a.batch_size} is not divisible by the {dist.world_size} processes (each rank samples an "
        "equal share of the global batch)": a.batch_size % dist.world_size == 0,
        # the update's collectives cannot be captured
        "--cudagraphs runs in one process; under torchrun use --compile": not a.cudagraphs or one_process,
        "--device cuda requested but CUDA is not available; valid: auto, cpu": a.device != "cuda" or has_cuda,
        "--cudagraphs needs CUDA (this run's device is cpu); on CPU use --compile": not a.cudagraphs or cuda,
    }
    for message, ok in checks.items():
        if not ok:
            raise ValueError(message)


def free_memory(device: torch.device) -> int:
    """Bytes free for new allocations: CUDA's free memory, or the kernel's MemAvailable on the CPU."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    with open("/proc/meminfo") as f:
        fields = dict(line.split(":", 1) for line in f)
    return int(fields["MemAvailable"].split()[0]) * 1024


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
