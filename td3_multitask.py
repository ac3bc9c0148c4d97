"""Encoder-free multitask TD3: the "no predictive representation" ablation of multitask MR.Q on MMBench.

TD3 (Fujimoto, van Hoof & Meger, 2018, "Addressing Function Approximation Error in Actor-Critic Methods")
learns a deterministic policy pi(s, e) and an ensemble of critics Q_i(s, e, a) directly on the raw
zero-padded state s (128 dims) concatenated with the frozen task embedding e of the task's instruction.
It is multitask MR.Q (Fujimoto et al., 2025; multitask port johanobandoc/ScaleMRL) with the encoder, the
state-action embedding and the model head removed: the critics see [s, e, a] where MR.Q's see zsa, the actor
sees [s, e] where MR.Q's sees [zs, e]. Everything else follows MR.Q's `mmbench` preset, so a row of this
script's eval.csv can be read next to a row of mrq_multitask.py's.

Losses, for a replay window s_0, a_0, r_0..r_{H-1}, s_H of one episode of task k (discount g = gamma_k):
    a'  = clip(tanh(pi_targ(s_H, e)) + clip(eps, -c, c), -1, 1) * mask_k,   eps ~ N(0, sigma_targ^2)
    y   = sum_{t<H} g^t alive_t r_t + alive_H g^H min(Q_targ_i, Q_targ_j)(s_H, e, a'),  {i, j} ~ 2 random members
          (alive_t = prod_{u<t} (1 - terminated_u); MMBench never terminates, so alive = 1 there)
    L_Q = mean_i CE(Q_i(s_0, e, a_0 * mask_k), twohot(symlog y))   (or mean_i (Q_i - y)^2 with --no-distributional)
    a   = tanh(pre) * mask_k,  pre = pi(s_0, e)
    L_pi = -mean( mean(Q_i, Q_j)(s_0, e, a) / S ) + w_pre * mean_valid(pre^2),  S = RunningScale of Q (P95 - P5, min 1)
Every `policy_delay` critic updates the actor takes one step and the targets move by Polyak averaging,
theta_targ <- theta_targ + tau (theta - theta_targ). Acting: a = clip(tanh(pi(s, e)) + N(0, sigma_expl^2), -1, 1)
* mask_k while training, tanh(pi(s, e)) * mask_k in evaluation; uniform random (unmasked) actions while seeding.

Defaults and where they come from (ScaleMRL = MR.Q's `mmbench` preset, reference/mrq.md part B):

| hyperparameter | value | source / reason |
|---|---|---|
| batch size | 1024 | ScaleMRL |
| optimizer, lr, weight decay | AdamW, 3e-4, 1e-4 (actor and critic) | ScaleMRL value/policy optimizers |
| discount | per task from envs.py (0.99 for 500-step tasks, 0.95 for 100-step) | ScaleMRL / MMBench |
| multi-step return H | 5 | ScaleMRL Q horizon (README passes horizon=5) |
| replay | uniform windows of H transitions inside one episode, 1M transitions | ScaleMRL samples uniform windows; it has no encoder horizon here, so windows are Q-horizon long. 1M instead of 10M: storage keeps s and s' per row and must also fit a CPU run |
| critic | distributional, 101-bin two-hot on symlog in [-10, 10], soft CE; decode symexp(E[bin]) | ScaleMRL default (`--no-distributional`: scalar critic, MSE as in TD3) |
| ensemble size | from model size: small 3, base 5, large 5, xlarge 7 | ScaleMRL / Newt size table |
| target Q / policy Q | min / mean of 2 random members (fresh each update) | ScaleMRL (TD3's clipped double Q for an ensemble) |
| Q normalisation in pi loss | RunningScale: S <- S + 0.01 (max(P95 - P5, 1) - S), updated before use | ScaleMRL (`newt`) |
| target noise / clip | 0.2 / 0.3 | TD3 and ScaleMRL |
| exploration noise | 0.2 | ScaleMRL (TD3 paper: 0.1) |
| policy delay d | 1 | ScaleMRL updates its policy every step; d = 1 keeps the encoder the only difference. TD3's d = 2: `--policy-delay 2` |
| target update | Polyak tau 0.01 on every actor step | ScaleMRL (every step, i.e. d = 1); TD3 moves targets on actor steps |
| pre-activation penalty | 1e-5 mean(pre^2) over the task's real action dims | ScaleMRL (padded dims enter no loss) |
| gradient clipping | 20 on the critic, none on the actor | ScaleMRL |
| networks | Newt-style MLPs (Linear -> LayerNorm -> Mish hidden layers, plain Linear output), trunc-normal(0.02) init | ScaleMRL policy / Q nets |
| UTD | 0.075 updates per env step, summed over envs | ScaleMRL |
| seeding | 5 x num_envs x max episode length uniform random steps | ScaleMRL / MMBench |
| evaluation | every 10,000 x num_envs env steps, 2 episodes per env, deterministic | Newt / ScaleMRL trainer |

Model sizes. The actor and every critic member keep the depth of MR.Q's policy and Q networks (two hidden
layers); one width per size is used for both. It is the multiple of 64 whose total (actor + critic ensemble)
is closest to MR.Q's total (encoder + za + zsa + model head + Q ensemble + policy, Newt's size table) with the
default 384-d MiniLM embedding. Both counts are printed at start (MR.Q's is computed from its architecture).

| size | hidden width x layers | members | TD3 params (minilm) | MR.Q params (minilm) |
|---|---|---|---|---|
| small | 384 x 2 | 3 | 1.53M | 1.48M |
| base | 640 x 2 | 5 | 4.83M | 5.13M |
| large | 1280 x 2 | 5 | 14.58M | 15.19M |
| xlarge | 2560 x 2 | 7 | 65.18M | 66.54M |

Runs. A resume (`--checkpoint`, same tasks, sizes, horizon and buffer size) restores networks, optimizers,
RunningScale, counters, RNG states and the replay buffer (checkpoints hold it, so a resume continues the same
run); only the envs restart their episodes (their states are not saved), and the buffer ends the interrupted
episodes at the last stored step. `--finetune` loads the four networks only (task embeddings are inputs, so
new tasks need no new weights) and starts a fresh run with fresh optimizers, buffer and seeding phase.
`--eval-only` evaluates the checkpoint's policy on the given tasks (any tasks) in a new run dir.

Representation metrics. At the first evaluation after seeding, `--probe-size` stored states per task are drawn
from the buffer once and kept (checkpoints hold them). Each evaluation then adds one train.csv row (and
TensorBoard `repr/*`) with srank / pca95 of `input` = [s, e] and `critic_hidden` (member 0's last hidden layer on
[s, e, pi(s, e)]), and the dormant fractions (tau 0 and 0.025) of the actor's and the critic's hidden units.
`--save-features` writes those features with their task ids to features.npz at the end.

UTD is counted over all envs, so a single-task run gets only 0.075 updates per env step (1,312 updates in
20k steps; cartpole-balance scored 0.38 there). The learning check (tests/test_td3.py, marker slow) therefore
uses `--utd 0.5 --batch-size 128`, which draws about as many samples per env step as the preset (64 vs 77).

Usage:
    python td3_multitask.py --suite dmcontrol --model-size base
    python td3_multitask.py --tasks cartpole-balance --total-timesteps 20000
    python td3_multitask.py --checkpoint runs/RUN/checkpoints/latest.pt --suite dmcontrol           # resume
    python td3_multitask.py --checkpoint CKPT --finetune --tasks walker-run-backward               # finetune
    python td3_multitask.py --checkpoint CKPT --eval-only --suite dmcontrol                         # evaluate
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import io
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
from importlib import metadata
from pathlib import Path
from typing import Literal

import numpy as np
import torch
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
    embedding: Literal["minilm", "clip", "onehot"] = "minilm"
    """text encoder of the task instructions whose embedding conditions actor and critics"""
    model_size: Literal["small", "base", "large", "xlarge"] = "base"
    """network widths and ensemble size (table in the module docstring)"""
    utd: float = 0.075
    """gradient updates per environment step, counted over all parallel envs; fractions accumulate"""
    total_timesteps: int = 10_000_000
    """environment steps over all envs"""
    learning_starts: int | None = None
    """env steps (over all envs) of uniform random actions before the first update (default: 5 x num_envs x max episode length)"""
    batch_size: int = 1024
    """replay windows per gradient update"""
    buffer_size: int = 1_000_000
    """replay capacity in transitions over all envs"""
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
    """evaluation episodes per env (one env per task)"""
    log_every: int = 5_000
    """env steps between train.csv rows (metrics are read from the device only then)"""
    save_every: int | None = None
    """env steps between checkpoints (default 5 x eval interval); the last one is always written"""
    run_dir: str | None = None
    """output folder (default runs/{exp_name}__{suite or task}__{seed}__{unix time})"""
    checkpoint: str | None = None
    """checkpoint to resume (same tasks and sizes), finetune or evaluate"""
    finetune: bool = False
    """with --checkpoint: load the network weights only and start a fresh run on --tasks"""
    eval_only: bool = False
    """with --checkpoint: evaluate and exit"""
    track: bool = False
    """log to Weights & Biases"""
    wandb_project: str = "mmbench"
    """Weights & Biases project"""
    compile: bool = False
    """torch.compile the loss and act functions"""
    probe_size: int = 256
    """probe states per task (drawn once from the replay buffer) for the representation metrics"""
    save_features: bool = False
    """write the probe features with their task ids to <run_dir>/features.npz at the end of the run"""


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


# Encoder-free widths matched to MR.Q's parameter count (module docstring); num_q is MR.Q's ensemble size.
MODEL_SIZES = {
    "small": dict(hidden_dim=384, num_layers=2, num_q=3),
    "base": dict(hidden_dim=640, num_layers=2, num_q=5),
    "large": dict(hidden_dim=1280, num_layers=2, num_q=5),
    "xlarge": dict(hidden_dim=2560, num_layers=2, num_q=7),
}
# Newt's size table as MR.Q uses it, only to print MR.Q's parameter count next to ours.
MRQ_SIZES = {
    "small": dict(enc_dim=128, mlp_dim=256, latent_dim=384, num_enc_layers=2, num_q=3),
    "base": dict(enc_dim=256, mlp_dim=512, latent_dim=512, num_enc_layers=2, num_q=5),
    "large": dict(enc_dim=1024, mlp_dim=1024, latent_dim=512, num_enc_layers=3, num_q=5),
    "xlarge": dict(enc_dim=2048, mlp_dim=2048, latent_dim=704, num_enc_layers=4, num_q=7),
}
MRQ_ZA_DIM = 256
NUM_BINS, VMIN, VMAX = 101, -10.0, 10.0
SEEDING_ROUNDS = 5
SCALE_TAU = 0.01  # RunningScale's own rate (Newt), independent of the target tau
EVAL_SEED_OFFSET = 10_000


def mrq_param_count(size: str, task_dim: int, num_bins: int = NUM_BINS) -> int:
    """Parameters of ScaleMRL's MR.Q at `size` (online networks; LayerNorms affine as in Newt's NormedLinear)."""
    c = MRQ_SIZES[size]

    def linear(i, o):
        return i * o + o

    def mlp(i, hidden, o):  # NormedLinear hidden layers (Linear + affine LayerNorm), plain Linear output
        return sum(linear(a, b) + 2 * b for a, b in zip([i, *hidden[:-1]], hidden, strict=True)) + linear(
            hidden[-1], o
        )

    e, m, z = c["enc_dim"], c["mlp_dim"], c["latent_dim"]
    encoder = mlp(envs.MAX_OBS_DIM + task_dim, [e] * max(c["num_enc_layers"] - 1, 1), z) + 2 * z
    za = linear(envs.MAX_ACTION_DIM, MRQ_ZA_DIM)
    zsa = mlp(z + MRQ_ZA_DIM, [m, m], z)
    head = linear(
        z, 1 + z + num_bins
    )  # done, next zs, reward logits (mrq_multitask.py keeps the done output)
    q_ensemble = c["num_q"] * mlp(z, [m, m], num_bins)
    policy = mlp(z + task_dim, [m, m], envs.MAX_ACTION_DIM)
    return encoder + za + zsa + head + q_ensemble + policy


# ----------------------------------------------------------------------------------------------------------
# Building blocks and networks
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
    if isinstance(module, nn.Linear | EnsembleLinear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        nn.init.zeros_(module.bias)


class EnsembleLinear(nn.Module):
    """`members` independent linear layers applied as one batched matmul: (E, B, in) -> (E, B, out)."""

    def __init__(self, members: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(members, 1, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm with a separate scale and shift per ensemble member."""

    def __init__(self, members: int, dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(members, 1, dim))
        self.bias = nn.Parameter(torch.zeros(members, 1, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x, x.shape[-1:]) * self.weight + self.bias


def mlp(
    in_dim: int, hidden_dim: int, num_layers: int, out_dim: int, members: int | None = None
) -> nn.Sequential:
    """Newt's mlp: `num_layers` x (Linear -> LayerNorm -> Mish), then a plain Linear; batched over `members`."""
    layers, dims = [], [in_dim] + [hidden_dim] * num_layers
    for a, b in zip(dims[:-1], dims[1:], strict=True):
        if members is None:
            layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.Mish()]
        else:
            layers += [EnsembleLinear(members, a, b), EnsembleLayerNorm(members, b), nn.Mish()]
    layers.append(
        nn.Linear(hidden_dim, out_dim) if members is None else EnsembleLinear(members, hidden_dim, out_dim)
    )
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """pi([s, e]) -> pre-tanh action (B, 16)."""

    def __init__(self, task_dim: int, hidden_dim: int, num_layers: int):
        super().__init__()
        self.net = mlp(envs.MAX_OBS_DIM + task_dim, hidden_dim, num_layers, envs.MAX_ACTION_DIM)

    def forward(self, obs_task: torch.Tensor) -> torch.Tensor:
        return self.net(obs_task)


class CriticEnsemble(nn.Module):
    """Q_i([s, e, a]) for every member i at once -> (E, B, NUM_BINS) logits (or (E, B, 1) for a scalar critic)."""

    def __init__(self, task_dim: int, hidden_dim: int, num_layers: int, num_q: int, out_dim: int):
        super().__init__()
        self.num_q = num_q
        in_dim = envs.MAX_OBS_DIM + task_dim + envs.MAX_ACTION_DIM
        self.net = mlp(in_dim, hidden_dim, num_layers, out_dim, members=num_q)

    def forward(self, obs_task_action: torch.Tensor) -> torch.Tensor:
        return self.net(obs_task_action.expand(self.num_q, *obs_task_action.shape))


# ----------------------------------------------------------------------------------------------------------
# Representation and training-dynamics metrics (only at evaluation, on a fixed probe set of replay states)
# ----------------------------------------------------------------------------------------------------------


def srank(features: torch.Tensor, delta: float = 0.01) -> int:
    """Effective rank (Kumar et al., 2021): the fewest singular values whose sum reaches 1 - delta of the total."""
    s = torch.linalg.svdvals(features.double())
    cum = torch.cumsum(s, 0) / s.sum().clamp_min(1e-12)
    return min(int((cum < 1 - delta).sum()) + 1, s.numel())


def pca_dim(features: torch.Tensor, share: float = 0.95) -> int:
    """The fewest principal components of the centred features that explain `share` of the variance."""
    var = torch.linalg.svdvals((features - features.mean(0)).double()) ** 2
    cum = torch.cumsum(var, 0) / var.sum().clamp_min(1e-12)
    return min(int((cum < share).sum()) + 1, var.numel())


@torch.no_grad()
def dormant_fractions(net: nn.Module, forward, taus=(0.0, 0.025)) -> dict[float, float]:
    """Fraction of `net`'s hidden units whose normalised score is <= tau (Sokar et al., 2023).

    Hidden units are the outputs of the activation modules (Mish here) inside `net`; `forward()` runs the
    network. A unit's score is its mean |activation| over the batch divided by the mean of that over its
    layer; for a batched ensemble (E, B, H) every (member, unit) is a unit normalised within its member's layer.
    """
    acts: list[torch.Tensor] = []
    hooks = [m.register_forward_hook(lambda _m, _i, out: acts.append(out.abs().mean(-2)))
             for m in net.modules() if isinstance(m, (nn.ReLU, nn.ELU, nn.Mish))]  # fmt: skip
    try:
        forward()
    finally:
        for h in hooks:
            h.remove()
    scores = torch.cat([(a / a.mean(-1, keepdim=True).clamp_min(1e-12)).flatten() for a in acts])
    return {tau: (scores <= tau).float().mean().item() for tau in taus}


FEATURES = ("input", "critic_hidden")
NETWORKS = ("actor", "critic")
TAUS = (0.0, 0.025)
METRIC_COLUMNS = [f"{m}_{f}" for f in FEATURES for m in ("srank", "pca95")] + [
    f"dormant_tau{t:g}_{n}" for n in NETWORKS for t in TAUS
]


# ----------------------------------------------------------------------------------------------------------
# Replay buffer
# ----------------------------------------------------------------------------------------------------------


class ReplayBuffer:
    """Per-env ring buffers on the training device; samples uniform windows of `horizon` transitions.

    Row t of env j holds (s_t, a_t, r_t, s'_t, terminated_t, truncated_t); s'_t is stored because with
    same-step autoreset the next row starts the next episode. A window start is valid once its `horizon` rows
    are written and no episode was truncated before its last row (it ends inside one episode, as MR.Q's
    windows do). A termination inside a window is handled by the alive mask of the target.
    """

    def __init__(
        self, capacity: int, num_envs: int, horizon: int, task_ids: np.ndarray, device: torch.device
    ):
        self.cap = max(capacity // num_envs, horizon)  # rows per env
        self.num_envs, self.horizon, self.device = num_envs, horizon, device
        shape = (self.cap, num_envs)
        self.data = {
            "obs": torch.zeros(*shape, envs.MAX_OBS_DIM, device=device),
            "action": torch.zeros(*shape, envs.MAX_ACTION_DIM, device=device),
            "reward": torch.zeros(*shape, device=device),
            "next_obs": torch.zeros(*shape, envs.MAX_OBS_DIM, device=device),
            "terminated": torch.zeros(*shape, device=device),
            "truncated": torch.zeros(*shape, dtype=torch.bool, device=device),
        }
        self.valid = torch.zeros(self.cap * num_envs, device=device)  # sampling weights of window starts
        self.task_ids = torch.as_tensor(task_ids, device=device)
        self.ptr, self.size = 0, 0

    def add(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        row = {"obs": obs, "action": action, "reward": reward, "next_obs": next_obs, "terminated": terminated}
        for k, v in row.items():
            self.data[k][self.ptr] = torch.as_tensor(np.asarray(v, dtype=np.float32), device=self.device)
        self.data["truncated"][self.ptr] = torch.as_tensor(truncated, device=self.device)
        self.size = min(self.size + 1, self.cap)
        # rows start..ptr form the window that just completed; later starts now reach into stale rows
        rows = [(self.ptr - k) % self.cap for k in range(self.horizon - 1, -1, -1)]
        valid = self.valid.view(self.cap, self.num_envs)
        valid[rows[1:]] = 0.0
        if self.size >= self.horizon:
            valid[rows[0]] = (~self.data["truncated"][rows[:-1]].any(0)).float()
        self.ptr = (self.ptr + 1) % self.cap

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        flat = torch.multinomial(self.valid, batch_size, replacement=True)
        start, env = flat // self.num_envs, flat % self.num_envs
        rows = (start[:, None] + torch.arange(self.horizon, device=self.device)) % self.cap
        d = self.data
        return {
            "obs": d["obs"][start, env],
            "action": d["action"][start, env],
            "reward": d["reward"][rows, env[:, None]],
            "terminated": d["terminated"][rows, env[:, None]],
            "next_obs": d["next_obs"][rows[:, -1], env],
            "task": self.task_ids[env],
        }

    def probe(self, per_task: int, seed: int) -> dict[str, torch.Tensor]:
        """Up to `per_task` stored states of each task, uniformly without replacement (own RNG)."""
        gen = torch.Generator().manual_seed(seed)
        obs, task = [], []
        env_tasks = self.task_ids.cpu()
        for k in env_tasks.unique().tolist():
            states = self.data["obs"][: self.size, (env_tasks == k).nonzero()[:, 0].to(self.device)]
            states = states.reshape(-1, states.shape[-1])
            pick = torch.randperm(len(states), generator=gen)[:per_task].to(self.device)
            obs.append(states[pick])
            task.append(torch.full((len(pick),), k, dtype=torch.long, device=self.device))
        return {"obs": torch.cat(obs), "task": torch.cat(task)}

    def state_dict(self) -> dict:
        data = {k: v[: self.size].cpu() for k, v in self.data.items()}
        valid = self.valid.view(self.cap, self.num_envs)[: self.size].cpu()
        return {"data": data, "valid": valid, "ptr": self.ptr, "size": self.size}

    def load_state_dict(self, state: dict) -> None:
        self.ptr, self.size = state["ptr"], state["size"]
        for k, v in state["data"].items():
            self.data[k][: self.size] = v.to(self.device)
        self.valid.view(self.cap, self.num_envs)[: self.size] = state["valid"].to(self.device)
        # the envs restart their episodes on resume, so the interrupted ones end at the last written row
        if self.size:
            self.data["truncated"][(self.ptr - 1) % self.cap] = True


# ----------------------------------------------------------------------------------------------------------
# Agent
# ----------------------------------------------------------------------------------------------------------


def smoothed_action(mean_action: torch.Tensor, mask: torch.Tensor, std: float, clip: float) -> torch.Tensor:
    """TD3's target policy smoothing: clipped Gaussian noise, clipped action, padded dims zeroed."""
    noise = (torch.randn_like(mean_action) * std).clamp(-clip, clip)
    return (mean_action + noise).clamp(-1.0, 1.0) * mask


def nstep_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    discount: torch.Tensor,
    next_q: torch.Tensor,
    members: torch.Tensor,
) -> torch.Tensor:
    """y = sum_t g^t alive_t r_t + alive_H g^H min_{i in members} next_q_i; reward/terminated (B, H), next_q (E, B)."""
    horizon = reward.shape[1]
    powers = discount[:, None] ** torch.arange(horizon + 1, device=reward.device)
    alive = torch.cumprod(torch.cat([torch.ones_like(terminated[:, :1]), 1 - terminated], 1), 1)
    ret = (powers[:, :-1] * alive[:, :-1] * reward).sum(1)
    return ret + alive[:, -1] * powers[:, -1] * next_q[members].min(0).values


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


class TD3Agent(nn.Module):
    """Actor, critic ensemble, their targets and optimizers; act() and update() never sync with the host."""

    def __init__(
        self,
        task_embeddings,
        action_masks,
        discounts,
        args: Args,
        hidden_dim: int,
        num_layers: int,
        num_q: int,
        device: torch.device | str = "cpu",
    ):
        super().__init__()
        self.args, self.num_updates = args, 0
        self.register_buffer("task_emb", torch.as_tensor(task_embeddings, dtype=torch.float32))
        self.register_buffer("action_mask", torch.as_tensor(action_masks, dtype=torch.float32))
        self.register_buffer("discount", torch.as_tensor(discounts, dtype=torch.float32))
        self.register_buffer("q_scale", torch.ones(()))
        self.register_buffer("bins", torch.linspace(VMIN, VMAX, NUM_BINS))
        self.register_buffer("quantiles", torch.tensor([0.05, 0.95]))
        task_dim = self.task_emb.shape[1]
        self.actor = Actor(task_dim, hidden_dim, num_layers)
        self.critic = CriticEnsemble(
            task_dim, hidden_dim, num_layers, num_q, NUM_BINS if args.distributional else 1
        )
        self.apply(init_weights)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.to(device)
        opt = dict(
            lr=args.lr, weight_decay=args.weight_decay, fused=torch.device(device).type in ("cpu", "cuda")
        )
        self.actor_opt = torch.optim.AdamW(self.actor.parameters(), **opt)
        self.critic_opt = torch.optim.AdamW(self.critic.parameters(), **opt)
        self.act_fn, self.critic_loss_fn, self.actor_loss_fn = self._act, self.critic_loss, self.actor_loss
        if args.compile:
            self.act_fn, self.critic_loss_fn, self.actor_loss_fn = map(
                torch.compile, (self._act, self.critic_loss, self.actor_loss)
            )

    def q_values(self, out: torch.Tensor) -> torch.Tensor:
        """Critic outputs (E, B, bins) -> scalar Q (E, B)."""
        if self.args.distributional:
            return symexp(torch.softmax(out, -1) @ self.bins)
        return out[..., 0]

    def random_members(self) -> torch.Tensor:
        return torch.randperm(self.critic.num_q, device=self.bins.device)[:2]

    def _act(self, obs: torch.Tensor, task: torch.Tensor, explore: bool) -> torch.Tensor:
        action = torch.tanh(self.actor(torch.cat([obs, self.task_emb[task]], -1)))
        if explore:
            action = (action + torch.randn_like(action) * self.args.exploration_noise).clamp(-1.0, 1.0)
        return action * self.action_mask[task]

    @torch.no_grad()
    def act(self, obs: torch.Tensor, task: torch.Tensor, explore: bool) -> torch.Tensor:
        return self.act_fn(obs, task, explore)

    def critic_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        a, task = self.args, batch["task"]
        emb, mask = self.task_emb[task], self.action_mask[task]
        with torch.no_grad():
            next_state = torch.cat([batch["next_obs"], emb], -1)
            mean_action = torch.tanh(self.actor_target(next_state))
            next_action = smoothed_action(mean_action, mask, a.target_policy_noise, a.noise_clip)
            next_q = self.q_values(self.critic_target(torch.cat([next_state, next_action], -1)))
            members = self.random_members()
            target = nstep_target(batch["reward"], batch["terminated"], self.discount[task], next_q, members)
        out = self.critic(torch.cat([batch["obs"], emb, batch["action"] * mask], -1))
        if a.distributional:
            loss = -(two_hot(target) * F.log_softmax(out, -1)).sum(-1).mean()
        else:
            loss = (out[..., 0] - target).pow(2).mean()
        return loss, {"q_mean": self.q_values(out.detach()).mean(), "target_mean": target.mean()}

    def actor_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        emb, mask = self.task_emb[batch["task"]], self.action_mask[batch["task"]]
        state = torch.cat([batch["obs"], emb], -1)
        pre = self.actor(state)
        q = self.q_values(self.critic(torch.cat([state, torch.tanh(pre) * mask], -1)))
        q = q[self.random_members()].mean(0)
        with torch.no_grad():
            low, high = torch.quantile(q, self.quantiles)
            q_scale = torch.lerp(self.q_scale, (high - low).clamp(min=1.0), SCALE_TAU)
        loss = -(q / q_scale).mean() + self.args.pre_activ_weight * (pre.pow(2) * mask).sum() / mask.sum()
        return loss, {"q_scale": q_scale}

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One critic step; every `policy_delay`-th call also one actor step and the target update."""
        loss, metrics = self.critic_loss_fn(batch)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        metrics["critic_grad_norm"] = nn.utils.clip_grad_norm_(
            self.critic.parameters(), self.args.value_grad_clip
        )
        self.critic_opt.step()
        metrics["value_loss"] = loss.detach()
        if self.num_updates % self.args.policy_delay == 0:
            loss, actor_metrics = self.actor_loss_fn(batch)
            self.actor_opt.zero_grad(set_to_none=True)
            loss.backward(inputs=list(self.actor.parameters()))
            self.actor_opt.step()
            self.q_scale.copy_(actor_metrics["q_scale"])
            metrics["policy_loss"] = loss.detach()
            soft_update(self.actor_target, self.actor, self.args.tau)
            soft_update(self.critic_target, self.critic, self.args.tau)
        self.num_updates += 1
        return metrics

    @torch.no_grad()
    def probe_metrics(self, obs: torch.Tensor, task: torch.Tensor) -> tuple[dict, dict]:
        """Representation metrics (METRIC_COLUMNS) and the features on the probe states (eval mode)."""
        was_training = self.training
        self.eval()
        inp = torch.cat([obs, self.task_emb[task]], -1)
        critic_in = torch.cat([inp, torch.tanh(self.actor(inp)) * self.action_mask[task]], -1)
        hidden = self.critic.net[:-1](critic_in.expand(self.critic.num_q, *critic_in.shape))[0]
        feats = {"input": inp, "critic_hidden": hidden}
        metrics = {}
        for name, f in feats.items():
            metrics[f"srank_{name}"], metrics[f"pca95_{name}"] = srank(f), pca_dim(f)
        for name, net, fwd in (("actor", self.actor, lambda: self.actor(inp)),
                               ("critic", self.critic, lambda: self.critic(critic_in))):  # fmt: skip
            for tau, frac in dormant_fractions(net, fwd, TAUS).items():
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
# Evaluation, checkpoints, logging
# ----------------------------------------------------------------------------------------------------------


def evaluate(agent: TD3Agent, env, episodes: int, seed: int) -> list[dict]:
    """Deterministic episodes until every env has finished `episodes`; one row per task (means over its episodes)."""
    device = agent.bins.device
    obs, _ = env.reset(seed=seed)
    task = torch.as_tensor(env.task_ids, device=device)
    finished = [[] for _ in range(env.num_envs)]
    while min(len(f) for f in finished) < episodes:
        action = agent.act(torch.as_tensor(obs, device=device), task, explore=False).cpu().numpy()
        obs, _, _, _, infos = env.step(action)
        if "final_info" in infos:
            info = infos["final_info"]
            for j in np.flatnonzero(info["_score"]):
                if len(finished[j]) < episodes:
                    finished[j].append((info["episode_return"][j], info["score"][j], info["success"][j]))
    rows = []
    for i, name in enumerate(env.task_names):
        ret, score, success = np.mean(
            [e for j in np.flatnonzero(env.task_ids == i) for e in finished[j]], axis=0
        )
        rows.append(
            dict(task=name, suite=envs.TASKS[name].suite, episode_return=ret, score=score, success=success)
        )
    return rows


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


# the first eight as in mrq_multitask.py's train.csv
LOG_COLUMNS = ["step", "wallclock_s", "sps", "avg_score", "updates", "value_loss", "policy_loss", "q_mean",
               "policy_scale", "target_mean", "critic_grad_norm"]  # fmt: skip
TRAIN_COLUMNS = LOG_COLUMNS + METRIC_COLUMNS  # metric columns are filled on the one row per evaluation
EVAL_COLUMNS = ["step", "wallclock_s", "task", "suite", "episode_return", "score", "success"]
CONFIG_KEYS = ("model_size", "distributional", "embedding")  # must match to load networks
RESUME_KEYS = ("tasks", "q_horizon", "buffer_size")  # must also match to resume


def rng_state() -> dict:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def checkpoint_state(
    config: dict, agent: TD3Agent, buffer: ReplayBuffer, counters: dict, probe: dict | None = None
) -> dict:
    """Everything a resume needs to continue the same run (the envs restart their episodes)."""
    return {
        "config": config,
        "networks": agent.networks_state(),
        "optimizers": {"actor": agent.actor_opt.state_dict(), "critic": agent.critic_opt.state_dict()},
        "q_scale": agent.q_scale.clone(),
        "num_updates": agent.num_updates,
        "counters": dict(counters),
        "rng": rng_state(),
        "buffer": buffer.state_dict(),
        "probe": None if probe is None else {k: v.cpu() for k, v in probe.items()},
    }


def restore_checkpoint(state: dict, agent: TD3Agent, buffer: ReplayBuffer) -> dict:
    """Inverse of checkpoint_state (networks included); returns the step counters."""
    agent.load_networks(state["networks"])
    agent.actor_opt.load_state_dict(state["optimizers"]["actor"])
    agent.critic_opt.load_state_dict(state["optimizers"]["critic"])
    agent.q_scale.copy_(state["q_scale"])
    agent.num_updates = state["num_updates"]
    buffer.load_state_dict(state["buffer"])
    set_rng_state(state["rng"])
    return dict(state["counters"])


def save_checkpoint(folder: Path, state: dict) -> Path:
    """Atomic write of step_{N}.pt, then latest.pt as a hard link (or copy) of it, also atomic."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"step_{state['counters']['global_step']}.pt"
    torch.save(state, folder / ".step.tmp")
    os.replace(folder / ".step.tmp", path)
    tmp = folder / ".latest.tmp"
    tmp.unlink(missing_ok=True)
    try:
        os.link(path, tmp)
    except OSError:
        tmp.write_bytes(path.read_bytes())
    os.replace(tmp, folder / "latest.pt")
    return path


def load_checkpoint(path: str, config: dict, resume: bool) -> dict:
    """Load and check that the checkpoint fits this run's networks (and tasks, when resuming)."""
    if not Path(path).is_file():
        raise ValueError(f"checkpoint '{path}' does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
        saved = state["config"]
    except Exception as e:  # a truncated or foreign file
        raise ValueError(f"cannot read checkpoint '{path}': {type(e).__name__}") from None
    for key in CONFIG_KEYS + (RESUME_KEYS if resume else ()):
        if saved.get(key) != config[key]:
            raise ValueError(
                f"checkpoint '{path}' was made with {key}={saved.get(key)}; this run has {key}={config[key]}"
            )
    return state


def package_versions() -> dict:
    versions = {"python": platform.python_version()}
    for name in ("torch", "numpy", "gymnasium", "mujoco", "dm-control", "metaworld", "tyro"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


# ----------------------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------------------


def validate(args: Args) -> list[str]:
    """Raise ValueError with a one-line message for any bad input; return the resolved task list."""
    for name in ("total_timesteps", "learning_starts", "utd", "eval_every", "save_every", "seed"):
        if (getattr(args, name) or 0) < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    for name in (
        "batch_size",
        "buffer_size",
        "q_horizon",
        "eval_episodes",
        "log_every",
        "policy_delay",
        "probe_size",
    ):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.buffer_size > 2**24:  # torch.multinomial's limit on categories
        raise ValueError(f"--buffer-size must be <= {2**24}, got {args.buffer_size}")
    if not 0.0 < args.tau <= 1.0:
        raise ValueError(f"--tau must be in (0, 1], got {args.tau}")
    if (args.finetune or args.eval_only) and not args.checkpoint:
        raise ValueError("--finetune and --eval-only need --checkpoint PATH")
    if args.finetune and args.eval_only:
        raise ValueError("choose one of --finetune and --eval-only")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda but CUDA is not available; valid here: auto, cpu")
    return envs.resolve_tasks(None if args.tasks else args.suite, args.tasks)


def next_multiple(step: int, every: int) -> float:
    """The first multiple of `every` after `step` (never, for every = 0)."""
    return (step // every + 1) * every if every > 0 else math.inf


def main() -> None:
    args = parse_args()
    try:
        tasks = validate(args)
        config = {"tasks": tasks, "model_size": args.model_size, "distributional": args.distributional,
                  "embedding": args.embedding, "q_horizon": args.q_horizon, "buffer_size": args.buffer_size}  # fmt: skip
        resume = bool(args.checkpoint) and not (args.finetune or args.eval_only)
        ckpt = load_checkpoint(args.checkpoint, config, resume) if args.checkpoint else None
        random.seed(args.seed)
        np.random.seed(args.seed)
        torch.manual_seed(args.seed)
        train_env = (
            None if args.eval_only else envs.make_multitask_env(tasks, args.seed, encoder=args.embedding)
        )
        eval_env = envs.make_multitask_env(tasks, args.seed + EVAL_SEED_OFFSET, encoder=args.embedding)
        if args.track:
            try:
                import wandb
            except ImportError:
                raise ValueError("--track needs Weights & Biases: pip install wandb") from None
    except ValueError as e:
        print(f"{Path(__file__).name}: error: {e}", file=sys.stderr)
        sys.exit(2)

    device = torch.device(
        "cuda" if args.device == "auto" and torch.cuda.is_available() else args.device.replace("auto", "cpu")
    )
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    num_envs = eval_env.num_envs
    max_len = int(eval_env.episode_lengths.max())
    learning_starts = (
        SEEDING_ROUNDS * num_envs * max_len if args.learning_starts is None else args.learning_starts
    )
    eval_every = 10_000 * num_envs if args.eval_every is None else args.eval_every
    save_every = 5 * (eval_every or 10_000 * num_envs) if args.save_every is None else args.save_every
    size = MODEL_SIZES[args.model_size]
    env_tables = (eval_env.task_embeddings, eval_env.action_masks, eval_env.discounts)
    agent = TD3Agent(*env_tables, args, **size, device=device)
    task_dim = eval_env.task_embeddings.shape[1]
    actor_params = sum(p.numel() for p in agent.actor.parameters())
    critic_params = sum(p.numel() for p in agent.critic.parameters())
    mrq_params = mrq_param_count(args.model_size, task_dim)
    print(
        f"params ({args.model_size}, task_dim {task_dim}): td3 {actor_params + critic_params:,} "
        f"(actor {actor_params:,} + {size['num_q']} critics {critic_params:,}) | mrq {mrq_params:,}"
    )

    buffer = (
        None
        if args.eval_only
        else ReplayBuffer(args.buffer_size, num_envs, args.q_horizon, eval_env.task_ids, device)
    )
    counters = dict(global_step=0, update_tokens=0.0, next_eval=0, next_save=next_multiple(0, save_every),
                    next_log=args.log_every, elapsed=0.0)  # fmt: skip
    probe = None  # fixed probe states {"obs", "task"} for the representation metrics, drawn after seeding
    if resume:
        counters = restore_checkpoint(ckpt, agent, buffer)
        if ckpt.get("probe") is not None:
            probe = {k: v.to(device) for k, v in ckpt["probe"].items()}
    elif ckpt is not None:
        agent.load_networks(ckpt["networks"])
        counters["global_step"] = ckpt["counters"]["global_step"] if args.eval_only else 0
    del ckpt
    label = args.suite if not args.tasks else (tasks[0] if len(tasks) == 1 else f"{len(tasks)}tasks")
    if args.run_dir:
        run_dir = Path(args.run_dir)
    elif resume:
        run_dir = Path(args.checkpoint).resolve().parent.parent
    else:
        run_dir = Path("runs") / f"{args.exp_name}__{label}__{args.seed}__{int(time.time())}"
    run_dir.mkdir(parents=True, exist_ok=True)
    resolved = dict(tasks=tasks, num_envs=num_envs, learning_starts=learning_starts, eval_every=eval_every,
                    save_every=save_every, device=str(device), task_dim=task_dim, **size,
                    td3_params=actor_params + critic_params, mrq_params=mrq_params, run_dir=str(run_dir),
                    resumed_from=args.checkpoint if resume else None)  # fmt: skip
    meta = dict(args=asdict(args), resolved=resolved, versions=package_versions(), git_commit=git_commit())
    (run_dir / "config.json").write_text(json.dumps(meta, indent=2, default=str))
    if args.compile:
        torch.set_float32_matmul_precision("high")

    from torch.utils.tensorboard import SummaryWriter  # slow import, after input checks

    if args.track:
        wandb.init(
            project=args.wandb_project,
            name=run_dir.name,
            config=meta,
            sync_tensorboard=True,
            dir=str(run_dir),
        )
    writer = SummaryWriter(str(run_dir))
    eval_log = CSVLog(run_dir / "eval.csv", EVAL_COLUMNS)
    start_time, elapsed0 = time.time(), counters["elapsed"]
    avg_score = float("nan")
    features = None  # probe features of the latest evaluation (for --save-features)
    train_log = None if args.eval_only else CSVLog(run_dir / "train.csv", TRAIN_COLUMNS)

    def run_evaluation(step: int) -> float:
        rows = evaluate(agent, eval_env, args.eval_episodes, args.seed + EVAL_SEED_OFFSET)
        wall = round(elapsed0 + time.time() - start_time, 2)
        for row in rows:
            eval_log.write(dict(step=step, wallclock_s=wall, **row))
            writer.add_scalar(f"eval/score/{row['task']}", row["score"], step)
            writer.add_scalar(f"eval/return/{row['task']}", row["episode_return"], step)
        for suite in sorted({r["suite"] for r in rows}):
            writer.add_scalar(
                f"eval/suite_score/{suite}", np.mean([r["score"] for r in rows if r["suite"] == suite]), step
            )
        score = float(np.mean([r["score"] for r in rows]))
        writer.add_scalar("eval/avg_score", score, step)
        nonlocal probe, features
        if probe is None and buffer is not None and step >= learning_starts and buffer.size > 0:
            probe = buffer.probe(args.probe_size, args.seed)
        if probe is not None and not args.eval_only:
            metrics, features = agent.probe_metrics(probe["obs"], probe["task"])
            train_log.write(dict(step=step, wallclock_s=wall, **metrics))
            for k, v in metrics.items():
                writer.add_scalar(f"repr/{k}", v, step)
        return score

    if args.eval_only:
        avg_score = run_evaluation(counters["global_step"])
        writer.close()
        print(f"final: step={counters['global_step']} avg_score={avg_score:.3f}")
        return

    task_t = torch.as_tensor(train_env.task_ids, device=device)
    global_step = counters["global_step"]
    if global_step == 0:  # a resumed run has evaluated this step already
        avg_score = run_evaluation(0)
        counters["next_eval"] = next_multiple(0, eval_every)
    last_eval_step = 0 if global_step == 0 else None
    sums, counts, train_scores = {}, {}, []
    log_time, log_step = time.time(), global_step

    from tqdm import tqdm

    bar = tqdm(
        total=args.total_timesteps,
        initial=min(global_step, args.total_timesteps),
        unit="step",
        dynamic_ncols=True,
    )
    obs, _ = train_env.reset(seed=args.seed + global_step)
    while global_step < args.total_timesteps:
        if global_step < learning_starts:
            action = np.random.uniform(-1.0, 1.0, (num_envs, envs.MAX_ACTION_DIM)).astype(np.float32)
        else:
            action = agent.act(torch.as_tensor(obs, device=device), task_t, explore=True).cpu().numpy()
        next_obs, reward, terminated, truncated, infos = train_env.step(action)
        real_next_obs = next_obs
        if "final_obs" in infos:
            real_next_obs = np.where(infos["_final_obs"][:, None], infos["final_obs"], next_obs)
            info = infos["final_info"]
            train_scores += [float(info["score"][j]) for j in np.flatnonzero(info["_score"])]
        buffer.add(obs, action, reward, real_next_obs, terminated, truncated)
        obs = next_obs
        global_step += num_envs
        bar.update(num_envs)

        if global_step >= learning_starts and buffer.size >= args.q_horizon:
            counters["update_tokens"] += num_envs * args.utd
            while counters["update_tokens"] >= 1.0:
                counters["update_tokens"] -= 1.0
                for k, v in agent.update(buffer.sample(args.batch_size)).items():
                    sums[k] = sums[k] + v if k in sums else v
                    counts[k] = counts.get(k, 0) + 1

        if global_step >= counters["next_log"]:
            counters["next_log"] = next_multiple(global_step, args.log_every)
            sps = (global_step - log_step) / max(time.time() - log_time, 1e-9)
            log_time, log_step = time.time(), global_step
            means = torch.stack([sums[k] / counts[k] for k in sums]).tolist() if sums else []
            values = dict(zip(sums, means, strict=True))
            train_score = float(np.mean(train_scores)) if train_scores else float("nan")
            row = dict(step=global_step, wallclock_s=round(elapsed0 + time.time() - start_time, 2), sps=round(sps, 1),
                       avg_score=train_score, updates=agent.num_updates, policy_scale=agent.q_scale.item())  # fmt: skip
            row.update({k: values.get(k, float("nan")) for k in LOG_COLUMNS if k not in row})
            train_log.write(row)
            for k in LOG_COLUMNS[2:]:
                if not math.isnan(row[k]):
                    group = "losses" if k.endswith(("loss", "norm")) else "charts"
                    writer.add_scalar(f"{group}/{k}", row[k], global_step)
            sums, counts, train_scores = {}, {}, []
            bar.set_postfix(sps=f"{sps:.0f}", score=f"{avg_score:.3f}")

        if global_step >= counters["next_eval"]:
            counters["next_eval"] = next_multiple(global_step, eval_every)
            avg_score, last_eval_step = run_evaluation(global_step), global_step
            bar.set_postfix(score=f"{avg_score:.3f}")
        if global_step >= counters["next_save"] and global_step < args.total_timesteps:
            counters["next_save"] = next_multiple(global_step, save_every)
            counters.update(global_step=global_step, elapsed=elapsed0 + time.time() - start_time)
            save_checkpoint(run_dir / "checkpoints", checkpoint_state(config, agent, buffer, counters, probe))
    bar.close()

    if last_eval_step != global_step:
        avg_score = run_evaluation(global_step)
    counters.update(global_step=global_step, elapsed=elapsed0 + time.time() - start_time)
    save_checkpoint(run_dir / "checkpoints", checkpoint_state(config, agent, buffer, counters, probe))
    if args.save_features:
        if features is None:
            print("--save-features: no probe set yet (the run ended in the seeding phase); nothing written")
        else:
            np.savez(run_dir / "features.npz", **{k: v.float().cpu().numpy() for k, v in features.items()},
                     task_ids=probe["task"].cpu().numpy().astype(np.int64), task_names=np.array(tasks, dtype=str))  # fmt: skip
    writer.close()
    train_env.close()
    eval_env.close()
    if args.track:
        wandb.finish()
    print(f"final: step={global_step} avg_score={avg_score:.3f}")


if __name__ == "__main__":
    main()
