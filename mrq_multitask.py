"""Multitask MR.Q: model-based representations for Q-learning, conditioned on language task embeddings.

MR.Q (Fujimoto et al., 2025, "Towards General-Purpose Model-Free Reinforcement Learning") learns a state
encoder zs = f(s) and a state-action encoder zsa = g(zs, za(a)) whose linear model head predicts the next
latent, the reward and termination; TD3-style value functions and a deterministic policy act on these
embeddings (no planning). The multitask port (ScaleMRL, Obando-Ceron et al.; evaluated on MMBench against
Newt, Hansen et al., 2025) conditions f and the policy on a frozen task embedding e (`--embedding`: MMBench's
own 512-d vectors by default), pads observations to 128 and actions to 16 dims (a finetune on other tasks
keeps the shapes), trains one env per task with per-task discounts and action masks, and uses EMA targets. One
task under `--preset original` builds MR.Q's own networks (`--native-shapes`: native sizes, no task input;
3,847,237 parameters on cartpole-balance, as facebookresearch/MRQ). Under `--obs rgb` f reads [s, phi, e], phi
the frozen DINOv2 features of the rendered frames (Newt's encoder input); the other networks are unchanged.

Losses (H_e / H_q = encoder / Q horizon, m_t = prod_{j<t} (1 - d_j), sg = no gradient, bar = target network,
min_2 = over 2 random members of the num_q):

    L_enc = sum_{t<H_e} m_t * [ w_dyn * ||zhat_{t+1} - sg(fbar(s_{t+1}, e))||^2
                                + w_r * CE(rhat_t, twohot(r_t)) + w_d * (dhat_t - d_t)^2 ],
            zhat_0 = f(s_0, e), (dhat_t, zhat_{t+1}, rhat_t) = head(g(zhat_t, a_t))
    y     = [ sum_{t<H_q} gamma_k^t m_t r_t + m_{H_q} gamma_k^{H_q} sbar min_2 Qbar(gbar(zbar, a')) ] / s,
            zbar = fbar(s_{H_q}, e), a' = mask_k * clip(pibar(zbar, e) + clip(N(0, 0.2^2), +-0.3), +-1)
    L_Q   = mean_i Huber(Q_i(sg zsa), y)  (twin scalar, original)  or  mean_i CE(Q_i(sg zsa), twohot(y))
    L_pi  = -mean(Q_avg(g(sg zs, a)) / S) + w_pre mean_valid(pre^2),  a = mask_k tanh(pre), pre = pi(sg zs, e)

s / sbar: MR.Q's reward scale (the buffer's mean |r|, refreshed every target period; sbar one period behind).
S: Newt's RunningScale (EMA of the P95 - P5 range of the batch Q, at least 1). Replay: windows of consecutive
steps of one episode. `--sampling episodes` is torchrl's SliceSampler (Newt, ScaleMRL: an episode uniformly,
then a window in it, so a task's share is ~ 1 / its episode length); `--sampling windows` is MR.Q's (every
window alike, or with `--prioritized` LAP: p = max(max_i |Q_i - y|, min_priority)^alpha, new steps at the
running maximum).

| `--preset` (each      | mmbench (ScaleMRL, tdmpc2/config.py)   | original (facebookresearch/MRQ, MRQ.py)  |
| value is a flag too)  |                                        |                                          |
|-----------------------|----------------------------------------|------------------------------------------|
| arch                  | newt: NormedLinear + Mish, SimNorm zs, | mrq: affine-free LN + ELU (policy ReLU), |
|                       | trunc-normal(0.02) init                | zs = LN + ELU, Xavier (ReLU gain) init   |
| Q / reward two-hot    | num_q by size, 101 symlog bins / 101   | twin scalar, Huber / 65 raw-space bins   |
| targets               | EMA, tau 0.01, an encoder step per     | hard copy every 250 updates, then 250    |
|                       | RL update on its batch                 | encoder updates on fresh batches         |
| value normalisation   | newt (RunningScale in the policy loss) | mrq (lagged buffer mean |r|)             |
| batch / buffer        | 1024 / 10M, episodes, no LAP (1)       | 256 / 1M, windows, LAP (0.4, min 1)      |
| enc / Q horizon       | 5 / 5                                  | 5 / 3                                    |
| lr / enc lr / clips   | 3e-4 / x 0.3 / encoder 20, value 20    | 3e-4 / x 1/3 / encoder off, value 20     |
| utd / discount        | 0.075 / per task (envs.py)             | 1 / 0.99                                 |
| learning starts       | 5 x num_envs x longest episode         | 10,000                                   |
| total timesteps       | 10M                                    | 500k (MR.Q's DMC budget)                 |
| both: weight decay 1e-4, exploration 0.2, target noise 0.2 clipped at 0.3, dyn / reward / done             |
| weights 1 / 0.1 / 0.1, pre-activation weight 1e-5, za 256, two-hot range [-10, 10]                         |

(1) ScaleMRL samples episodes; with its unnormalised distributional Q a min priority of 1 would be arbitrary.

Model sizes: Newt's (tdmpc2/common/__init__.py; MODEL_SIZES). arch newt: encoder max(num_enc_layers - 1, 1)
hidden layers of enc_dim, zsa / policy / Q 2 of mlp_dim; arch mrq (MR.Q at base = 512 everywhere): encoder 2 of
mlp_dim, Q 3, twin Q; zs and zsa of latent_dim.

Deviations, on purpose: the multi-step return masks rewards after a termination by the product of earlier
not-done flags (the original multiplies each reward by its own flag); replay actions are stored multiplied by
the task's action mask, so padded dims never reach za; the policy's Q is the mean of 2 members (random ones
when num_q > 2; ScaleMRL uses member 0); LAP priorities use the TD error of the replayed action (MR.Q's code
reuses the policy action's Q). The buffer keeps the open episode's complete windows sampleable (Newt stores an
episode once it ended) and a truncated episode's last complete window; a window past a termination repeats the
episode's final record (the losses mask it; the original reads what follows in the ring). The buffer is capped
at what the run can fill and keeps at least one whole episode per env. A resumed run restarts its envs.
"""

from __future__ import annotations

import csv
import dataclasses
import difflib
import importlib.metadata
import importlib.util
import json
import os
import random
import signal
import subprocess
import sys
import time
import typing
from dataclasses import dataclass
from datetime import timedelta
from typing import Annotated, Literal, NamedTuple

import numpy as np
import torch
import torch.distributed as tdist
import torch.nn as nn
import torch.nn.functional as F
import tyro
from tqdm import tqdm

import envs


@dataclass
class Args:
    exp_name: str = "mrq_multitask"
    """name of the experiment (first part of the default run dir)"""
    suite: Literal[envs.SUITE_NAMES] = "dmcontrol"
    """MMBench suite, or mixture of suites (soup: the 200 training tasks), to train on"""
    tasks: list[str] | None = None
    """explicit task list; overrides --suite; one task = a single-task run"""
    preset: Literal["mmbench", "original"] = "mmbench"
    """hyperparameter preset: the multitask MR.Q of the paper, or MR.Q's own single-task values"""
    model_size: Literal["small", "base", "large", "xlarge"] = "base"
    """network widths/depths (MODEL_SIZES, Newt's)"""
    embedding: Literal["mmbench", "minilm", "clip", "onehot"] = "mmbench"
    """task conditioning: MMBench's own 512-d vectors, minilm (384-d, any task), clip (local weights), onehot"""
    native_shapes: bool | None = None
    """MR.Q's own networks: native obs/action sizes, no task input (None: True for one task under --preset original)"""
    envs_per_task: int = 1
    """parallel training envs per task"""
    total_timesteps: int = 10_000_000
    """environment steps over all envs"""
    learning_starts: int | None = None
    """env steps of uniform random actions before the first update (None: 5 x num_envs x longest episode)"""
    utd: float = 0.075
    """gradient updates per env step, counted over all envs; fractions accumulate"""
    seed: int = 1
    """seeds python, numpy, torch and the envs"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto = CUDA when available"""
    torch_threads: int = 0
    """CPU threads for torch (0: $OMP_NUM_THREADS if set, else all cores)"""
    eval_every: int | None = None
    """env steps between evaluations (None: 10,000 per env, Newt's protocol; 0: only at the end)"""
    eval_episodes: int = 2
    """evaluation episodes per task"""
    log_every: int = 5_000
    """env steps between train.csv rows (metrics are read from the device only then)"""
    save_every: int | None = None
    """env steps between checkpoints (None: every 5 evaluations); the last one is always written"""
    keep_checkpoints: int = 0
    """checkpoints/step_N.pt files kept, the newest (0: all); latest.pt is always kept"""
    run_dir: str | None = None
    """output directory (default runs/{exp_name}__{suite or task}__{seed}__{unix time})"""
    checkpoint: str | None = None
    """checkpoint to resume (same tasks and networks), or to load with --finetune / --eval-only"""
    finetune: bool = False
    """with --checkpoint: load the network weights only and start a fresh run on --tasks"""
    eval_only: bool = False
    """with --checkpoint: evaluate and exit"""
    track: bool = False
    """log to Weights & Biases"""
    wandb_project_name: Annotated[str, tyro.conf.arg(aliases=("--wandb-project",))] = "mmbench"
    """Weights & Biases project"""
    wandb_entity: str | None = None
    """Weights & Biases entity (team); None: your default"""
    torch_deterministic: bool = True
    """torch.backends.cudnn.deterministic (CUDA convolutions, e.g. the vision encoder's patch embedding)"""
    compile: bool = False
    """torch.compile the whole update (losses, backward, clips, optimiser steps, target EMA) and acting"""
    cudagraphs: bool = False
    """replay the update and acting as CUDA graphs (CUDA, one process; with or without --compile)"""
    bf16: bool = False
    """bf16 autocast of the networks' forward passes in the update and acting (weights, grads, optimiser fp32)"""
    matmul_precision: Literal["highest", "high", "medium"] = "highest"
    """float32 matmul precision: highest = exact fp32; high/medium allow TF32 on CUDA, medium bf16 (AMX) on CPU"""
    probe_size: int = 256
    """probe states per task for the representation metrics (drawn once from the replay buffer, then kept)"""
    save_features: bool = False
    """write <run_dir>/features.npz (probe zs, task ids and names) at the end of the run"""
    dist_timeout: float = 600.0
    """seconds a process waits for the others in a collective before the whole job fails (torchrun only)"""
    obs: Literal["state", "rgb"] = "state"
    """network input: the state, or the state and frozen DINOv2 features of a 224 x 224 frame (Newt's rgb)"""
    vision_model: str = envs.VISION_MODEL
    """--obs rgb: a model in the local Hugging Face cache, or a folder with config.json and weights (never downloaded)"""
    frame_stack: int = 1
    """--obs rgb: feature vectors of this many consecutive frames per observation (Newt stacks features)"""
    vision_bf16: bool = False
    """--obs rgb: run DINOv2 under bf16 autocast (CUDA only; Newt runs it in float32)"""
    capture_video: bool = False
    """record one evaluation episode per task as runs/<run>/videos/<task>/step_N.mp4 (also TensorBoard / W&B)"""
    video_every: int = 1
    """with --capture-video: record at every k-th evaluation (evaluation n = step // eval_every; the last always)"""

    # --- preset values -------------------------------------------------------------------------------------
    arch: Literal["newt", "mrq"] = "newt"
    """layer layout, activations, norms, zs normalisation and init (see the docstring)"""
    num_q: int = 0
    """Q ensemble size (0: from the model size under arch newt, 2 under arch mrq)"""
    q_bins: int = 101
    """bins of the distributional Q (0: scalar Q with Huber loss)"""
    reward_bins: int = 101
    """bins of the reward two-hot"""
    twohot_symlog: bool = True
    """two-hot interpolation in symlog space (Newt) rather than in raw reward space (MR.Q)"""
    twohot_range: float = 10.0
    """two-hot support is symexp(linspace(-range, range, bins))"""
    value_norm: Literal["newt", "mrq", "none"] = "newt"
    """newt: RunningScale of Q in the policy loss; mrq: Q targets in units of the buffer's mean |r|"""
    target_update: Literal["ema", "hard"] = "ema"
    """ema: soft target update every step; hard: copy every target_update_freq updates with an encoder burst"""
    target_update_freq: int = 250
    """updates per target period (hard copies, encoder burst, reward-scale refresh)"""
    tau: float = 0.01
    """EMA rate of the targets"""
    batch_size: int = 1024
    """replay batch size (the global batch: under torchrun each rank samples batch_size / world_size)"""
    buffer_size: int = 10_000_000
    """replay capacity in transitions over all envs, capped at what the run can fill (+ a record per episode end)"""
    sampling: Literal["episodes", "windows"] = "episodes"
    """replay: episodes = an episode uniformly, then a window in it (Newt/ScaleMRL); windows = uniform windows (MR.Q)"""
    discount: Annotated[float | None, tyro.conf.arg(aliases=("--gamma",))] = None
    """discount for every task (None: each task's own, from envs.py)"""
    enc_horizon: int = 5
    """steps of the latent-model unroll in the encoder loss"""
    q_horizon: int = 5
    """steps of the multi-step TD target"""
    lr: Annotated[float, tyro.conf.arg(aliases=("--learning-rate",))] = 3e-4
    """learning rate of the value and policy (AdamW)"""
    enc_lr_scale: float = 0.3
    """encoder learning rate = lr x this"""
    weight_decay: float = 1e-4
    """AdamW weight decay (all networks)"""
    enc_grad_clip: float = 20.0
    """encoder gradient-norm clip (0: off)"""
    value_grad_clip: float = 20.0
    """value gradient-norm clip (0: off)"""
    exploration_noise: float = 0.2
    """std of the Gaussian action noise when acting"""
    target_policy_noise: float = 0.2
    """std of the target policy smoothing noise"""
    noise_clip: float = 0.3
    """clip of the target policy smoothing noise"""
    dyn_weight: float = 1.0
    """weight of the latent dynamics loss"""
    reward_weight: float = 0.1
    """weight of the reward cross-entropy"""
    done_weight: float = 0.1
    """weight of the termination loss (only once a termination was stored)"""
    pre_activ_weight: float = 1e-5
    """weight of the policy pre-activation penalty"""
    za_dim: int = 256
    """action embedding width"""
    prioritized: bool = False
    """LAP prioritised replay (needs --sampling windows)"""
    alpha: float = 0.4
    """LAP exponent"""
    min_priority: float = 1.0
    """LAP lower clip of the TD error"""


# facebookresearch/MRQ's values: networks, targets, replay, schedule (the Args defaults are the mmbench column)
ORIGINAL = dict(arch="mrq", num_q=2, q_bins=0, reward_bins=65, twohot_symlog=False, value_norm="mrq")
ORIGINAL |= dict(target_update="hard", q_horizon=3, enc_lr_scale=1 / 3, enc_grad_clip=0.0, discount=0.99)
ORIGINAL |= dict(batch_size=256, buffer_size=1_000_000, sampling="windows", prioritized=True)
ORIGINAL |= dict(utd=1.0, learning_starts=10_000, total_timesteps=500_000)
PRESETS = {"mmbench": {}, "original": ORIGINAL}
MODEL_SIZES = {
    "small": dict(enc_dim=128, mlp_dim=256, latent_dim=384, num_enc_layers=2, num_q=3),
    "base": dict(enc_dim=256, mlp_dim=512, latent_dim=512, num_enc_layers=2, num_q=5),
    "large": dict(enc_dim=1024, mlp_dim=1024, latent_dim=512, num_enc_layers=3, num_q=5),
    "xlarge": dict(enc_dim=2048, mlp_dim=2048, latent_dim=704, num_enc_layers=4, num_q=7),
}
ARCHS = {  # what --arch switches, besides the layer layout of network_dims()
    "newt": dict(act="mish", policy_act="mish", ln_affine=True, zs_act="simnorm", init="trunc_normal"),
    "mrq": dict(act="elu", policy_act="relu", ln_affine=False, zs_act="elu", init="xavier"),
}
SIMNORM_DIM = 8
METRICS = ("encoder_loss", "dyn_loss", "reward_loss", "done_loss", "value_loss", "policy_loss")
METRICS += ("q_mean", "reward_scale", "policy_scale")


def network_dims(args: Args) -> dict:
    s = MODEL_SIZES[args.model_size]
    if args.arch == "mrq":  # MR.Q's own layout
        hidden, value_layers, num_q = [s["mlp_dim"]] * 2, 3, args.num_q or 2
    else:
        hidden, value_layers = [s["enc_dim"]] * max(s["num_enc_layers"] - 1, 1), 2
        num_q = args.num_q or s["num_q"]
    dims = dict(enc_hidden=hidden, value_layers=value_layers, mlp_dim=s["mlp_dim"], zs_dim=s["latent_dim"])
    return dict(dims, num_q=num_q)


# ==============================================================================================================
# Networks
# ==============================================================================================================


def symlog(x: torch.Tensor) -> torch.Tensor:
    return x.sign() * x.abs().log1p()


def symexp(x: torch.Tensor) -> torch.Tensor:
    return x.sign() * x.abs().expm1()


class TwoHot:
    """Two-hot encoding on bins symexp(linspace(-r, r, n)): interpolated in symlog space (Newt) or raw space (MR.Q)."""

    def __init__(self, num_bins: int, value_range: float, symlog_space: bool, device: torch.device):
        self.support = torch.linspace(-value_range, value_range, num_bins, device=device)
        self.bins = symexp(self.support)
        self.symlog_space = symlog_space
        self.grid = self.support if symlog_space else self.bins

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        c = symlog(x) if self.symlog_space else x
        k = (torch.searchsorted(self.grid, c.contiguous(), right=True) - 1).clamp(0, len(self.grid) - 2)
        lo, hi = self.grid[k], self.grid[k + 1]
        w = ((c - lo) / (hi - lo)).clamp(0, 1).unsqueeze(-1)
        out = torch.zeros(*x.shape, len(self.grid), device=x.device)
        return out.scatter(-1, k.unsqueeze(-1), 1 - w).scatter_add(-1, k.unsqueeze(-1) + 1, w)

    def decode(self, logits: torch.Tensor) -> torch.Tensor:
        p = logits.softmax(-1)
        return symexp((p * self.support).sum(-1)) if self.symlog_space else (p * self.bins).sum(-1)

    def cross_entropy(self, logits: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return -(self.encode(x) * logits.log_softmax(-1)).sum(-1)


class SimNorm(nn.Module):
    """Softmax over groups of SIMNORM_DIM latent dims (TD-MPC2)."""

    def forward(self, x):
        return x.unflatten(-1, (-1, SIMNORM_DIM)).softmax(-1).flatten(-2)


ACTIVATIONS = {"elu": nn.ELU, "mish": nn.Mish, "relu": nn.ReLU, "simnorm": SimNorm}


def init_weight(w: torch.Tensor, scheme: str):
    if scheme == "xavier":
        nn.init.xavier_uniform_(w, gain=nn.init.calculate_gain("relu"))
    else:
        nn.init.trunc_normal_(w, std=0.02)


class MLP(nn.Module):
    """Linear -> [LN -> act -> Linear]*, optionally ending in LN -> out_act; input [x, e_task] when task_dim > 0.

    The first layer on [x, e] is computed as W_x x + (W_e E + b)[task]: the same function as a Linear on the
    concatenation, but the embedding half costs one row per task instead of one per sample. x may be narrower
    than in_dim (the zero padding of the observations cut off): the missing columns would multiply zeros. With
    `feature_dim` (--obs rgb), x = [state, features] and the features take the last feature_dim of in_dim's columns.
    """

    def __init__(self, in_dim, hidden, out_dim, act, affine, init, out_act=None, task_dim=0, feature_dim=0):
        super().__init__()
        dims = [in_dim + task_dim, *hidden, out_dim]
        self.in_dim, self.task_dim, self.feature_dim = in_dim, task_dim, feature_dim
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))
        n_norms = len(hidden) + (out_act is not None)
        self.norms = nn.ModuleList(nn.LayerNorm(d, elementwise_affine=affine) for d in dims[1 : 1 + n_norms])
        self.act, self.out_act = ACTIVATIONS[act](), ACTIVATIONS[out_act]() if out_act else None
        for lin in self.linears:
            init_weight(lin.weight, init)
            nn.init.zeros_(lin.bias)

    def forward(self, x, task=None, emb=None):
        first, k = self.linears[0], self.feature_dim
        w = first.weight
        if k:  # the state's columns from the left, the features' at the end of in_dim
            features = F.linear(x[..., -k:], w[:, self.in_dim - k : self.in_dim])
            h = F.linear(x[..., :-k], w[:, : x.shape[-1] - k]) + features
        elif self.task_dim:
            h = F.linear(x, w[:, : x.shape[-1]])
        else:
            h = first(x)
        if self.task_dim:
            # an embedding lookup, not table[task]: the backward of advanced indexing is a serial
            # index_put (about 1.4 ms for 256 rows on 2 cores), the embedding backward ~0.06 ms
            h = h + F.embedding(task, F.linear(emb, w[:, self.in_dim :], first.bias))
        elif k:
            h = h + first.bias
        for norm, lin in zip(self.norms, self.linears[1:], strict=False):
            h = lin(self.act(norm(h)))
        return self.out_act(self.norms[-1](h)) if self.out_act else h


class QEnsemble(nn.Module):
    """num_q MLPs on zsa evaluated together: stacked weights (E, in, out) and one batched matmul per layer."""

    def __init__(self, num_q, in_dim, hidden, layers, out_dim, act, ln_affine, init):
        super().__init__()
        dims = [in_dim] + [hidden] * layers + [out_dim]
        pairs = zip(dims[:-1], dims[1:], strict=True)
        self.weights = nn.ParameterList(nn.Parameter(torch.empty(num_q, a, b)) for a, b in pairs)
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(num_q, 1, b)) for b in dims[1:])
        norms = range(layers * ln_affine)
        self.ln_w = nn.ParameterList(nn.Parameter(torch.ones(num_q, 1, hidden)) for _ in norms)
        self.ln_b = nn.ParameterList(nn.Parameter(torch.zeros(num_q, 1, hidden)) for _ in norms)
        self.act, self.num_q = ACTIVATIONS[act](), num_q
        for w in self.weights:
            for member in w.data:
                init_weight(member.T, init)

    def forward(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        """(B, in) -> (E, B, out); `members` evaluates only those (targets and the policy need two)."""
        pick = (lambda p: p) if members is None else (lambda p: p[members])
        h = x.expand(self.num_q if members is None else len(members), *x.shape)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(pick(b), h, pick(w))
            if i < last:
                h = F.layer_norm(h, h.shape[-1:])
                if len(self.ln_w):
                    h = torch.addcmul(pick(self.ln_b[i]), h, pick(self.ln_w[i]))
                h = self.act(h)
        return h


def network_io(native_shapes: bool, obs_dim: int, action_dim: int, task_dim: int, rgb_dim: int = 0) -> dict:
    """The networks' widths. Padded (multitask): every MMBench task fits (obs 128, action 16) and the embedding is an
    input, so a finetune on other tasks keeps the shapes. Native: MR.Q's own. rgb: the stacked features' width."""
    if native_shapes:
        io = dict(obs=obs_dim, action=action_dim, task=0)
    else:
        io = dict(obs=envs.MAX_OBS_DIM, action=envs.MAX_ACTION_DIM, task=task_dim)
    return dict(io, rgb=rgb_dim) if rgb_dim else io


class Encoder(nn.Module):
    """zs = f(s, e), za = ELU(W a), zsa = g(zs, za), and the linear model head on zsa -> (done, next zs, reward)."""

    def __init__(self, dims: dict, arch: dict, io: dict, za_dim: int, reward_bins: int):
        super().__init__()
        zs, mlp, common = dims["zs_dim"], dims["mlp_dim"], (arch["act"], arch["ln_affine"], arch["init"])
        rgb = io.get("rgb", 0)  # --obs rgb: f(s, e) reads [state, image features] (Newt's encoder input)
        inputs = dict(task_dim=io["task"], feature_dim=rgb)
        self.f = MLP(io["obs"] + rgb, dims["enc_hidden"], zs, *common, out_act=arch["zs_act"], **inputs)
        self.za = nn.Linear(io["action"], za_dim)
        self.g = MLP(zs + za_dim, [mlp, mlp], zs, *common)
        self.head = nn.Linear(zs, 1 + zs + reward_bins)
        for lin in (self.za, self.head):
            init_weight(lin.weight, arch["init"])
            nn.init.zeros_(lin.bias)
        self.split = (1, zs, reward_bins)

    def zs(self, obs, task, emb):
        return self.f(obs, task, emb)

    def zsa(self, zs, action):
        # actions are as wide as the run's widest task: the padded columns of W would multiply zeros
        za = F.elu(F.linear(action, self.za.weight[:, : action.shape[-1]], self.za.bias))
        return self.g(torch.cat([zs, za], -1))

    def model(self, zsa):
        done, next_zs, reward = self.head(zsa).split(self.split, -1)
        return done.squeeze(-1), next_zs, reward


class Policy(nn.Module):
    """Deterministic a = mask_k * tanh(pi(zs, e)) on the run's action width; also returns the pre-activation."""

    def __init__(self, dims: dict, arch: dict, io: dict):
        super().__init__()
        mlp, common = dims["mlp_dim"], (arch["policy_act"], arch["ln_affine"], arch["init"])
        self.net = MLP(dims["zs_dim"], [mlp, mlp], io["action"], *common, task_dim=io["task"])

    def forward(self, zs, task, emb, mask):
        pre = self.net(zs, task, emb)[..., : mask.shape[-1]]  # outputs past the widest task act on nothing
        return pre.tanh() * mask, pre


# ==============================================================================================================
# Losses and the update
# ==============================================================================================================


def multi_step_return(reward, not_done, gamma):
    """(R, bootstrap factor) of an H-step window: R = sum_t gamma^t m_t r_t, factor = m_H gamma^H."""
    horizon = reward.shape[1]
    alive = torch.cumprod(not_done, 1)
    m = torch.cat([torch.ones_like(alive[:, :1]), alive[:, :-1]], 1)
    disc = gamma.unsqueeze(1) ** torch.arange(horizon, device=reward.device)
    return (disc * m * reward).sum(1), alive[:, -1] * gamma**horizon


def lap_priority(td_abs: torch.Tensor, min_priority: float, alpha: float) -> torch.Tensor:
    return td_abs.clamp_min(min_priority).pow(alpha)


def quantiles(x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """torch.quantile(x, q) of a 1-D x without NaNs (linear rule, the same float32 arithmetic), all on the device:
    torch.quantile validates q on the host, which a CUDA graph cannot hold."""
    ranks = q * (x.shape[0] - 1)
    below = ranks.long()
    ordered = x.sort().values
    return ordered[below].lerp(ordered[ranks.ceil().long()], ranks - below)


@torch.compiler.disable  # a generator argument is outside what the compiled losses trace
def members_from(num_q: int, generator: torch.Generator) -> torch.Tensor:
    return torch.randperm(num_q, generator=generator, device=generator.device)[:2]


class MRQAgent:
    """Online networks, their targets and optimisers, the three losses, and `update`, one RL update. Under torchrun
    each rank takes its batch_share of the global batch; gradients are averaged before the clip and every batch or
    buffer statistic is reduced where it is computed, so every rank takes the single-process step."""

    def __init__(self, args, emb, masks, discounts, obs_dim, device, dist=None, rgb_dim=0):
        self.args, self.device, self.dist = args, device, dist or Dist()
        self.batch_share = args.batch_size // self.dist.world_size
        # under torchrun the ensemble members come from a generator seeded alike on every rank (two_members)
        self.member_gen = torch.Generator(device).manual_seed(args.seed) if self.dist.world_size > 1 else None
        # the task tables; data are as wide as the run's widest task (obs_dim, action_dim)
        self.obs_dim, self.action_dim = obs_dim, int(np.asarray(masks).sum(1).max())
        self.rgb_dim, self.obs_width = rgb_dim, obs_dim + rgb_dim  # rgb: [state, stacked image features]
        self.io = network_io(bool(args.native_shapes), obs_dim, self.action_dim, np.shape(emb)[1], rgb_dim)
        self.emb = torch.as_tensor(emb, dtype=torch.float32, device=device)
        self.masks = torch.as_tensor(masks, dtype=torch.float32, device=device)[:, : self.action_dim]
        discounts = np.full(len(masks), args.discount) if args.discount is not None else discounts
        self.discounts = torch.as_tensor(discounts, dtype=torch.float32, device=device)

        self.dims, arch = network_dims(args), ARCHS[args.arch]
        self.nets, self.targets = self._build(arch), self._build(arch)
        for target, net in zip(self.targets, self.nets, strict=True):
            target.load_state_dict(net.state_dict())
            target.requires_grad_(False)
        self.encoder, self.value, self.policy = self.nets
        self.encoder_target, self.value_target, self.policy_target = self.targets
        self.online_params = [p for n in self.nets for p in n.parameters()]
        self.target_params = [p for n in self.targets for p in n.parameters()]
        self.encoder_params, self.value_params, self.policy_params = (list(n.parameters()) for n in self.nets)
        lrs = (args.lr * args.enc_lr_scale, args.lr, args.lr)
        # fused AdamW; `capturable` (--cudagraphs) keeps the step counts on the device
        adamw = dict(weight_decay=args.weight_decay, fused=True, capturable=args.cudagraphs)
        self.encoder_opt, self.value_opt, self.policy_opt = (
            torch.optim.AdamW(n.parameters(), lr, **adamw) for n, lr in zip(self.nets, lrs, strict=True)
        )
        self.reward_twohot = TwoHot(args.reward_bins, args.twohot_range, args.twohot_symlog, device)
        self.q_twohot = TwoHot(max(args.q_bins, 2), args.twohot_range, args.twohot_symlog, device)
        # MR.Q's (scale, target scale) start at (1, 0); the first period start shifts them to (mean |r|, 1)
        self.reward_scale = torch.ones((), device=device)
        self.target_reward_scale = torch.full((), 0.0 if args.value_norm == "mrq" else 1.0, device=device)
        self.quantiles = torch.tensor([0.05, 0.95], device=device)
        self.policy_scale = torch.ones((), device=device)
        self.updates = 0
        # persistent tensors the update writes in place (read at log steps; a CUDA graph writes them too)
        self.metrics = {k: torch.zeros((), device=device) for k in METRICS}
        # the update's tensor functions and acting: --compile compiles them whole (backward and optimiser steps
        # included), --cudagraphs replays them as CUDA graphs
        fns = (self._update_batch, self._encoder_step, self._act)
        if args.compile:
            fns = tuple(torch.compile(f) for f in fns)
        if args.cudagraphs:
            fns = tuple(CudaGraphed(f) for f in fns)
        self.update_batch, self.encoder_step, self.act_fn = fns

    def _build(self, arch: dict) -> tuple[Encoder, QEnsemble, Policy]:
        a, d = self.args, self.dims
        encoder = Encoder(d, arch, self.io, a.za_dim, a.reward_bins)
        q_out, common = max(a.q_bins, 1), (arch["act"], arch["ln_affine"], arch["init"])
        value = QEnsemble(d["num_q"], d["zs_dim"], d["mlp_dim"], d["value_layers"], q_out, *common)
        return tuple(n.to(self.device) for n in (encoder, value, Policy(d, arch, self.io)))

    def autocast(self):
        """--bf16: bf16 autocast of the forward passes (off: a no-op context, float32 as the references); no
        cast-weight cache: a CUDA graph cannot hold autocast's cache across replays."""
        return torch.autocast(self.device.type, torch.bfloat16, enabled=self.args.bf16, cache_enabled=False)

    def two_members(self) -> torch.Tensor | None:
        """Two distinct random ensemble members (Newt's Q reduction); None (= both) for a twin Q. Under torchrun
        from member_gen, seeded alike on every rank, so all ranks pick the same two without a collective."""
        if self.value.num_q == 2:
            return None
        if self.member_gen is None:
            return torch.randperm(self.value.num_q, device=self.device)[:2]
        return members_from(self.value.num_q, self.member_gen)

    def decode_q(self, q):
        return q.squeeze(-1) if self.args.q_bins == 0 else self.q_twohot.decode(q)

    # --- the losses (functions of the batch and the current weights) -------------------------------------
    def encoder_loss(self, b: Batch, terminates):
        """L_enc on a window; also returns its three terms and the target latents fbar(s_1..H_e) (b.target_zs
        when the burst's cache has them), which the value target reuses."""
        a, h = self.args, self.args.enc_horizon
        task = b.task.unsqueeze(1).expand(-1, h)
        target_zs = b.target_zs
        if target_zs is None:
            with torch.no_grad():
                target_zs = self.encoder_target.zs(b.obs[:, 1 : h + 1], task, self.emb)
        zs = self.encoder.zs(b.obs[:, 0], b.task, self.emb)
        mask = torch.ones_like(b.reward[:, 0])
        dyn = rew = done = 0.0
        for t in range(h):
            pred_done, zs, pred_r = self.encoder.model(self.encoder.zsa(zs, b.action[:, t]))
            dyn = dyn + (((zs - target_zs[:, t]) ** 2).mean(-1) * mask).mean()
            rew = rew + (self.reward_twohot.cross_entropy(pred_r, b.reward[:, t]) * mask).mean()
            done = done + ((pred_done - (1 - b.not_done[:, t])) ** 2 * mask).mean()
            mask = mask * b.not_done[:, t]
        done = done * terminates  # MR.Q adds the done loss only once a termination was stored
        loss = a.dyn_weight * dyn + a.reward_weight * rew + a.done_weight * done
        return loss, (dyn, rew, done), target_zs

    def value_loss(self, b: Batch, target_zs_h=None):
        """L_Q against the H_q-step target y (target_zs_h: fbar(s_H_q) if the encoder loss computed it); also
        returns zs = f(s_0) for the policy and max_i |Q_i - y|, LAP's TD error."""
        a, h = self.args, self.args.q_horizon
        with torch.no_grad():
            gamma, mask = self.discounts[b.task], self.masks[b.task]
            if target_zs_h is None:
                target_zs_h = self.encoder_target.zs(b.obs[:, h], b.task, self.emb)
            noise = torch.randn_like(b.action[:, 0]) * a.target_policy_noise
            next_a, _ = self.policy_target(target_zs_h, b.task, self.emb, mask)
            next_a = (next_a + noise.clamp(-a.noise_clip, a.noise_clip)).clamp(-1, 1) * mask
            next_zsa = self.encoder_target.zsa(target_zs_h, next_a)
            next_q = self.decode_q(self.value_target(next_zsa, self.two_members())).min(0).values
            ret, boot = multi_step_return(b.reward[:, :h], b.not_done[:, :h], gamma)
            y = (ret + boot * next_q * self.target_reward_scale) / self.reward_scale
            zs = self.encoder.zs(b.obs[:, 0], b.task, self.emb)
            zsa = self.encoder.zsa(zs, b.action[:, 0])
        q = self.value(zsa)
        if a.q_bins == 0:
            loss = F.smooth_l1_loss(q.squeeze(-1), y.expand(q.shape[0], -1))
        else:
            loss = self.q_twohot.cross_entropy(q, y.expand(q.shape[0], -1)).mean()
        return loss, zs, (self.decode_q(q.detach()) - y).abs().max(0).values

    def policy_loss(self, zs, task):
        """L_pi's parts on sg(zs): the Q of the policy's action (the mean of two members) and the pre-activation
        penalty; the update divides Q by the running scale S, which it first updates with this batch's Q."""
        mask = self.masks[task]
        action, pre = self.policy(zs, task, self.emb, mask)
        q = self.decode_q(self.value(self.encoder.zsa(zs, action), self.two_members())).mean(0)
        return q, (pre**2 * mask).sum() / mask.sum()

    # --- the update --------------------------------------------------------------------------------------
    def update(self, buffer: ReplayBuffer):
        """One RL update on this rank's share of a fresh batch; at a target period's start first MR.Q's reward-scale
        refresh and, with hard targets, the copy and its encoder burst. No host syncs; every rank calls it alike."""
        a, horizon = self.args, max(self.args.enc_horizon, self.args.q_horizon)
        terminates = all_reduce(buffer.terminates, self.dist, "max")  # a termination stored on any rank
        if self.updates % a.target_update_freq == 0:
            if a.value_norm == "mrq":  # the target scale takes the last period's, the scale the buffer's now
                self.target_reward_scale.copy_(self.reward_scale)
                self.reward_scale.copy_(buffer.reward_scale(self.dist))
            if a.target_update == "hard":
                with torch.no_grad():
                    torch._foreach_copy_(self.target_params, self.online_params)
                latents = self.burst_latents(buffer)
                for start in buffer.sample_starts(self.batch_share, a.target_update_freq):
                    self.encoder_step(buffer.gather(start, horizon, latents), terminates)
        self.updates += 1
        start = buffer.sample_starts(self.batch_share)[0]
        td = self.update_batch(buffer.gather(start, horizon), terminates)
        if a.prioritized:
            buffer.update_priority(start, lap_priority(td, a.min_priority, a.alpha), self.dist)

    @torch.no_grad()
    def burst_latents(self, buffer: ReplayBuffer) -> torch.Tensor | None:
        """fbar(s) of every stored record, when a burst would encode more records than the buffer holds (its target
        encoder is fixed and no records arrive during it: the same numbers, less work); else None. Under torchrun
        each rank decides for its own buffer: the latents are the same either way, only the work differs."""
        a = self.args
        if buffer.num_envs * buffer.filled > a.target_update_freq * self.batch_share * a.enc_horizon:
            return None
        n = buffer.filled  # record (env, slot) is row env * filled + slot (ReplayBuffer.filled_row)
        obs = buffer.obs.view(buffer.num_envs, buffer.capacity, -1)[:, :n].reshape(-1, buffer.obs.shape[1])
        parts = zip(obs.split(16384), buffer.env_tasks.repeat_interleave(n).split(16384), strict=True)
        return torch.cat([self.encoder_target.zs(o, t, self.emb) for o, t in parts])

    def _optimizer_step(self, opt, loss, params, clip: float, inputs=None):
        opt.zero_grad(set_to_none=True)
        loss.backward(inputs=inputs)
        if self.dist.world_size > 1:  # before the clip: the global batch's gradient is clipped
            average_gradients(params, self.dist.world_size)
        if clip > 0:
            torch.nn.utils.clip_grad_norm_(params, clip)
        opt.step()

    def _encoder_step(self, b: Batch, terminates):
        with self.autocast():
            loss, (dyn, rew, done), target_zs = self.encoder_loss(b, terminates)
        self._optimizer_step(self.encoder_opt, loss, self.encoder_params, self.args.enc_grad_clip)
        for k, v in dict(encoder_loss=loss, dyn_loss=dyn, reward_loss=rew, done_loss=done).items():
            self.metrics[k].copy_(v.detach())
        return target_zs

    def _update_batch(self, b: Batch, terminates) -> torch.Tensor:
        """The update's tensor part (its state changed in place): under EMA targets the encoder step, then the value
        step, the policy step on the updated value (encoder and value frozen), the targets' EMA. Returns LAP's TD
        errors of the batch."""
        a, target_zs_h = self.args, None
        if a.target_update == "ema":
            target_zs = self._encoder_step(b, terminates)  # the value target reuses its target latents
            target_zs_h = target_zs[:, a.q_horizon - 1] if a.q_horizon <= a.enc_horizon else None
        with self.autocast():
            value_loss, zs, td = self.value_loss(b, target_zs_h)
        self._optimizer_step(self.value_opt, value_loss, self.value_params, a.value_grad_clip)
        with self.autocast():
            q, pre_penalty = self.policy_loss(zs, b.task)
            if a.value_norm == "newt":
                # RunningScale: P5 / P95 of this batch's Q (every rank's) first, then applied
                q_all = q.detach().float()
                if self.dist.world_size > 1:
                    q_all = all_gather(q_all, self.dist.world_size)
                lo, hi = quantiles(q_all, self.quantiles)
                self.policy_scale.lerp_((hi - lo).clamp_min(1.0), a.tau)
            policy_loss = -(q / self.policy_scale).mean() + a.pre_activ_weight * pre_penalty
            q_mean = q.detach().mean()
        # only the policy's gradients: none are accumulated into g and Q
        self._optimizer_step(self.policy_opt, policy_loss, self.policy_params, 0.0, inputs=self.policy_params)
        values = dict(value_loss=value_loss, policy_loss=policy_loss, q_mean=q_mean)
        for k, v in dict(values, reward_scale=self.reward_scale, policy_scale=self.policy_scale).items():
            self.metrics[k].copy_(v.detach())
        if a.target_update == "ema":
            with torch.no_grad():  # else autograd records it: the targets would grow a node per update
                torch._foreach_lerp_(self.target_params, self.online_params, a.tau)
        return td.float()

    # --- acting and state ----------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: torch.Tensor, task: torch.Tensor, explore: bool) -> torch.Tensor:
        return self.act_fn(obs, task, explore)

    def _act(self, obs, task, explore: bool):
        mask = self.masks[task]
        with self.autocast():
            zs = self.encoder.zs(obs[:, : self.obs_width], task, self.emb)
            action = self.policy(zs, task, self.emb, mask)[0].float()
        if explore:
            action = (action + torch.randn_like(action) * self.args.exploration_noise).clamp(-1, 1) * mask
        return action

    def param_counts(self) -> dict:
        names = ("encoder", "value", "policy")
        return {k: sum(p.numel() for p in n.parameters()) for k, n in zip(names, self.nets, strict=True)}

    NETS = ("encoder", "value", "policy", "encoder_target", "value_target", "policy_target")
    OPTS = ("encoder_opt", "value_opt", "policy_opt")
    SCALES = ("reward_scale", "target_reward_scale", "policy_scale")

    def state_dict(self) -> dict:
        sd = {k: getattr(self, k).state_dict() for k in self.NETS + self.OPTS}
        sd |= {k: getattr(self, k) for k in self.SCALES}
        return dict(sd, updates=self.updates, metrics=self.metrics, io=self.io)

    def load_state_dict(self, sd: dict, weights_only: bool = False):
        if weights_only:  # the online networks; fresh targets, optimisers and statistics on the new tasks
            for name, net, target in zip(self.NETS, self.nets, self.targets, strict=False):
                net.load_state_dict(sd[name])
                target.load_state_dict(net.state_dict())
            return
        for k in self.NETS + self.OPTS:
            getattr(self, k).load_state_dict(sd[k])
        for opt in (self.encoder_opt, self.value_opt, self.policy_opt):
            for group in opt.param_groups:  # loading adopts the saved flag: this run's decides
                group["capturable"] = self.args.cudagraphs
        for k in self.SCALES:
            getattr(self, k).copy_(sd[k])
        self.updates = sd["updates"]
        for k, v in sd["metrics"].items():
            self.metrics[k].copy_(v)


# ==============================================================================================================
# Replay buffer
# ==============================================================================================================


def take(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """t[idx] for an index tensor of any shape, via index_select: 1.5-3.5x faster than advanced indexing on CPU."""
    return t.index_select(0, idx.flatten()).view(*idx.shape, *t.shape[1:])


class Batch(NamedTuple):
    obs: torch.Tensor  # (B, L+1, obs)
    action: torch.Tensor  # (B, L, act), already masked
    reward: torch.Tensor  # (B, L)
    not_done: torch.Tensor  # (B, L)
    task: torch.Tensor  # (B,)
    target_zs: torch.Tensor | None = None  # (B, L, zs): fbar(obs[:, 1:]) from the burst's cache


class ReplayBuffer:
    """All envs in one device buffer: a ring of `capacity` records per env, flat index = env * capacity + slot.

    A record holds (obs_t, a_t, r_t, not_done_t) of one step at the run's widest obs / action width; an episode's
    last observation gets a record of its own, so none is stored twice. `valid[i]` marks window starts whose
    `horizon` steps and next observation belong to one episode; a terminated episode's last windows stay valid
    (the losses mask past the termination) and `window` repeats its final record, so a window never reads
    another episode or an unwritten slot.

    Episode table: an episode's valid starts are contiguous, so each stored episode is an entry (first valid
    start, number of valid starts), per env in age order (a ring of entries, doubled when full). The host keeps
    it (it knows every count: no device read) and writes the changed entries to the device copy sampling reads;
    overwriting an episode's first start moves the entry one slot on with one window less. Sampling an entry
    uniformly (episodes) or by its windows (uniform windows) is a cumulative sum over the entries, not the
    records; only LAP's per-start priorities need one over the records.
    """

    TABLE_START = 64  # entries per env to begin with
    TENSORS = ("obs", "action", "reward", "not_done", "is_step", "valid")
    HOST = ("pos", "ep_len", "count", "ep_start", "ep_windows", "oldest", "entries", "open_entry")

    def __init__(
        self, num_envs, capacity, horizon, env_tasks, obs_dim, action_dim, prioritized, sampling, device
    ):
        n = num_envs * capacity
        self.num_envs, self.capacity, self.horizon = num_envs, capacity, horizon
        self.prioritized, self.sampling, self.device = prioritized, sampling, device
        self.obs = torch.zeros(n, obs_dim, device=device)
        self.action = torch.zeros(n, action_dim, device=device)
        self.reward = torch.zeros(n, device=device)
        self.not_done = torch.ones(n, dtype=torch.bool, device=device)
        self.is_step = torch.zeros(n, dtype=torch.bool, device=device)
        self.valid = torch.zeros(n, dtype=torch.bool, device=device)
        self.priority = torch.ones(n, device=device) if prioritized else None
        self.max_priority = torch.ones((), device=device)
        self.terminates = torch.zeros((), device=device)  # 1 once any termination was stored
        self.env_tasks = torch.as_tensor(env_tasks, device=device)
        self.base = np.arange(num_envs) * capacity
        self.pos = np.zeros(num_envs, dtype=np.int64)
        self.ep_len = np.zeros(num_envs, dtype=np.int64)
        self.count = np.zeros(num_envs, dtype=np.int64)  # records written per env, up to the capacity
        # episode table, host side: (env, entry) -> first valid start (slot) and number of valid starts
        self.ep_start = np.zeros((num_envs, self.TABLE_START), dtype=np.int64)
        self.ep_windows = np.zeros((num_envs, self.TABLE_START), dtype=np.int64)
        self.oldest = np.zeros(num_envs, dtype=np.int64)  # entry of each env's oldest stored episode
        self.entries = np.zeros(num_envs, dtype=np.int64)  # entries in use per env
        self.open_entry = np.zeros(num_envs, dtype=bool)  # the newest entry is the episode being collected
        self._upload_table()

    @staticmethod
    def record_bytes(obs_dim: int, action_dim: int, prioritized: bool) -> int:
        """Bytes of one record: obs, action and reward (4 B per entry), 3 bool flags, a LAP priority."""
        return 4 * (obs_dim + action_dim + 1) + 3 + 4 * prioritized

    def _tensors(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in self.TENSORS + (("priority",) if self.prioritized else ())}

    @property
    def nbytes(self) -> int:
        """Bytes of the records (the episode table on top is 12 B per entry)."""
        return sum(t.nbytes for t in self._tensors().values())

    @property
    def filled(self) -> int:
        return int(self.count.max())

    def _t(self, x, dtype=torch.float32):
        return torch.as_tensor(np.asarray(x), dtype=dtype, device=self.device)

    def _obs(self, x, rows=None) -> torch.Tensor:
        """Observations (an array, or under --obs rgb a device tensor of [state, features]) at the stored width."""
        width = self.obs.shape[1]
        if isinstance(x, torch.Tensor):
            x = x if rows is None else x[torch.as_tensor(rows, device=x.device)]
            return x[:, :width].to(self.device, torch.float32)
        x = np.asarray(x)
        return self._t((x if rows is None else x[rows])[:, :width])

    # --- episode table (host side; the device copy is written once per add) ---------------------------------
    def _upload_table(self):
        self.table_start = self._t(self.ep_start, torch.long)
        self.table_windows = self._t(self.ep_windows, torch.int32)
        self._changed = []

    def _write_table(self):
        if self.table_start.shape != self.ep_start.shape:  # the table grew: a new device copy
            self._upload_table()
        elif self._changed:
            env, entry = (np.concatenate(x) for x in zip(*self._changed, strict=True))
            flat = self._t(env * self.ep_start.shape[1] + entry, torch.long)
            self.table_start.view(-1)[flat] = self._t(self.ep_start[env, entry], torch.long)
            self.table_windows.view(-1)[flat] = self._t(self.ep_windows[env, entry], torch.int32)
            self._changed = []

    def _grow_table(self):
        """Twice the entries per env, each env's ring of entries unrolled from its oldest."""
        size = self.ep_start.shape[1]
        order = (self.oldest[:, None] + np.arange(size)) % size
        for name in ("ep_start", "ep_windows"):
            rolled = np.take_along_axis(getattr(self, name), order, 1)
            setattr(self, name, np.concatenate([rolled, np.zeros_like(rolled)], 1))
        self.oldest[:] = 0

    def _add_windows(self, env: np.ndarray, first: np.ndarray, new: np.ndarray):
        """`new[i]` more valid starts of env[i]'s open episode, the earliest at slot first[i] if it has none yet."""
        grow = new > 0
        env, first, new = env[grow], first[grow], new[grow]
        if not len(env):
            return
        fresh = ~self.open_entry[env]
        if (self.entries[env[fresh]] >= self.ep_start.shape[1]).any():
            self._grow_table()
        size = self.ep_start.shape[1]
        e = env[fresh]
        entry = (self.oldest[e] + self.entries[e]) % size
        self.ep_start[e, entry], self.ep_windows[e, entry] = first[fresh], 0
        self.entries[e] += 1
        self.open_entry[e] = True
        newest = (self.oldest[env] + self.entries[env] - 1) % size
        self.ep_windows[env, newest] += new
        self._changed.append((env, newest))

    def _overwrite(self, env: np.ndarray):
        """The slots at pos[env] are about to be overwritten (the rings wrapped): they stop being window starts,
        and an episode that started its windows there keeps the rest of them."""
        self.valid[self._t(self.base[env] + self.pos[env], torch.long)] = False
        env = env[self.entries[env] > 0]
        env = env[self.ep_start[env, self.oldest[env]] == self.pos[env]]
        if not len(env):
            return
        entry = self.oldest[env]
        self.ep_start[env, entry] = (self.ep_start[env, entry] + 1) % self.capacity
        self.ep_windows[env, entry] -= 1
        self._changed.append((env, entry))
        gone = env[self.ep_windows[env, entry] == 0]
        self.oldest[gone] = (self.oldest[gone] + 1) % self.ep_start.shape[1]
        self.entries[gone] -= 1
        self.open_entry[gone[self.entries[gone] == 0]] = False  # it was the open one (a ring < an episode)

    # --- adding and sampling ---------------------------------------------------------------------------------
    def add(self, obs, action, reward, terminated, truncated, final_obs):
        """One vector-env step: obs[j] is the observation a_j was taken in; final_obs[j] ends an episode."""
        terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
        h, every = self.horizon, np.arange(self.num_envs)
        self._overwrite(every[self.count >= self.capacity])
        slot = self._t(self.base + self.pos, torch.long)
        self.obs[slot] = self._obs(obs)
        self.action[slot] = self._t(np.asarray(action)[:, : self.action.shape[1]])
        self.reward[slot], self.not_done[slot] = self._t(reward), self._t(~terminated, torch.bool)
        self.is_step[slot] = True
        if self.prioritized:
            self.priority[slot] = self.max_priority
        self.ep_len += 1
        ready = np.flatnonzero(self.ep_len > h)  # the window ending at this observation is complete
        start = (self.pos[ready] - h) % self.capacity
        self.valid[self._t(self.base[ready] + start, torch.long)] = True
        self._add_windows(ready, start, np.ones(len(ready), np.int64))
        last = self.pos.copy()
        self.pos = (self.pos + 1) % self.capacity
        done = np.flatnonzero(terminated | truncated)
        if len(done):
            self._overwrite(done[self.count[done] + 1 >= self.capacity])
            f = self._t(self.base[done] + self.pos[done], torch.long)
            self.obs[f] = self._obs(final_obs, done)
            self.action[f], self.reward[f], self.not_done[f], self.is_step[f] = 0.0, 0.0, True, False
            # the last `horizon` starts: complete if the episode terminated (later steps are masked), else
            # only the one whose window ends exactly at the final observation
            k = np.arange(h)  # start last - k
            ok = (self.ep_len[done, None] > k) & (terminated[done, None] | (k == h - 1))
            idx = self.base[done, None] + (last[done, None] - k) % self.capacity
            self.valid[self._t(idx[ok], torch.long)] = True
            self._add_windows(done, (last[done] - (ok * k).max(1)) % self.capacity, ok.sum(1))
            self.pos[done] = (self.pos[done] + 1) % self.capacity
            self.ep_len[done], self.open_entry[done] = 0, False
            if terminated.any():
                self.terminates.fill_(1.0)
        self.count = np.minimum(self.count + 1 + np.isin(every, done), self.capacity)
        self._write_table()

    def _nth(self, csum: torch.Tensor, m: int) -> torch.Tensor:
        """m indices drawn with probability proportional to the integer weights whose cumulative sum is `csum`."""
        pick = (torch.rand(m, device=self.device, dtype=torch.float64) * csum[-1]).long()
        return torch.searchsorted(csum, torch.minimum(pick, csum[-1] - 1) + 1)

    def sample_starts(self, batch_size: int, n: int = 1) -> torch.Tensor:
        """(n, B) window starts from one cumulative sum (the buffer does not change between the n batches)."""
        m = n * batch_size
        if self.prioritized:  # LAP: proportional to priority over the valid windows
            csum = (self.valid * self.priority).cumsum(0)
            u = torch.rand(m, device=self.device) * csum[-1]
            return torch.searchsorted(csum, u, right=True).clamp_max(len(csum) - 1).view(n, batch_size)
        windows = self.table_windows.view(-1)
        # episodes: an episode uniformly, then one of its windows; windows: an episode in proportion to its
        # windows, then one of them, i.e. every window equally likely
        entry = self._nth((windows > 0 if self.sampling == "episodes" else windows).cumsum(0), m)
        count = windows[entry].long()
        offset = torch.minimum((torch.rand(m, device=self.device) * count).long(), count - 1)
        env = entry // self.table_windows.shape[1]
        start = env * self.capacity + (self.table_start.view(-1)[entry] + offset) % self.capacity
        return start.view(n, batch_size)

    def window(self, start: torch.Tensor, length: int) -> torch.Tensor:
        """(B, length + 1) flat indices of the windows' records. Past an episode's final record (a window after a
        termination) that record repeats: what follows it in the ring is another episode or not written yet."""
        ring, slot = start.unsqueeze(1) // self.capacity * self.capacity, (start % self.capacity).unsqueeze(1)
        offset = torch.arange(length + 1, device=self.device).expand(len(start), -1)
        final = ~take(self.is_step, ring + (slot + offset) % self.capacity)
        offset = torch.minimum(offset, (final.cumsum(1) == 0).sum(1, keepdim=True))
        return ring + (slot + offset) % self.capacity

    def gather(self, start: torch.Tensor, length: int, latents: torch.Tensor | None = None) -> Batch:
        """The windows at `start`; with `latents` (fbar of every filled record) also their target latents."""
        idx = self.window(start, length)
        steps = idx[:, :length]
        target_zs = None if latents is None else take(latents, self.filled_row(idx[:, 1:]))
        reward, not_done = take(self.reward, steps), take(self.not_done, steps).float()
        task = self.env_tasks[start // self.capacity]
        return Batch(take(self.obs, idx), take(self.action, steps), reward, not_done, task, target_zs)

    def filled_row(self, idx: torch.Tensor) -> torch.Tensor:
        return idx // self.capacity * self.filled + idx % self.capacity

    def update_priority(self, start: torch.Tensor, priority: torch.Tensor, dist: Dist | None = None):
        """LAP priorities of the sampled starts; the running maximum new steps enter at is over every rank's batch
        (one all_reduce MAX under torchrun), as one buffer's over the global batch."""
        self.priority[start] = priority
        self.max_priority = torch.maximum(self.max_priority, all_reduce(priority.max(), dist, "max"))

    def reward_scale(self, dist: Dist | None = None) -> torch.Tensor:
        """MR.Q's mean |r| over the stored steps; under torchrun over every rank's buffer (one all_reduce of the
        sum and the count, in float64: the counts of a 10M buffer are not exact in float32)."""
        total, count = (self.reward.abs() * self.is_step).sum(), self.is_step.sum()
        if dist is not None and dist.world_size > 1:
            total, count = all_reduce(torch.stack([total.double(), count.double()]), dist)
        return (total / count.clamp_min(1)).float().clamp_min(1e-8)

    def state_dict(self) -> dict:
        """The filled part of every env's ring (a view of the live storage where no copy is needed: serialise it
        before the next add)."""

        def rows(t):
            part = t.view(self.num_envs, self.capacity, *t.shape[1:])[:, : self.filled]
            return part.cpu() if part.is_cuda else part.contiguous()

        sd = {k: rows(t) for k, t in self._tensors().items()}
        sd |= {k: getattr(self, k).copy() for k in self.HOST}
        flags = dict(max_priority=self.max_priority.cpu(), terminates=self.terminates.cpu())
        return dict(sd, capacity=self.capacity, **flags)

    def load_state_dict(self, sd: dict):
        """A checkpoint's replay (of this layout: the checkpoint checks saw to it). Its open episodes just stop (their
        tails stay unsampled): a resumed run restarts its envs."""
        for k, t in self._tensors().items():
            if k in sd:  # a run that turns --prioritized on starts its priorities at 1
                saved = sd[k].to(self.device)
                t.view(self.num_envs, self.capacity, *t.shape[1:])[:, : saved.shape[1]] = saved
        for k in self.HOST:
            setattr(self, k, sd[k].copy())
        self._upload_table()
        self.ep_len[:], self.open_entry[:] = 0, False
        self.max_priority.copy_(sd["max_priority"])
        self.terminates.copy_(sd["terminates"])


# ==============================================================================================================
# Representation and training-dynamics metrics (read at each evaluation on a fixed probe set of replay states)
# ==============================================================================================================

NET_NAMES = ("actor", "critic", "encoder")
DORMANT_TAUS = (0.0, 0.025)
REPR_METRICS = ("srank_zs", "pca95_zs", *(f"dormant_tau{t:g}_{n}" for n in NET_NAMES for t in DORMANT_TAUS))


def srank(features: torch.Tensor, delta: float = 0.01) -> int:
    """Effective rank (Kumar et al., 2021): the fewest singular values whose sum reaches 1 - delta of the total."""
    s = torch.linalg.svdvals(features.double())
    cum = torch.cumsum(s, 0) / s.sum().clamp_min(1e-12)
    return min(int((cum < 1 - delta - 1e-12).sum()) + 1, len(s))


def pca_dim(features: torch.Tensor, share: float = 0.95) -> int:
    """Fewest principal components of the centred features that explain `share` of the variance."""
    s = torch.linalg.svdvals((features - features.mean(0)).double())
    var = s**2
    cum = torch.cumsum(var, 0) / var.sum().clamp_min(1e-12)
    return min(int((cum < share - 1e-12).sum()) + 1, len(s))


def dormant_fractions(acts, forward, taus=DORMANT_TAUS) -> dict[float, float]:
    """Fraction of hidden units with normalised score s_i = mean_x |h_i| / mean_j mean_x |h_j| <= tau (Sokar et al.).

    `acts` are the activation modules of a network's hidden layers (or a module: all its ReLU/ELU/Mish); a module
    used by several layers reports each call as one layer. `forward()` runs the network. A batched-ensemble
    activation (E, B, H) counts each (member, unit) as a unit, normalised within its member's layer.
    """
    if isinstance(acts, nn.Module):
        acts = [m for m in acts.modules() if isinstance(m, (nn.ReLU, nn.ELU, nn.Mish))]
    scores: list[torch.Tensor] = []

    def hook(_m, _i, out):
        a = out.detach().abs()
        a = a.mean(-2) if a.dim() == 3 else a.flatten(0, -2).mean(0, keepdim=True)  # (members, units)
        scores.append(a / a.mean(-1, keepdim=True).clamp_min(1e-12))

    hooks = [m.register_forward_hook(hook) for m in acts]
    try:
        with torch.no_grad():
            forward()
    finally:
        for h in hooks:
            h.remove()
    total = sum(s.numel() for s in scores)
    return {tau: sum(int((s <= tau).sum()) for s in scores) / max(total, 1) for tau in taus}


def draw_probe(buffer: ReplayBuffer, size: int, seed: int) -> dict | None:
    """Up to `size` stored states per task of the buffer's envs, uniformly over the task's written records (None
    until every task has some), with a generator of its own: the training's random streams do not change."""
    gen = torch.Generator().manual_seed(seed)
    # flat index = env * capacity + slot
    written = (torch.arange(buffer.capacity) < torch.as_tensor(buffer.count).unsqueeze(1)).flatten()
    env_task = torch.as_tensor(buffer.env_tasks.cpu()).repeat_interleave(buffer.capacity)
    picks = []
    for k in torch.unique(env_task).tolist():
        idx = torch.nonzero(written & (env_task == k)).squeeze(1)
        if len(idx) == 0:
            return None
        picks.append(idx[torch.randperm(len(idx), generator=gen)[:size]])
    idx = torch.cat(picks).to(buffer.device)
    return dict(obs=buffer.obs[idx].clone(), task=buffer.env_tasks[idx // buffer.capacity].clone())


@torch.no_grad()
def probe_metrics(agent: MRQAgent, probe: dict) -> tuple[dict, torch.Tensor]:
    """srank / 95%-d of zs and the dormant fractions of actor, critic and encoder on the probe; also returns zs."""
    obs, task = probe["obs"][:, : agent.obs_width], probe["task"]
    enc, pol, val = agent.encoder, agent.policy, agent.value  # no dropout or batch norm: no eval mode
    zs = enc.zs(obs, task, agent.emb)
    action, _ = pol(zs, task, agent.emb, agent.masks[task])
    zsa = enc.zsa(zs, action)
    out = {"srank_zs": float(srank(zs)), "pca95_zs": float(pca_dim(zs))}
    runs = {
        "actor": ([pol.net.act], lambda: pol(zs, task, agent.emb, agent.masks[task])),
        "critic": ([val.act], lambda: val(zsa)),  # every member, on zsa of the policy's action
        "encoder": ([enc.f.act, enc.g.act], lambda: enc.zsa(enc.zs(obs, task, agent.emb), action)),
    }
    for name, (acts, fwd) in runs.items():
        for tau, frac in dormant_fractions(acts, fwd).items():
            out[f"dormant_tau{tau:g}_{name}"] = frac
    return out, zs


# ==============================================================================================================
# Evaluation
# ==============================================================================================================


def env_seeds(seed: int, task_ids: np.ndarray, envs_per_task: int) -> list[int]:
    """reset() seeds of a vector env that may hold only this rank's share of the envs: each env gets the seed
    it has in the single-process env (gymnasium's reset(seed=s) seeds sub-env j with s + j)."""
    index = np.asarray(task_ids) * envs_per_task + np.arange(len(task_ids)) % envs_per_task
    return (seed + index).tolist()


def pad_actions(action: np.ndarray) -> np.ndarray:
    """The run's action width -> the multitask env's MAX_ACTION_DIM (the envs drop the padding again)."""
    out = np.zeros((len(action), envs.MAX_ACTION_DIM), dtype=np.float32)
    out[:, : action.shape[1]] = action
    return out


def run_episodes(agent: MRQAgent, vec, episodes: int, seed: int, video: bool = False):
    """Deterministic actions until every sub-env finished `episodes` episodes: one row per task of the env (under
    torchrun this rank's tasks), each env reset with its single-process seed; with `video` the env's MP4 bytes."""
    if video:
        vec.record_videos()
    obs, _ = vec.reset(seed=env_seeds(seed, vec.task_ids, 1))
    task = torch.as_tensor(vec.task_ids, device=agent.device)
    count = np.zeros(vec.num_envs, dtype=np.int64)
    results = {k: [] for k in np.unique(vec.task_ids)}
    while (count < episodes).any():
        action = agent.act(torch.as_tensor(obs, device=agent.device), task, explore=False)
        obs, _, _, _, infos = vec.step(pad_actions(action.cpu().numpy()))
        if "final_info" in infos:
            fi = infos["final_info"]
            for j in np.flatnonzero(fi["_score"] & (count < episodes)):
                results[vec.task_ids[j]].append((fi["episode_return"][j], fi["score"][j], fi["success"][j]))
                count[j] += 1
    rows = []
    for k, res in results.items():
        name = vec.task_names[k]
        ret, score, success = np.mean(np.asarray(res, dtype=np.float64), axis=0)
        suite, success = envs.TASKS[name].suite, success if envs.TASKS[name].has_success else ""
        rows.append(dict(task=name, suite=suite, episode_return=ret, score=score, success=success))
    return rows, vec.pop_videos()


# ==============================================================================================================
# Training loop
# ==============================================================================================================


@dataclass
class Run:
    args: Args
    dist: Dist
    device: torch.device
    tasks: list[str]
    vec: envs.MultitaskVectorEnv  # this rank's training envs (under torchrun its tasks' share)
    eval_vec: envs.MultitaskVectorEnv
    agent: MRQAgent
    buffer: ReplayBuffer
    vision: typing.Any = None  # --obs rgb: the frozen envs.VisionEncoder
    global_step: int = 0  # env steps over every rank's envs
    tokens: float = 0.0  # updates owed (--utd accumulates fractions)
    start_time: float = 0.0
    probe: dict | None = None  # the representation metrics' probe states (drawn after the seeding phase)
    evaluated_at: int = -1
    last_score: float = float("nan")
    train_scores: list = dataclasses.field(default_factory=list)  # scores of the finished training episodes
    last_log: tuple = (0, 0.0)  # (step, time) of the last train.csv row
    logs: Logs | None = None  # rank 0's CSVs, TensorBoard, W&B and videos
    bar: typing.Any = None
    resumed: bool = False
    wandb_id: str | None = None  # --track: the W&B run a resume continues
    stop_signal: int = 0  # SIGTERM / SIGUSR1 received: save and exit at the end of this step


def evaluate(run: Run, step: int):
    """Every rank evaluates its own tasks; rank 0 writes every task's row, the videos and (once the probe is drawn,
    after the seeding phase) the representation metrics on the probe states of every task."""
    args, dist = run.args, run.dist
    last = args.eval_only or args.eval_every == 0 or step >= args.total_timesteps  # always records
    video = args.capture_video and (last or step // args.eval_every % args.video_every == 0)
    seed = args.seed + 10_000 + step
    gathered = gather_to_main(run_episodes(run.agent, run.eval_vec, args.eval_episodes, seed, video), dist)
    if run.probe is None and not args.eval_only and step >= args.learning_starts:
        run.probe = draw_probe(run.buffer, args.probe_size, args.seed + 20_000)
        parts = gather_to_main({k: v.cpu() for k, v in run.probe.items()}, dist)
        if dist.rank == 0:  # every rank's tasks, in task order: the metrics are over every task
            task, obs = torch.cat([p["task"] for p in parts]), torch.cat([p["obs"] for p in parts])
            order = torch.sort(task, stable=True).indices
            run.probe = dict(obs=obs[order].to(run.device), task=task[order].to(run.device))
    run.evaluated_at = step
    if dist.rank > 0:
        return
    rows = sorted((r for part, _ in gathered for r in part), key=lambda r: run.tasks.index(r["task"]))
    run.logs.videos(step, {name: clip for _, clips in gathered for name, clip in clips.items()})
    scalars = {f"eval/score/{r['task']}": r["score"] for r in rows}
    scalars |= {f"eval/return/{r['task']}": r["episode_return"] for r in rows}
    for suite in sorted({r["suite"] for r in rows}):
        scalars[f"eval/suite/{suite}"] = np.mean([r["score"] for r in rows if r["suite"] == suite])
    run.last_score = scalars["eval/avg_score"] = float(np.mean([r["score"] for r in rows]))
    wall = round(time.time() - run.start_time, 2)
    run.logs.write("eval", [dict(r, step=step, wallclock_s=wall) for r in rows], scalars, step)
    if run.probe is not None and not args.eval_only:
        metrics, _ = probe_metrics(run.agent, run.probe)
        repr_scalars = {f"repr/{k}": v for k, v in metrics.items()}
        run.logs.write("repr", [dict(metrics, step=step, wallclock_s=wall)], repr_scalars, step)


def log_train(run: Run):
    """A train.csv row: the update's metrics (the only device reads of training; under torchrun their mean over the
    ranks), the steps per second and the mean score of the training episodes since the last row (rank 0's)."""
    metrics = torch.stack([run.agent.metrics[k] for k in METRICS])
    row = dict(zip(METRICS, (all_reduce(metrics, run.dist) / run.dist.world_size).tolist(), strict=True))
    if run.dist.rank > 0:
        return
    now, step = time.time(), run.global_step
    sps = (step - run.last_log[0]) / max(now - run.last_log[1], 1e-9)
    score = float(np.mean(run.train_scores)) if run.train_scores else float("nan")
    run.last_log, run.train_scores = (step, now), []
    scalars = {f"losses/{k}" if k.endswith("loss") else f"charts/{k}": row[k] for k in METRICS}
    row |= dict(step=step, wallclock_s=round(now - run.start_time, 2), sps=round(sps, 1), avg_score=score)
    scalars |= {"charts/sps": sps, "charts/avg_score": score}
    run.logs.write("train", [dict(row, updates=run.agent.updates)], scalars, step)
    run.bar.set_postfix(sps=f"{sps:.0f}", score=f"{run.last_score:.3f}")


def main(argv: list[str] | None = None):
    args = parse_args(argv)
    run = setup(args)
    if args.eval_only:
        return teardown(run)
    vec, agent, upload = run.vec, run.agent, HostToDevice(run.device)
    n = len(run.tasks) * args.envs_per_task  # every count is over every rank's envs
    task_ids = torch.as_tensor(vec.task_ids, device=run.device)
    masks = vec.action_masks[vec.task_ids][:, : agent.action_dim]
    if args.eval_every > 0 and run.global_step == 0:
        evaluate(run, 0)
    seeds = env_seeds(args.seed + run.global_step, vec.task_ids, args.envs_per_task)
    obs = upload(vec.reset(seed=seeds)[0])
    while run.global_step < args.total_timesteps:
        if run.global_step < args.learning_starts:
            action = np.random.uniform(-1, 1, (vec.num_envs, agent.action_dim)).astype(np.float32)
        else:
            action = agent.act(obs, task_ids, explore=True).cpu().numpy()
        next_obs, reward, term, trunc, infos = vec.step(pad_actions(action))
        next_obs = upload(next_obs)  # under --obs rgb a tensor already: [state, stacked image features]
        run.buffer.add(obs, action * masks, reward, term, trunc, infos.get("final_obs"))
        if "final_info" in infos:
            run.train_scores += list(infos["final_info"]["score"][infos["final_info"]["_score"]])
        obs, before = next_obs, run.global_step
        run.global_step += n
        run.bar.update(n)
        if run.global_step >= args.learning_starts:
            run.tokens += n * args.utd
            for _ in range(int(run.tokens)):
                agent.update(run.buffer)
            run.tokens -= int(run.tokens)
        if crossed(before, run.global_step, args.eval_every):
            evaluate(run, run.global_step)
        if crossed(before, run.global_step, args.log_every) or run.global_step >= args.total_timesteps:
            log_train(run)
        if crossed(before, run.global_step, args.save_every) and run.global_step < args.total_timesteps:
            save(run)
        if signum := preempted(run):
            return teardown(run, signum)
    teardown(run)


def crossed(before: int, after: int, every: int) -> bool:
    """Whether a step from `before` to `after` passed a multiple of `every` (0: never)."""
    return every > 0 and after // every > before // every


# ==============================================================================================================
# Running it: checkpoints, torchrun, CUDA graphs, validation (a reader may skip this part)
# ==============================================================================================================


def setup(args: Args) -> Run:
    """Everything that can fail is checked and built before torchrun's process group is joined, so a bad input
    fails every rank alike, in one line with exit 2; then the process group, the run dir (every rank writes its
    latest file there), the progress bar and rank 0's logs."""
    env = os.environ  # torchrun's; rank 0 of 1 without it
    dist = Dist(int(env.get("RANK", 0)), int(env.get("WORLD_SIZE", 1)), int(env.get("LOCAL_RANK", 0)))
    try:  # the flags, the tasks (a resume or an evaluation defaults to its checkpoint's), the checkpoint, the run
        tasks, resume = validate(args, dist), bool(args.checkpoint) and not (args.finetune or args.eval_only)
        ckpt = read_checkpoint(args.checkpoint, mmap=resume and dist.rank > 0) if args.checkpoint else None
        if ckpt is not None and not args.finetune and not args.tasks:
            tasks = ckpt["tasks"]
        envs.shard_tasks(len(tasks), dist.rank, dist.world_size)  # more processes than tasks: refused
        resolve_defaults(args, tasks)
        if resume and args.run_dir is None:  # a resume goes on in the checkpoint's run dir
            args.run_dir = os.path.dirname(os.path.dirname(os.path.abspath(args.checkpoint)))
        if ckpt is not None:
            ckpt = check_checkpoint(ckpt, args, tasks, resume, dist)
        run = build(args, dist, tasks, ckpt, resume)
    except ValueError as e:  # envs.NotAvailableError included (a missing model, weights or package)
        fail(str(e))
    if dist.world_size > 1:  # a rank that hangs past --dist-timeout fails the job instead of blocking it
        timeout, cuda = timedelta(seconds=args.dist_timeout), args.device == "cuda"
        tdist.init_process_group(backend="nccl" if cuda else "gloo", timeout=timeout)
        dist.group = tdist.new_group(backend="gloo", timeout=timeout) if cuda else tdist.group.WORLD
    if args.run_dir is None:  # named after rank 0's clock
        label = f"{len(tasks)}tasks" if args.tasks else args.suite
        label = tasks[0] if len(tasks) == 1 else label
        box = [os.path.join("runs", f"{args.exp_name}__{label}__{args.seed}__{int(time.time())}")]
        if dist.world_size > 1:
            tdist.broadcast_object_list(box, src=0, group=dist.group)
        args.run_dir = box[0]
    os.makedirs(os.path.join(args.run_dir, "checkpoints"), exist_ok=True)
    # a log file (stderr no terminal) gets a frame every 30 s, not tqdm's 10 a second
    bar = dict(total=args.total_timesteps, initial=run.global_step, disable=dist.rank > 0 or args.eval_only)
    run.bar = tqdm(**bar, unit="step", mininterval=0.1 if sys.stderr.isatty() else 30)
    run.last_log = (run.global_step, time.time())
    if dist.rank == 0:
        run.logs = Logs(run)
    # a scheduler's notice (SIGTERM, SIGUSR1): the loop saves and exits at its step's end
    for sig in (signal.SIGTERM, signal.SIGUSR1):
        signal.signal(sig, lambda signum, _frame: setattr(run, "stop_signal", signum))
    return run


def resolve_defaults(args: Args, tasks: list[str]):
    """The defaults that depend on the run's tasks, resolved into args (config.json and the checkpoints hold them)."""
    args.num_q = network_dims(args)["num_q"]
    if args.native_shapes is None:
        args.native_shapes = args.preset == "original" and len(tasks) == 1 and args.obs == "state"
    if args.native_shapes and (len(tasks) > 1 or args.obs == "rgb"):  # MR.Q's pixel networks: a CNN on frames
        raise ValueError(
            "--native-shapes (MR.Q's own networks) takes one task, --obs state; or --native-shapes False"
        )
    n, horizon = len(tasks) * args.envs_per_task, max(args.enc_horizon, args.q_horizon)
    if args.learning_starts is None:
        args.learning_starts = 5 * n * max(envs.TASKS[t].episode_length for t in tasks)
    args.learning_starts = max(args.learning_starts, n * (horizon + 2))  # every ring needs a window
    if args.eval_every is None:
        args.eval_every = 10_000 * n
    if args.save_every is None:
        args.save_every = 5 * args.eval_every or args.total_timesteps


def build(args: Args, dist: Dist, tasks: list[str], ckpt: dict | None, resume: bool) -> Run:
    """The device, then in the order they draw random numbers the vision encoder, the task embeddings, the envs and
    the agent (the same networks on every rank), its replay, and the checkpoint's state."""
    torch.set_float32_matmul_precision(args.matmul_precision)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device(f"cuda:{dist.local_rank}" if args.device == "cuda" else "cpu")
    if args.device == "cuda":
        torch.cuda.set_device(device)
    else:
        torch.set_num_threads(args.torch_threads)
    seed_everything(args.seed)  # every rank: the same networks, built below
    specs = [envs.TASKS[t] for t in tasks]
    obs_dim, action_dim = max(s.obs_dim for s in specs), max(s.action_dim for s in specs)
    vision, rgb_dim = None, 0
    if args.obs == "rgb":  # every rank its own frozen copy on its device
        dtype = torch.bfloat16 if args.vision_bf16 else None
        vision = envs.VisionEncoder(args.vision_model, device=device, dtype=dtype)
        rgb_dim = vision.feature_dim * args.frame_stack
    # rings of the single-process size per env: each rank's buffer holds its own envs'
    own_envs = len(envs.shard_tasks(len(tasks), dist.rank, dist.world_size)) * args.envs_per_task
    record = ReplayBuffer.record_bytes(obs_dim + rgb_dim, action_dim, args.prioritized)
    capacity = replay_capacity(args, specs, own_envs, record, device, resume and ckpt["buffer"]["capacity"])
    emb = np.zeros((len(tasks), 0), np.float32)  # MR.Q's own networks take no task input
    if not args.native_shapes:  # computed once here; the envs' own copy is never read (onehot is free)
        emb = envs.task_embeddings(tasks, args.embedding)
    io = network_io(args.native_shapes, obs_dim, action_dim, emb.shape[1], rgb_dim)
    if ckpt is not None and ckpt["agent"]["io"] != io:
        raise ValueError(f"checkpoint networks take widths {ckpt['agent']['io']}, this run's {io}")
    # this rank's envs; under --obs rgb they return [state[:, :obs_dim], stacked image features] on the vision
    # device, and the evaluation envs skip the final frames (nothing reads them)
    pixels = dict(obs=args.obs, vision=vision, frame_stack=args.frame_stack, state_dim=obs_dim)
    shard = dict(encoder="onehot", rank=dist.rank, world_size=dist.world_size, **pixels)
    vec = envs.make_multitask_env(tasks, args.seed, args.envs_per_task, **shard)
    eval_vec = envs.make_multitask_env(tasks, args.seed + 10_000, **shard, final_obs=False)
    if vision is not None:  # a domain that cannot render fails here, in one line (the runs reset again)
        vec.reset(seed=env_seeds(args.seed, vec.task_ids, args.envs_per_task))
        eval_vec.reset(seed=env_seeds(args.seed + 10_000, eval_vec.task_ids, 1))
    agent = MRQAgent(args, emb, vec.action_masks, vec.discounts, obs_dim, device, dist, rgb_dim)
    if dist.rank:  # rank 0 goes on with the single-process stream, the others draw their own from here on
        seed_everything(args.seed + dist.rank)
    layout = (vec.task_ids, obs_dim + rgb_dim, action_dim, args.prioritized, args.sampling, device)
    buffer = ReplayBuffer(own_envs, capacity, max(args.enc_horizon, args.q_horizon), *layout)
    run = Run(args, dist, device, tasks, vec, eval_vec, agent, buffer, vision, start_time=time.time())
    if ckpt is not None:
        agent.load_state_dict(ckpt["agent"], weights_only=not resume)
    if resume:  # this rank's replay (its open episodes closed: the envs restart), counters, RNG states, probe
        buffer.load_state_dict(ckpt["buffer"])
        run.global_step, run.tokens = ckpt["counters"]["global_step"], ckpt["counters"]["tokens"]
        run.start_time = time.time() - ckpt["counters"]["wallclock"]
        run.resumed, run.wandb_id = True, ckpt["counters"].get("wandb_id")
        set_rng_states(ckpt["rng"], agent)
        run.probe = None if ckpt["probe"] is None else {k: v.to(device) for k, v in ckpt["probe"].items()}
    return run


def seed_everything(seed: int):
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class Logs:
    """Rank 0's outputs: the start-up lines, config.json, eval.csv, train.csv, repr.csv, TensorBoard (W&B with
    --track) and videos. A resume goes on in them from its checkpoint's step: the rows and events a killed run wrote
    after it are dropped (written again)."""

    FIELDS = dict(eval=["step", "wallclock_s", "task", "suite", "episode_return", "score", "success"])
    FIELDS["train"] = ["step", "wallclock_s", "sps", "avg_score", "updates", *METRICS]
    FIELDS["repr"] = ["step", "wallclock_s", *REPR_METRICS]

    def __init__(self, run: Run):
        from torch.utils.tensorboard import SummaryWriter

        args, agent, buffer, vision = run.args, run.agent, run.buffer, run.vision
        n, embedding = agent.param_counts(), "none" if args.native_shapes else args.embedding
        counts = ", ".join(f"{k} {v:,}" for k, v in n.items())
        print(
            f"task embedding: {embedding} ({agent.emb.shape[1]}-d); parameters {counts} = {sum(n.values()):,}"
        )
        where = "replay buffer" if run.dist.world_size == 1 else "replay per rank"
        record = buffer.nbytes // (buffer.num_envs * buffer.capacity)
        layout = f"{buffer.num_envs} envs x {buffer.capacity:,} records of {record} B"
        print(f"{where}: {layout} = {buffer.nbytes / 2**20:,.1f} MiB on {run.device}")
        if vision is not None:
            print(
                f"vision: {vision.name} frozen ({vision.num_parameters:,} parameters, {vision.feature_dim}-d)"
            )
        try:  # no git, or not a checkout: null
            git = ["git", "-C", os.path.dirname(os.path.abspath(__file__)), "rev-parse", "HEAD"]
            commit = subprocess.run(git, capture_output=True, text=True).stdout.strip() or None
        except OSError:
            commit = None
        versions = {
            m: importlib.metadata.version(m) for m in ("torch", "numpy", "gymnasium", "mujoco", "tyro")
        }
        config = dict(
            args=dataclasses.asdict(args), tasks=run.tasks, world_size=run.dist.world_size, parameters=n
        )
        config |= dict(network_io=agent.io, replay_bytes=buffer.nbytes, records_per_env=buffer.capacity)
        config |= dict(versions=dict(python=sys.version.split()[0], **versions), git_commit=commit)
        with open(os.path.join(args.run_dir, "config.json"), "w") as f:
            json.dump(config, f, indent=2)
        for name in self.FIELDS if run.resumed else ():
            drop_rows_after(os.path.join(args.run_dir, f"{name}.csv"), run.global_step)
        if args.track:
            import wandb

            run.wandb_id = run.wandb_id or wandb.util.generate_id()
            name, project = os.path.basename(args.run_dir), args.wandb_project_name
            where = dict(name=name, entity=args.wandb_entity, id=run.wandb_id, resume="allow")
            wandb.init(project=project, config=config["args"], sync_tensorboard=True, **where)
        purge = run.global_step + 1 if run.resumed else None  # TensorBoard hides the later events
        self.args, self.writer = args, SummaryWriter(args.run_dir, purge_step=purge)
        self.tb_video = args.capture_video and tensorboard_video_ok()
        if args.capture_video and not self.tb_video:
            print(
                "--capture-video: TensorBoard's add_video needs moviepy 1.x (pip install moviepy==1.0.3); the videos "
                f"go to {os.path.join(args.run_dir, 'videos')}{' and W&B' if args.track else ''} only"
            )

    def write(self, name: str, rows: list[dict], scalars: dict, step: int):
        """Rows appended to <name>.csv (its header first when the file is new), scalars to TensorBoard."""
        path = os.path.join(self.args.run_dir, f"{name}.csv")
        new = not os.path.exists(path) or os.path.getsize(path) == 0
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.FIELDS[name])
            if new:
                writer.writeheader()
            writer.writerows(rows)
        for k, v in scalars.items():
            self.writer.add_scalar(k, v, step)

    def videos(self, step: int, clips: dict[str, bytes]):
        """videos/<task>/step_N.mp4 per task, and the same episodes to TensorBoard / W&B."""
        for name, path in envs.write_videos(os.path.join(self.args.run_dir, "videos"), step, clips).items():
            if self.tb_video:  # (N, T, C, H, W) uint8, read back (other ranks' tasks arrive as MP4 bytes)
                import imageio

                frames = np.stack(imageio.v2.mimread(path, format="FFMPEG", memtest=False))
                video = frames.transpose(0, 3, 1, 2)[None]
                self.writer.add_video(f"videos/{name}", video, step, fps=envs.VIDEO_FPS)
            if self.args.track:
                import wandb

                wandb.log({f"videos/{name}": wandb.Video(str(path), format="mp4"), "global_step": step})


def drop_rows_after(path: str, step: int):
    """The CSV's rows up to `step`, written aside and renamed: a killed run may have logged past its checkpoint."""
    if not os.path.exists(path) or os.path.getsize(path) == 0:
        return
    with open(path, newline="") as f:
        header, *rows = f.readlines()
    kept = [r for r in rows if r.split(",", 1)[0].isdigit() and int(r.split(",", 1)[0]) <= step]
    with open(path + ".tmp", "w", newline="") as f:
        f.writelines([header, *kept])
    os.replace(path + ".tmp", path)


def tensorboard_video_ok() -> bool:
    """SummaryWriter.add_video needs moviepy 1.x (it imports moviepy.editor, which moviepy 2 removed)."""
    try:
        import moviepy.editor  # noqa: F401
    except Exception:  # not installed, or a moviepy without the editor module
        return False
    return True


def teardown(run: Run, signum: int = 0):
    """The last evaluation and checkpoint, --save-features, and the closing line. Preempted (`signum`: SIGTERM or
    SIGUSR1): the checkpoint only, a line naming it, and exit 128 + signum (the run has not finished)."""
    args, dist, probe = run.args, run.dist, run.probe
    run.bar.close()
    if run.evaluated_at != run.global_step and not signum:
        evaluate(run, run.global_step)
    if not args.eval_only:
        save(run)
    if args.save_features and dist.rank == 0 and not args.eval_only and not signum:
        if probe is None:
            print("--save-features: no probe set (the run ended before the seeding phase)", file=sys.stderr)
        else:
            zs = probe_metrics(run.agent, probe)[1].cpu().numpy().astype(np.float32)
            task_ids, names = probe["task"].cpu().numpy().astype(np.int64), np.array(run.tasks, dtype=str)
            np.savez(os.path.join(args.run_dir, "features.npz"), zs=zs, task_ids=task_ids, task_names=names)
    run.vec.close()
    run.eval_vec.close()
    latest = os.path.join(args.run_dir, "checkpoints", "latest.pt")
    if dist.rank == 0:
        run.logs.writer.close()
        name = signal.Signals(signum).name if signum else ""
        stopped = f"{name}: saved {latest} at step {run.global_step}; resume: --checkpoint {latest}"
        print(stopped if signum else f"final: step={run.global_step} avg_score={run.last_score:.3f}")
    if dist.world_size > 1:
        tdist.destroy_process_group()
    if signum:
        sys.exit(128 + signum)


# --- checkpoints ---------------------------------------------------------------------------------------------

CHECKPOINT_FORMAT = 3  # 3: {format, args, tasks, world_size, agent, counters, rng, probe}, + buffer in latest
# the flags that fix the networks: a checkpoint must agree on them
SHAPE_FLAGS = ("arch", "model_size", "num_q", "q_bins", "reward_bins", "za_dim", "native_shapes", "embedding")
SHAPE_FLAGS += ("obs", "frame_stack")


def save(run: Run):
    """checkpoints/step_N.pt (rank 0, no replay) and latest.pt, the same plus this rank's replay (rank r > 0 writes
    latest.rank{r}.pt), the file a resume reads. Each is written to a temporary file first, then renamed."""
    folder, rank = os.path.join(run.args.run_dir, "checkpoints"), run.dist.rank
    counters = dict(global_step=run.global_step, tokens=run.tokens, wallclock=time.time() - run.start_time)
    counters["wandb_id"] = run.wandb_id
    probe = None if run.probe is None else {k: v.cpu() for k, v in run.probe.items()}
    state = dict(format=CHECKPOINT_FORMAT, args=dataclasses.asdict(run.args), tasks=run.tasks)
    state |= dict(world_size=run.dist.world_size, agent=run.agent.state_dict(), counters=counters)
    state |= dict(rng=rng_states(run.agent), probe=probe)
    files = {f"step_{run.global_step}.pt": state} if rank == 0 else {}
    files["latest.pt" if rank == 0 else f"latest.rank{rank}.pt"] = dict(state, buffer=run.buffer.state_dict())
    for name, obj in files.items():
        torch.save(obj, os.path.join(folder, name + ".tmp"))
        os.replace(os.path.join(folder, name + ".tmp"), os.path.join(folder, name))
    if rank == 0 and run.args.keep_checkpoints:  # the newest N step_N.pt files
        steps = sorted(int(f[5:-3]) for f in os.listdir(folder) if f[:5] == "step_" and f[-3:] == ".pt")
        for step in steps[: -run.args.keep_checkpoints]:
            os.remove(os.path.join(folder, f"step_{step}.pt"))


def preempted(run: Run) -> int:
    """The signal a rank got (0: none); under torchrun asked of every rank each step, so that all stop at one step."""
    if run.dist.world_size == 1:
        return run.stop_signal
    return int(all_reduce(torch.tensor([run.stop_signal], device=run.device), run.dist, "max").item())


def read_checkpoint(path: str, mmap: bool = False) -> dict:
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint '{path}' does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    except Exception as e:  # any unpickling failure is a bad input, not a crash
        raise ValueError(f"cannot read checkpoint '{path}': {type(e).__name__}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"'{path}' is no checkpoint of this version of mrq_multitask.py; start a new run")
    return ckpt


def check_checkpoint(ckpt: dict, args: Args, tasks: list[str], resume: bool, dist: Dist) -> dict:
    """Refuses a checkpoint that does not fit this run: its networks, and for a resume its processes, tasks and
    replay. Returns it, or for a resume under torchrun rank r's own latest.rank{r}.pt, of the same step."""
    path, world = args.checkpoint, ckpt["world_size"]
    if resume and world != dist.world_size:
        raise ValueError(
            f"'{path}' was written by {world} process(es), this run has {dist.world_size}: resume under "
            f"torchrun --nproc-per-node {world} (1: no torchrun), or use --finetune / --eval-only"
        )
    for k in SHAPE_FLAGS + (("envs_per_task",) if resume else ()):
        saved, mine, flag = ckpt["args"][k], getattr(args, k), "--" + k.replace("_", "-")
        if saved != mine and not (k == "embedding" and args.native_shapes):  # no task input
            raise ValueError(f"the checkpoint has {flag} {saved}, this run {mine}; pass {flag} {saved}")
    if resume and ckpt["tasks"] != tasks:
        raise ValueError(f"the checkpoint's tasks are {' '.join(ckpt['tasks'])}: resume them, or --finetune")
    if resume and "buffer" not in ckpt:
        raise ValueError(f"'{path}' has no replay: resume from latest.pt (or --finetune / --eval-only)")
    if not (resume and dist.rank):
        return ckpt
    own_path = os.path.join(os.path.dirname(path), f"latest.rank{dist.rank}.pt")  # written next to latest.pt
    own = read_checkpoint(own_path)
    if own["counters"]["global_step"] != ckpt["counters"]["global_step"]:
        steps = own["counters"]["global_step"], ckpt["counters"]["global_step"]
        raise ValueError(f"'{own_path}' is of step {steps[0]}, '{path}' of step {steps[1]}")
    return own


def rng_states(agent: MRQAgent) -> dict:
    """This process's RNG states (under torchrun also the ensemble-member generator, the same on every rank)."""
    states = dict(python=random.getstate(), numpy=np.random.get_state(), torch=torch.get_rng_state())
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states if agent.member_gen is None else dict(states, members=agent.member_gen.get_state())


def set_rng_states(states: dict, agent: MRQAgent):
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])
    if agent.member_gen is not None:
        agent.member_gen.set_state(states["members"])


# --- torchrun ----------------------------------------------------------------------------------------------------


@dataclass
class Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    group: typing.Any = None  # the gloo group of the object collectives (rows, videos, probe), set in setup()


@torch.compiler.disable  # a collective: the compiled update breaks its graph here (called under torchrun only)
def average_gradients(params: list[torch.Tensor], world_size: int):
    """Mean of the ranks' gradients in place: one flat all-reduce (a missing gradient counts as zeros)."""
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    grads = [p.grad for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    tdist.all_reduce(flat)
    flat /= world_size
    parts = flat.split([g.numel() for g in grads])
    torch._foreach_copy_(grads, [f.view_as(g) for f, g in zip(parts, grads, strict=True)])


@torch.compiler.disable  # (called under torchrun only)
def all_gather(x: torch.Tensor, world_size: int) -> torch.Tensor:
    out = x.new_empty((world_size * x.shape[0], *x.shape[1:]))
    tdist.all_gather_single(out, x.contiguous())
    return out


def all_reduce(x: torch.Tensor, dist: Dist | None, op: str = "sum") -> torch.Tensor:
    """x summed (or its maximum, op="max") over the ranks, on the device (no host sync); x in one process."""
    if dist is None or dist.world_size == 1:
        return x
    x = x.clone()
    tdist.all_reduce(x, op=tdist.ReduceOp.SUM if op == "sum" else tdist.ReduceOp.MAX)
    return x


def gather_to_main(obj, dist: Dist) -> list | None:
    """Every rank's `obj` (picklable) in a list on rank 0, None elsewhere; [obj] in a single process."""
    if dist.world_size == 1:
        return [obj]
    out = [None] * dist.world_size if dist.rank == 0 else None
    tdist.gather_object(obj, out, dst=0, group=dist.group)
    return out


# --- GPU -----------------------------------------------------------------------------------------------------


class CudaGraphed:
    """`fn(*args)` as one CUDA graph per key (the non-tensor arguments, the tensors' shapes and dtypes; a Batch
    gives its fields): `warmup` eager calls on a side stream (lazy optimiser state, cuBLAS workspaces, compilation),
    then a capture on static copies of the tensors, then replays on them. The outputs are the graph's own, rewritten
    by the next replay; fn updates its state in place (a rebound attribute stays frozen in the graph) and never
    syncs with the host. Each graph has a memory pool of its own: graphs that share one can hand one graph's live
    buffers (a gradient another capture freed) to another's outputs; private pools cost memory, not correctness."""

    def __init__(self, fn, warmup: int = 3):
        self.fn, self.warmup = fn, warmup
        self.graphs: dict = {}  # key -> (graph, static input leaves, static outputs)
        self.calls: dict = {}  # key -> eager calls so far

    @staticmethod
    def _leaves(args) -> list:
        return [x for a in args for x in (a if isinstance(a, tuple) else (a,))]

    @staticmethod
    def _static(args) -> tuple:
        def copy(x):
            return x.clone() if isinstance(x, torch.Tensor) else x

        return tuple(type(a)(*map(copy, a)) if isinstance(a, tuple) else copy(a) for a in args)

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
        static_args = self._static(args)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):  # no pool argument: a private pool (see above)
            out = self.fn(*static_args)
        self.graphs[key] = (graph, self._leaves(static_args), out)
        graph.replay()  # capturing ran nothing: this call's work
        return out


class HostToDevice:
    """The one upload of a vector step's observations: on CUDA a pinned buffer and a non-blocking copy, elsewhere a
    copy (the tensor outlives the env's next step); the --obs rgb env's device tensors pass through."""

    def __init__(self, device: torch.device):
        self.device, self.pinned, self.copied = device, None, None

    def __call__(self, x) -> torch.Tensor:
        if isinstance(x, torch.Tensor):
            return x
        if self.device.type != "cuda":
            return torch.tensor(x, dtype=torch.float32, device=self.device)
        if self.pinned is None:  # the training envs' observations: one shape for the run
            self.pinned, self.copied = torch.empty(np.shape(x), pin_memory=True), torch.cuda.Event()
        self.copied.synchronize()  # long done in the loop (an action was read back since)
        self.pinned.numpy()[...] = x
        out = self.pinned.to(self.device, non_blocking=True)
        self.copied.record()
        return out


def replay_capacity(args: Args, specs: list, num_envs: int, record: int, device, saved=None) -> int:
    """Records per env ring (a resume: its checkpoint's): --buffer-size transitions shared by every rank's envs plus
    their episodes' last observations, capped at what the run can fill, and at least one whole episode (an episode
    never overwrites itself). This rank's rings and their sampling scratch (LAP: float weights and their cumulative
    sum, 8 B per record) must fit in 90% of the device's free memory (CUDA's, or the kernel's MemAvailable)."""
    capacity, lengths = saved, [s.episode_length for s in specs]
    if not saved:
        every_env, longest = len(specs) * args.envs_per_task, max(lengths)
        per_env, horizon = args.buffer_size // every_env, max(args.enc_horizon, args.q_horizon)
        if per_env < longest:
            raise ValueError(
                f"--buffer-size {args.buffer_size:,} leaves {per_env:,} transitions per env, less than one "
                f"episode ({longest} steps); use at least {every_env * longest:,}"
            )
        steps = min(per_env, -(-args.total_timesteps // every_env))  # what the run can fill
        capacity = max(steps + steps // min(lengths) + 2, longest + 2, horizon + 2)
    need, free = num_envs * capacity * (record + 8 * args.prioritized), None  # free None: unknown, no check
    if device.type == "cuda":
        free = torch.cuda.mem_get_info(device)[0]
    elif os.path.exists("/proc/meminfo"):
        with open("/proc/meminfo") as f:
            free = next((int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:")), None)
    if free is not None and need > 0.9 * free:
        raise ValueError(
            f"the replay buffer needs {need / 2**30:.2f} GiB ({num_envs} envs x {capacity:,} records of {record} B "
            f"+ sampling scratch) but {device} has {free / 2**30:.2f} GiB free; lower --buffer-size (now "
            f"{args.buffer_size:,} transitions)"
        )
    return capacity


# --- the command line and its checks -----------------------------------------------------------------------------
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
    """The command line as Args; the values of --preset are the defaults."""
    argv = list(sys.argv[1:] if argv is None else argv)
    check_flags(argv)
    preset = "mmbench"
    for i, token in enumerate(argv):  # check_flags made sure that a value follows
        if token.split("=")[0] == "--preset":
            preset = token.partition("=")[2] or argv[i + 1]
    try:  # tyro prints --help; its errors are the ones check_flags did not foresee
        default, console = Args(preset=preset, **PRESETS[preset]), {"-h", "--help"} & set(argv) != set()
        return tyro.cli(Args, args=argv, default=default, console_outputs=console)
    except SystemExit as e:
        if e.code:
            fail(f"cannot parse the command line '{' '.join(argv)}' (see --help)")
        raise


MINIMUMS = dict.fromkeys(("total_timesteps", "utd", "learning_starts", "eval_every", "save_every"), 0)
MINIMUMS |= dict.fromkeys(("eval_episodes", "batch_size", "buffer_size", "envs_per_task", "log_every"), 1)
MINIMUMS |= dict.fromkeys(("target_update_freq", "enc_horizon", "q_horizon", "probe_size", "frame_stack"), 1)
MINIMUMS |= dict(video_every=1, keep_checkpoints=0)


def validate(args: Args, dist: Dist) -> list[str]:
    """Every check of the flags by themselves (ranges, combinations, the device); returns the run's task list."""
    for k, low in MINIMUMS.items():
        if (getattr(args, k) or 0) < low:
            raise ValueError(f"--{k.replace('_', '-')} must be >= {low}, got {getattr(args, k)}")
    if args.dist_timeout <= 0:
        raise ValueError(f"--dist-timeout must be > 0, got {args.dist_timeout}")
    if (args.finetune or args.eval_only) and not args.checkpoint:
        raise ValueError("--finetune and --eval-only need --checkpoint PATH")
    if args.batch_size % dist.world_size:
        raise ValueError(f"--batch-size {args.batch_size} does not divide among {dist.world_size} processes")
    if args.q_bins == 1 or args.reward_bins < 2 or args.num_q == 1 or args.num_q < 0:
        raise ValueError("--q-bins must be 0 (scalar) or >= 2, --reward-bins >= 2, --num-q 0 (auto) or >= 2")
    if args.prioritized and args.sampling != "windows":  # LAP's priorities are per window, not per episode
        raise ValueError("--prioritized (LAP) needs --sampling windows; or pass --no-prioritized")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device cuda: no CUDA here (torch {torch.__version__}); valid here: auto, cpu")
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    args.torch_threads = args.torch_threads or int(os.environ.get("OMP_NUM_THREADS", 0)) or os.cpu_count()
    if args.cudagraphs and (args.device == "cpu" or dist.world_size > 1):
        raise ValueError("--cudagraphs needs CUDA and one process (on CPU or under torchrun use --compile)")
    if args.track and importlib.util.find_spec("wandb") is None:
        raise ValueError("--track needs wandb: pip install wandb")
    return envs.resolve_tasks(None if args.tasks else args.suite, args.tasks)


if __name__ == "__main__":
    main()
