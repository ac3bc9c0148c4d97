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

Model sizes (MODEL_SIZES): the actor and every critic keep the depth of MR.Q's policy and Q networks (two hidden
layers); the one width per size is the multiple of 32 whose total (actor + critics) is closest to MR.Q's total
(Newt's size table) with the 512-d embedding: small 352 x 3 critics 1.53M (MR.Q 1.53M), base 640 x 5 5.32M
(5.23M), large 1280 x 5 15.56M (15.45M), xlarge 2560 x 7 67.80M (67.07M); both counts are printed.

Pixels (`--obs rgb`): as Newt's encoder input ([s, e, f], nicklashansen/newt `tdmpc2/common/world_model.py`), the
networks also take f, the frozen DINOv2 CLS features of the last `--frame-stack` 224 x 224 frames: the actor sees
[s, f, e] and every critic [s, f, e, a]; only the first layers grow (MR.Q's printed count adds f to its encoder).

UTD is counted over all envs, so a single task gets only 0.075 updates per env step (cartpole-balance: 0.38 after
20k steps); the learning check (tests/test_td3.py, slow) uses `--utd 0.5 --batch-size 128` (64 vs 77 samples).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import difflib
import importlib.util
import json
import math
import os
import platform
import random
import signal
import subprocess
import sys
import time
import typing
from dataclasses import asdict, dataclass
from datetime import timedelta
from importlib import metadata
from pathlib import Path
from typing import Annotated, Literal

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
    exp_name: str = Path(__file__).stem
    """name of the experiment (first part of the default run dir)"""
    suite: Literal[envs.SUITE_NAMES] = "dmcontrol"
    """MMBench suite, or mixture of suites (soup: the 200 training tasks), to train on"""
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
    lr: Annotated[float, tyro.conf.arg(aliases=("--learning-rate",))] = 3e-4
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
    keep_checkpoints: int = 0
    """checkpoints/step_N.pt files kept, the newest (0: all); latest.pt is always kept"""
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
    wandb_project_name: Annotated[str, tyro.conf.arg(aliases=("--wandb-project",))] = "mmbench"
    """Weights & Biases project"""
    wandb_entity: str | None = None
    """Weights & Biases entity (team); None: your default"""
    torch_deterministic: bool = True
    """torch.backends.cudnn.deterministic (CUDA convolutions, e.g. the vision encoder's patch embedding)"""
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
EVAL_SEED_OFFSET = 10_000  # evaluation at step N resets its envs with seed + 10,000 + N (as mrq_multitask.py)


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
    elif isinstance(module, CriticEnsemble):  # its biases start at zero
        for w in module.weights:
            nn.init.trunc_normal_(w, std=0.02)


def mlp(in_dim: int, hidden_dim: int, num_layers: int, out_dim: int) -> nn.Sequential:
    """Newt's mlp: `num_layers` x (Linear -> LayerNorm -> Mish), then a plain Linear. The actor is one."""
    layers, dims = [], [in_dim] + [hidden_dim] * num_layers
    for a, b in zip(dims[:-1], dims[1:], strict=True):
        layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.Mish()]
    layers.append(nn.Linear(hidden_dim, out_dim))
    return nn.Sequential(*layers)


class CriticEnsemble(nn.Module):
    """num_q Newt mlps on [s, e, a] with stacked weights (E, in, out): one batched matmul per layer. `members`
    evaluates only those (the target and the actor loss need two), as MR.Q's QEnsemble does. Output (E, B,
    NUM_BINS) logits, or (E, B, 1) for a scalar critic."""

    def __init__(self, in_dim: int, hidden_dim: int, num_layers: int, num_q: int, out_dim: int):
        super().__init__()
        self.num_q = num_q
        dims = [in_dim] + [hidden_dim] * num_layers + [out_dim]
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
    """Two distinct random ensemble members (Newt's Q reduction); None (= both) for a twin critic, as MR.Q. From
    the agent's own generator, seeded alike on every rank (no collective), drawn outside the compiled / captured
    step (a CUDA graph would need the generator registered), so every path and rank draws the same members."""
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
    """Actor, critics, their targets and optimizers; `tables`: the tasks' embeddings, action masks and discounts.
    update and act never sync with the host and change every piece of state in place (for --cudagraphs)."""

    NETWORKS = ("actor", "critic", "actor_target", "critic_target")

    def __init__(self, tables, args: Args, size: dict, device="cpu", dist=None, obs_dim=envs.MAX_OBS_DIM):
        super().__init__()
        self.args, self.num_updates, self.dist = args, 0, dist or Dist()
        self.member_gen = torch.Generator(device=device).manual_seed(args.seed)
        for name, table in zip(("task_emb", "action_mask", "discount"), tables, strict=True):
            self.register_buffer(name, torch.as_tensor(table, dtype=torch.float32))
        self.register_buffer("q_scale", torch.ones(()))
        self.register_buffer("bins", torch.linspace(VMIN, VMAX, NUM_BINS))
        in_dim, hidden, layers = obs_dim + self.task_emb.shape[1], size["hidden_dim"], size["num_layers"]
        self.actor = mlp(in_dim, hidden, layers, envs.MAX_ACTION_DIM)  # pi([s, e]) -> pre-tanh action
        out_dim = NUM_BINS if args.distributional else 1
        self.critic = CriticEnsemble(in_dim + envs.MAX_ACTION_DIM, hidden, layers, size["num_q"], out_dim)
        self.apply(init_weights)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.to(device)
        self.device_type = torch.device(device).type
        # capturable: the optimizers' step counts live on the device, so a CUDA graph advances them
        opt = dict(lr=args.lr, weight_decay=args.weight_decay, fused=True, capturable=args.cudagraphs)
        self.actor_opt = torch.optim.AdamW(self.actor.parameters(), **opt)
        self.critic_opt = torch.optim.AdamW(self.critic.parameters(), **opt)
        self.act_fn, self.update_fn = self._act, self._update
        if args.compile:  # static shapes: one graph per acting shape (train / eval envs)
            self.act_fn, self.update_fn = (torch.compile(f, dynamic=False) for f in (self._act, self._update))
        if args.cudagraphs:
            self.act_fn, self.update_fn = CudaGraphed(self.act_fn), CudaGraphed(self.update_fn)

    def forward_f32(self, net: nn.Module, *inputs) -> torch.Tensor:
        """net(*inputs) in float32, under --bf16's autocast (no weight cache: a CUDA graph can't hold it)."""
        with torch.autocast(self.device_type, torch.bfloat16, enabled=self.args.bf16, cache_enabled=False):
            return net(*inputs).float()

    def q_values(self, out: torch.Tensor) -> torch.Tensor:
        """Critic outputs (E, B, bins) -> scalar Q (E, B)."""
        return symexp(torch.softmax(out, -1) @ self.bins) if self.args.distributional else out[..., 0]

    def _act(self, obs: torch.Tensor, task: torch.Tensor, explore: bool) -> torch.Tensor:
        action = torch.tanh(self.forward_f32(self.actor, torch.cat([obs, self.task_emb[task]], -1)))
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
            mean_action = torch.tanh(self.forward_f32(self.actor_target, next_state))
            next_action = smoothed_action(mean_action, mask, a.target_policy_noise, a.noise_clip)
            next_in = torch.cat([next_state, next_action], -1)
            next_q = self.q_values(self.forward_f32(self.critic_target, next_in, members))
            target = nstep_target(batch["reward"], batch["terminated"], self.discount[task], next_q)
        out = self.forward_f32(self.critic, torch.cat([batch["obs"], emb, batch["action"] * mask], -1))
        if a.distributional:
            loss = -(two_hot(target) * F.log_softmax(out, -1)).sum(-1).mean()
        else:
            loss = (out[..., 0] - target).pow(2).mean()
        return loss, {"q_mean": self.q_values(out.detach()).mean(), "target_mean": target.mean()}

    def policy_q(self, batch: dict, members: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        """(the two members' mean Q of the policy's actions (B,), the pre-tanh actions, the action masks)."""
        mask = self.action_mask[batch["task"]]
        state = torch.cat([batch["obs"], self.task_emb[batch["task"]]], -1)
        pre = self.forward_f32(self.actor, state)
        out = self.forward_f32(self.critic, torch.cat([state, torch.tanh(pre) * mask], -1), members)
        return self.q_values(out).mean(0), pre, mask

    def actor_loss(self, q, pre, mask, q_scale, action_dims) -> torch.Tensor:
        """L_pi: -Q / S plus the pre-activation penalty over the real action dims of the (global) batch."""
        return -(q / q_scale).mean() + self.args.pre_activ_weight * (pre.pow(2) * mask).sum() / action_dims

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One critic step; every `policy_delay`-th call also one actor step and the target update. Under torchrun
        `batch` is this rank's share of the global batch, whose gradients and statistics the step uses, so every
        rank takes the single-process step. Under --cudagraphs the metrics are the graph's outputs: read (or
        copy) them before the next call."""
        actor_step = self.num_updates % self.args.policy_delay == 0
        critic_members = two_members(self.critic.num_q, self.member_gen)
        actor_members = two_members(self.critic.num_q, self.member_gen) if actor_step else None
        metrics = self.update_fn(batch, critic_members, actor_members, actor_step)
        self.num_updates += 1
        return metrics

    def _update(self, batch, critic_members, actor_members, actor_step: bool) -> dict[str, torch.Tensor]:
        """The step update() compiles / captures: the critic's, then (actor_step) the actor's and the targets'."""
        loss, metrics = self.critic_loss(batch, critic_members)
        metrics["critic_grad_norm"] = self.step(self.critic_opt, loss, self.args.value_grad_clip)
        metrics["value_loss"] = loss.detach()
        if not actor_step:
            return metrics
        q, pre, mask = self.policy_q(batch, actor_members)
        with torch.no_grad():
            # the statistics of the global batch, in one collective under torchrun: the P5 / P95 of Q over every
            # rank's share for the running scale (Newt's RunningScale, its own rate 0.01), and the number of real
            # action dims for the penalty
            world, shares = self.dist.world_size, torch.cat([q, mask.sum()[None]])
            shares = (all_ranks(shares, self.dist) if world > 1 else shares).view(world, -1)
            low, high = quantiles(shares[:, :-1].flatten(), (0.05, 0.95))
            q_scale = torch.lerp(self.q_scale, (high - low).clamp(min=1.0), 0.01)
            action_dims = shares[:, -1].sum() / world  # per rank: the ranks' mean loss is the global batch's
        loss = self.actor_loss(q, pre, mask, q_scale, action_dims)
        self.step(self.actor_opt, loss)
        self.q_scale.copy_(q_scale)
        metrics["policy_loss"] = loss.detach()
        soft_update(self.actor_target, self.actor, self.args.tau)
        soft_update(self.critic_target, self.critic, self.args.tau)
        return metrics

    def step(self, opt, loss: torch.Tensor, clip: float | None = None) -> torch.Tensor | None:
        """Backward, the ranks' mean gradient (the global batch's, before the clip), the clip's norm, the step."""
        params = opt.param_groups[0]["params"]
        opt.zero_grad(set_to_none=True)
        loss.backward(inputs=params)
        if self.dist.world_size > 1:
            all_reduce_mean(params, self.dist)
        norm = None if clip is None else nn.utils.clip_grad_norm_(params, clip)
        opt.step()
        return norm

    @torch.no_grad()
    def probe_metrics(self, obs: torch.Tensor, task: torch.Tensor) -> tuple[dict, dict]:
        """Representation metrics (METRIC_COLUMNS) and the features on the probe states."""
        inp = torch.cat([obs, self.task_emb[task]], -1)
        critic_in = torch.cat([inp, torch.tanh(self.actor(inp)) * self.action_mask[task]], -1)
        feats = {"input": inp, "critic_hidden": self.critic.hidden(critic_in)[0]}
        metrics = {}
        for name, f in feats.items():
            metrics[f"srank_{name}"], metrics[f"pca95_{name}"] = srank(f), pca_dim(f)
        for name, forward in (("actor", lambda: self.actor(inp)), ("critic", lambda: self.critic(critic_in))):
            for tau, frac in dormant_fractions(getattr(self, name), forward).items():
                metrics[f"dormant_tau{tau:g}_{name}"] = frac
        return metrics, feats

    def state(self) -> dict:
        """A checkpoint's agent: the networks, optimizers, running scale, update count and member generator."""
        state = {k: getattr(self, k).state_dict() for k in self.NETWORKS + ("actor_opt", "critic_opt")}
        rng = self.member_gen.get_state()
        return state | dict(q_scale=self.q_scale.clone(), num_updates=self.num_updates, member_rng=rng)

    def load(self, state: dict, networks_only: bool = False) -> None:
        """Restores state(); with `networks_only` (--finetune, --eval-only) only the four networks."""
        for k in self.NETWORKS:
            getattr(self, k).load_state_dict(state[k])
        if networks_only:
            return
        for opt, name in ((self.actor_opt, "actor_opt"), (self.critic_opt, "critic_opt")):
            opt.load_state_dict(state[name])
            for group in opt.param_groups:  # loading adopts the saved flag: this run's --cudagraphs decides
                group["capturable"] = self.args.cudagraphs
        self.q_scale.copy_(state["q_scale"])
        self.num_updates = state["num_updates"]
        self.member_gen.set_state(state["member_rng"])


# ----------------------------------------------------------------------------------------------------------
# Representation and training-dynamics metrics (mrq_multitask.py's), at every evaluation after seeding: srank /
# pca95 of `input` = [s, e] and of `critic_hidden` (member 0's last hidden layer on [s, e, pi(s, e)]), dormant
# fractions of the actor's and critic's hidden units; on `--probe-size` replay states per task, drawn once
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
    with torch.no_grad():
        forward()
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

    # the dtype of every per-record tensor: obs and action are (records, width), the others (records,)
    FIELDS = dict(obs=torch.float32, action=torch.float32, reward=torch.float32, terminated=torch.bool)
    FIELDS |= dict(valid=torch.bool, episode_starts=torch.int32)
    HOST = ("pos", "ep_len", "ep_first", "count")  # per-env counters, on the host

    def __init__(
        self, num_envs, capacity, horizon, env_tasks, obs_dim, action_dim, sampling, device, feature_dim=0
    ):
        self.num_envs, self.capacity, self.horizon, self.sampling = num_envs, capacity, horizon, sampling
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.device = torch.device(device)
        widths = dict(obs=(obs_dim + feature_dim,), action=(action_dim,))
        for name, dtype in self.FIELDS.items():
            shape = (num_envs * capacity, *widths.get(name, ()))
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
        widths = dict(obs=obs_dim + feature_dim, action=action_dim)
        return num_envs * capacity * sum(widths.get(k, 1) * d.itemsize for k, d in cls.FIELDS.items())

    def _t(self, x, dtype=torch.float32) -> torch.Tensor:
        x = x if isinstance(x, torch.Tensor) else np.asarray(x)
        return torch.as_tensor(x, dtype=dtype, device=self.device)

    def _stored(self, obs, rows: np.ndarray | None = None) -> torch.Tensor:
        """Network-width observations (an array or a tensor; `rows` of them) -> the stored columns."""
        obs = self._t(obs) if rows is None else self._t(obs)[self._t(rows, torch.long)]
        return torch.cat([obs[:, : self.obs_dim], obs[:, envs.MAX_OBS_DIM :]], 1)

    def _widen(self, obs: torch.Tensor) -> torch.Tensor:
        """Stored observations (..., obs_dim + feature_dim) -> the networks' (..., 128 + feature_dim)."""
        state = F.pad(obs[..., : self.obs_dim], (0, envs.MAX_OBS_DIM - self.obs_dim))
        return torch.cat([state, obs[..., self.obs_dim :]], -1)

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
        return state | {k: getattr(self, k).copy() for k in self.HOST}

    def load_state_dict(self, state: dict) -> None:
        """A resume's replay; the envs start new episodes, so the open ones end with the windows they have."""
        for k in self.FIELDS:
            self._rings(k)[:, : state[k].shape[1]] = state[k].to(self.device)
        for k in self.HOST:
            setattr(self, k, state[k].copy())
        self.marks_csum = None
        self.ep_len[:] = 0
        self.ep_first[:] = self.pos


# ----------------------------------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------------------------------


def run_episodes(agent: TD3Agent, env, episodes: int, seed: int, record: bool = False):
    """Deterministic episodes until every env has finished `episodes`: one row per task of the env (this rank's
    tasks), the means over its episodes (`success` NaN without one); and {task: MP4 bytes} with `record`."""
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
    args, c, step = run.args, run.counters, run.counters["global_step"]
    record = args.capture_video and c["evaluations"] % args.video_every == 0
    c["evaluations"] += 1
    seed = args.seed + EVAL_SEED_OFFSET + step
    parts = gather_to_main(run_episodes(run.agent, run.eval_env, args.eval_episodes, seed, record), run.dist)
    if run.probe is None and run.buffer is not None and step >= args.learning_starts:
        # the probe states, drawn once from each rank's own tasks' replay; rank 0 keeps every rank's, by task id
        # as a single process draws them (the other ranks keep theirs, only to know that it is drawn)
        run.probe = run.buffer.probe(args.probe_size, args.seed + run.dist.rank)
        probes = gather_to_main({k: v.cpu() for k, v in run.probe.items()}, run.dist)
        if run.dist.is_main:
            whole = {k: torch.cat([part[k] for part in probes]) for k in run.probe}
            order = torch.argsort(whole["task"], stable=True)
            run.probe = {k: v[order].to(run.device) for k, v in whole.items()}
    run.last_eval_step = step
    if not run.dist.is_main:
        return
    logs = run.logs
    rows = sorted((r for part, _ in parts for r in part), key=lambda r: run.tasks.index(r["task"]))
    logs.videos(step, {task: mp4 for _, part in parts for task, mp4 in part.items()})  # every rank's tasks
    wall = round(time.time() - run.start_time, 2)
    for row in rows:
        logs.write("eval", dict(step=step, wallclock_s=wall, **row))
        logs.writer.add_scalar(f"eval/score/{row['task']}", row["score"], step)
        logs.writer.add_scalar(f"eval/return/{row['task']}", row["episode_return"], step)
    for suite in sorted({r["suite"] for r in rows}):
        suite_score = np.mean([r["score"] for r in rows if r["suite"] == suite])
        logs.writer.add_scalar(f"eval/suite_score/{suite}", suite_score, step)
    run.avg_score = float(np.mean([r["score"] for r in rows]))
    logs.writer.add_scalar("eval/avg_score", run.avg_score, step)
    if run.bar is not None:
        run.bar.set_postfix(score=f"{run.avg_score:.3f}")
    if run.probe is not None:
        metrics, run.features = run.agent.probe_metrics(run.probe["obs"], run.probe["task"])
        logs.write("repr", dict(step=step, wallclock_s=wall, **metrics))
        for k, v in metrics.items():
            logs.writer.add_scalar(f"repr/{k}", v, step)


# ----------------------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------------------

# the first eight as in mrq_multitask.py's train.csv; repr.csv: a row of representation metrics per evaluation
LOG_COLUMNS = ["step", "wallclock_s", "sps", "avg_score", "updates", "value_loss", "policy_loss", "q_mean"]
LOG_COLUMNS += ["policy_scale", "target_mean", "critic_grad_norm"]
REPR_COLUMNS = ["step", "wallclock_s", *METRIC_COLUMNS]
EVAL_COLUMNS = ["step", "wallclock_s", "task", "suite", "episode_return", "score", "success"]


@dataclass
class Run:
    """Everything the training loop touches: `setup` builds it, `teardown` closes it."""

    args: Args  # the derived defaults resolved: learning starts, eval / save intervals, buffer size
    dist: Dist
    tasks: list[str]
    device: torch.device
    sizes: dict  # config.json's and every checkpoint's: tasks, world size, widths, parameters, replay
    resuming: bool  # --checkpoint without --finetune / --eval-only
    agent: TD3Agent = None
    train_env: typing.Any = None  # None under --eval-only, as the buffer
    eval_env: typing.Any = None
    buffer: ReplayBuffer | None = None
    counters: dict = None  # global_step, update_tokens (--utd's fractions), elapsed (seconds), evaluations
    probe: dict | None = None  # the fixed probe states {"obs", "task"}, drawn at the first eval after seeding
    features: dict | None = None  # their features at the latest evaluation (--save-features)
    run_dir: Path = None
    logs: Logs | None = None  # rank 0: the CSVs, TensorBoard, W&B, videos
    bar: typing.Any = None  # the progress bar (shown by rank 0)
    sums: dict = dataclasses.field(default_factory=dict)  # update metrics since the last train.csv row
    train_scores: list = dataclasses.field(default_factory=list)  # episode scores since the last row
    avg_score: float = float("nan")  # of the latest evaluation (rank 0)
    last_eval_step: int | None = None
    start_time: float = 0.0  # when step 0 would have been
    last_log: tuple = (0.0, 0)  # time and step of the last train.csv row
    stop_signal: int = 0  # SIGTERM / SIGUSR1 received: save and exit at the end of this step


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    run = setup(args)
    if args.eval_only:
        evaluate(run)
        return teardown(run)
    agent, buffer, env, c = run.agent, run.buffer, run.train_env, run.counters
    num_envs = run.sizes["num_envs"]  # over all ranks: every count is of a single process's env steps
    if c["global_step"] == 0 and args.eval_every > 0:  # --eval-every 0: only at the end, as mrq_multitask.py
        evaluate(run)
    env_tasks, action_masks = torch.as_tensor(env.task_ids, device=run.device), env.action_masks[env.task_ids]
    to_device = HostToDevice(run.device)  # each step's observations go to the device once: acting, replay
    seeds = env_seeds(args.seed + c["global_step"], env.task_ids, args.envs_per_task)
    obs = to_device(env.reset(seed=seeds)[0])
    while c["global_step"] < args.total_timesteps:
        if c["global_step"] < args.learning_starts:
            action = np.random.uniform(-1.0, 1.0, (env.num_envs, envs.MAX_ACTION_DIM)).astype(np.float32)
        else:
            action = agent.act(obs, env_tasks, explore=True).cpu().numpy()
        next_obs, reward, terminated, truncated, infos = env.step(action)
        if "final_info" in infos:
            info = infos["final_info"]
            run.train_scores += [float(info["score"][j]) for j in np.flatnonzero(info["_score"])]
        buffer.add(obs, action * action_masks, reward, terminated, truncated, infos.get("final_obs"))
        obs = to_device(next_obs)
        c["global_step"] += num_envs
        run.bar.update(num_envs)
        if c["global_step"] >= args.learning_starts:  # --utd updates per env step, the fractions carried on
            c["update_tokens"] += num_envs * args.utd
        while c["update_tokens"] >= 1.0:
            c["update_tokens"] -= 1.0
            metrics = agent.update(buffer.sample(args.batch_size // run.dist.world_size))  # this rank's share
            for k, v in metrics.items():  # on the device; a copy first: --cudagraphs rewrites its outputs
                run.sums[k] = (run.sums[k][0] + v, run.sums[k][1] + 1) if k in run.sums else (v.clone(), 1)
        if due(run, args.log_every):
            log_train(run)
        if due(run, args.eval_every):
            evaluate(run)
        if c["global_step"] < args.total_timesteps and due(run, args.save_every):
            save(run)
        if signum := preempted(run):
            save(run)
            return teardown(run, signum)
    if run.last_eval_step != c["global_step"]:
        evaluate(run)
    save(run)
    teardown(run)


def due(run: Run, every: int) -> bool:
    """Whether this env step crossed a multiple of `every` (an --x-every interval; 0 = never)."""
    step = run.counters["global_step"]
    return every > 0 and step // every > (step - run.sizes["num_envs"]) // every


def log_train(run: Run) -> None:
    """A train.csv row: the means of the update metrics since the last row (over the ranks, in one collective)."""
    (last_time, last_step), step, now = run.last_log, run.counters["global_step"], time.time()
    sps, run.last_log = (step - last_step) / max(now - last_time, 1e-9), (now, step)
    values = {}
    if run.sums:
        means = torch.stack([total / n for total, n in run.sums.values()])
        if run.dist.world_size > 1:
            tdist.all_reduce(means)
            means /= run.dist.world_size
        values = dict(zip(run.sums, means.tolist(), strict=True))
    train_scores, run.sums, run.train_scores = run.train_scores, {}, []
    if not run.dist.is_main:
        return
    score = float(np.mean(train_scores)) if train_scores else float("nan")
    row = dict(step=step, wallclock_s=round(now - run.start_time, 2), sps=round(sps, 1), avg_score=score)
    row |= dict(updates=run.agent.num_updates, policy_scale=run.agent.q_scale.item())
    row |= {k: values.get(k, float("nan")) for k in LOG_COLUMNS if k not in row}
    run.logs.write("train", row)
    for k in LOG_COLUMNS[2:]:
        if not math.isnan(row[k]):
            group = "losses" if k.endswith(("loss", "norm")) else "charts"
            run.logs.writer.add_scalar(f"{group}/{k}", row[k], step)
    run.bar.set_postfix(sps=f"{sps:.0f}", score=f"{run.avg_score:.3f}")


# ==============================================================================================================
# Running it: checkpoints, torchrun, CUDA graphs, validation (a reader may skip this part)
# ==============================================================================================================


def setup(args: Args) -> Run:
    """Checks every input and builds the run on each rank before it joins torchrun's process group (a bad input
    stops every rank alike, one line, exit 2: no rank waits for one that failed), then opens the outputs."""
    dist = Dist.from_env()
    try:  # the input checks, envs.NotAvailableError (weights, vectors, a renderer missing), a bad checkpoint
        run = build(args, dist)
    except ValueError as e:
        fail(str(e))
    if dist.world_size > 1:  # NCCL on CUDA (and gloo for the object collectives), gloo on CPU
        timeout, cuda = timedelta(seconds=args.dist_timeout), run.device.type == "cuda"
        tdist.init_process_group(backend="nccl" if cuda else "gloo", timeout=timeout)
        dist.group = tdist.new_group(backend="gloo", timeout=timeout) if cuda else tdist.group.WORLD
    # the run dir (rank 0's name on every rank), the clocks, the progress bar; rank 0's outputs
    label = (run.tasks[0] if len(run.tasks) == 1 else f"{len(run.tasks)}tasks") if args.tasks else args.suite
    name = [f"{args.exp_name}__{label}__{args.seed}__{int(time.time())}"]
    if dist.world_size > 1:  # one run dir for all ranks: rank 0's clock names it
        tdist.broadcast_object_list(name, src=0, group=dist.group)
    default = Path(args.checkpoint).resolve().parent.parent if run.resuming else Path("runs") / name[0]
    run.run_dir = Path(args.run_dir) if args.run_dir else default
    run.start_time = time.time() - run.counters["elapsed"]  # a resume's clock goes on
    run.last_log = time.time(), run.counters["global_step"]
    if not args.eval_only:  # a log file (stderr no terminal) gets a frame every 30 s, not tqdm's 10 a second
        initial = min(run.counters["global_step"], args.total_timesteps)
        every = 0.1 if sys.stderr.isatty() else 30
        bar = dict(unit="step", dynamic_ncols=True, disable=not dist.is_main, mininterval=every)
        run.bar = tqdm(total=args.total_timesteps, initial=initial, **bar)
    # a scheduler's notice (SIGTERM, SIGUSR1): the loop saves and exits at its step's end
    for sig in (signal.SIGTERM, signal.SIGUSR1):
        signal.signal(sig, lambda signum, _frame: setattr(run, "stop_signal", signum))
    if dist.is_main:
        run.logs = Logs(run)
    return run


class Logs:
    """Rank 0's outputs: config.json, the CSVs (each row flushed: a killed run keeps it), TensorBoard, W&B and
    the videos. A resume first drops the rows logged past its checkpoint and goes on in its W&B run."""

    def __init__(self, run: Run):
        args, step, folder = run.args, run.counters["global_step"], run.run_dir
        dists = {d.metadata["Name"].lower().replace("_", "-"): d.version for d in metadata.distributions()}
        names = ("torch", "numpy", "gymnasium", "mujoco", "dm-control", "metaworld", "tyro")
        versions = {"python": platform.python_version()} | {name: dists.get(name) for name in names}
        git = ["git", "-C", str(Path(__file__).parent), "rev-parse", "HEAD"]
        try:  # the code's commit, where it is a git checkout and git is installed
            commit = subprocess.run(git, capture_output=True, text=True).stdout.strip() or None
        except OSError:
            commit = None
        config = dict(args=asdict(args), **run.sizes, versions=versions, git_commit=commit)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "config.json").write_text(json.dumps(config, indent=2, default=str))
        self.files, self.csv, self.video_dir, self.wandb = {}, {}, folder / "videos", None
        columns = dict(eval=EVAL_COLUMNS, train=LOG_COLUMNS, repr=REPR_COLUMNS)
        for name in ("eval",) if args.eval_only else columns:
            path = folder / f"{name}.csv"
            with open(path, "a+", newline="") as f:  # csv's own line ends, kept
                f.seek(0)
                lines = f.readlines()
            if run.resuming and lines:  # the rows logged past the checkpoint go (written aside, renamed)
                cells = [r.partition(",")[0] for r in lines[1:]]  # the step column
                kept = [r for r, s in zip(lines[1:], cells, strict=True) if s.isdigit() and int(s) <= step]
                with open(path.with_suffix(".tmp"), "w", newline="") as f:
                    f.writelines([lines[0], *kept])
                os.replace(path.with_suffix(".tmp"), path)
            self.files[name] = open(path, "a", newline="")
            self.csv[name] = csv.DictWriter(self.files[name], fieldnames=columns[name])
            if not lines:
                self.csv[name].writeheader()
        if args.track:  # a resume goes on in the checkpoint's W&B run
            import wandb

            self.wandb, run_id = wandb, run.counters.get("wandb_id") or wandb.util.generate_id()
            run.counters["wandb_id"] = run_id
            where = dict(name=folder.name, dir=str(folder), id=run_id, resume="allow", sync_tensorboard=True)
            wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, config=config, **where)
        from torch.utils.tensorboard import SummaryWriter  # slow import, after the input checks

        # a resume: TensorBoard hides a killed run's events past the checkpoint
        self.writer = SummaryWriter(str(folder), purge_step=step + 1 if run.resuming else None)
        try:  # SummaryWriter.add_video imports moviepy.editor: only moviepy 1.x has it (torch prints, skips)
            self.tensorboard_video = importlib.util.find_spec("moviepy.editor") is not None
        except ImportError:  # no moviepy at all
            self.tensorboard_video = False
        if args.capture_video and not self.tensorboard_video:
            needs = "TensorBoard's add_video needs moviepy 1.x (==1.0.3)"
            print(f"--capture-video: MP4s under videos/ only; {needs}")

    def write(self, name: str, row: dict) -> None:
        cells = {k: "" if isinstance(v, float) and math.isnan(v) else v for k, v in row.items()}
        self.csv[name].writerow(cells)
        self.files[name].flush()

    def videos(self, step: int, clips: dict[str, bytes]) -> None:
        """Writes the MP4s, logs them to TensorBoard (read back) and with --track to W&B."""
        for name, path in envs.write_videos(self.video_dir, step, clips).items():
            if self.tensorboard_video:
                import imageio

                frames = np.stack(imageio.mimread(str(path), format="FFMPEG", memtest=False))
                clip = frames.transpose(0, 3, 1, 2)[None]  # (N, T, C, H, W)
                self.writer.add_video(f"videos/{name}", clip, step, fps=envs.VIDEO_FPS)
            if self.wandb:
                video = self.wandb.Video(str(path), format="mp4")
                self.wandb.log({f"videos/{name}": video, "global_step": step})

    def close(self) -> None:
        self.writer.close()
        if self.wandb:
            self.wandb.finish()


def build(args: Args, dist: Dist) -> Run:
    """Checks every input and resolves the derived defaults into `args` before any env is built (the tasks,
    device, checkpoint, vision encoder, task embeddings, replay size); then builds the envs, the agent, its
    replay and what the checkpoint restores, seeded as a single process is."""
    tasks, device = validate(args, dist.world_size), torch.device("cpu")
    if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()):
        device = torch.device("cuda" if dist.world_size == 1 else f"cuda:{dist.local_rank}")
        if dist.world_size > 1:
            torch.cuda.set_device(device)
    ckpt = load_checkpoint(args.checkpoint) if args.checkpoint else None
    resuming = ckpt is not None and not (args.finetune or args.eval_only)
    if resuming and args.buffer_size is None:
        args.buffer_size = ckpt["args"]["buffer_size"]  # a resume keeps its replay's size
    num_envs, longest = len(tasks) * args.envs_per_task, max(envs.TASKS[t].episode_length for t in tasks)
    if args.learning_starts is None:  # ScaleMRL: 5 rounds of the longest episode
        args.learning_starts = 5 * num_envs * longest
    args.learning_starts = max(args.learning_starts, num_envs * (args.q_horizon + 2))  # rings hold a window
    if args.eval_every is None:
        args.eval_every = 10_000 * num_envs
    if args.save_every is None:
        args.save_every = 5 * (args.eval_every or 10_000 * num_envs)
    # missing weights (envs.NotAvailableError) or --vision-bf16 off CUDA (ValueError): one line
    dtype = torch.bfloat16 if args.vision_bf16 else None
    vision = envs.VisionEncoder(args.vision_model, device=device, dtype=dtype) if args.obs == "rgb" else None
    embeddings = envs.task_embeddings(tasks, args.embedding)  # once (CLIP runs a model)
    feature_dim = vision.feature_dim * args.frame_stack if vision else 0
    sizes = dict(tasks=tasks, world_size=dist.world_size, num_envs=num_envs, device=str(device))
    sizes |= dict(task_dim=embeddings.shape[1], feature_dim=feature_dim)
    run = Run(args, dist, tasks, device, sizes, resuming)
    if not args.eval_only:
        sizes |= size_replay(run)
    if ckpt is not None:
        ckpt = check_checkpoint(ckpt, run)
    if args.track and dist.is_main and importlib.util.find_spec("wandb") is None:
        raise ValueError("--track needs Weights & Biases: pip install wandb")
    for seed in (random.seed, np.random.seed, torch.manual_seed):  # the inputs are good: now the building
        seed(args.seed)
    # the envs' own embeddings are never read (onehot costs nothing); each rank builds its own tasks' envs
    shard = dict(encoder="onehot", rank=dist.rank, world_size=dist.world_size)
    shard |= dict(obs=args.obs, vision=vision, frame_stack=args.frame_stack)
    if not args.eval_only:
        run.train_env = envs.make_multitask_env(tasks, args.seed, args.envs_per_task, **shard)
    run.eval_env = envs.make_multitask_env(tasks, args.seed + EVAL_SEED_OFFSET, **shard)
    if args.obs == "rgb" or args.capture_video:  # a domain without a renderer fails here, in one line
        run.eval_env.reset(seed=args.seed)
        run.eval_env.render_rgb(envs.RENDER_SIZE)
    torch.set_float32_matmul_precision(args.matmul_precision)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    tables = embeddings, run.eval_env.action_masks, run.eval_env.discounts
    obs_width = envs.MAX_OBS_DIM + feature_dim
    run.agent = agent = TD3Agent(tables, args, MODEL_SIZES[args.model_size], device, dist, obs_width)
    for seed in (random.seed, np.random.seed, torch.manual_seed) if dist.rank else ():
        seed(args.seed + dist.rank)  # the same networks on every rank; then each rank a stream of its own
    if not args.eval_only:
        env, widths = run.train_env, (sizes["obs_dim"], sizes["action_dim"])
        shape = env.num_envs, sizes["replay_records"], args.q_horizon, env.task_ids, *widths, args.sampling
        run.buffer = ReplayBuffer(*shape, device, feature_dim)
    run.counters = dict(global_step=0, update_tokens=0.0, elapsed=0.0, evaluations=0)
    if run.resuming:
        resume(run, ckpt)
    elif ckpt is not None:  # task embeddings are inputs: new tasks need no new weights
        agent.load(ckpt["agent"], networks_only=True)
        run.counters["global_step"] = ckpt["counters"]["global_step"] if args.eval_only else 0
    actor, critic = (sum(p.numel() for p in m.parameters()) for m in (agent.actor, agent.critic))
    sizes |= dict(td3_params=actor + critic, vision_params=vision and vision.num_parameters)
    sizes["mrq_params"] = mrq_param_count(args.model_size, sizes["task_dim"], feature_dim)
    inputs = f"{args.model_size}, {args.embedding} task embedding {sizes['task_dim']}-d"
    counts = f"td3 {actor + critic:,} (actor {actor:,} + {agent.critic.num_q} critics {critic:,})"
    if dist.is_main:  # the first line: parameters; the second: the vision encoder
        print(f"params ({inputs}, features {feature_dim}): {counts} | mrq {sizes['mrq_params']:,}")
    if dist.is_main and vision is not None:
        features = f"{vision.feature_dim}-d features x {args.frame_stack} frames"
        features += ", bf16 autocast" if vision.autocast else ""
        print(f"vision encoder: {vision.name} ({vision.num_parameters:,} params, {features})")
    return run


def size_replay(run: Run) -> dict:
    """--buffer-size (env steps over all envs; default min(total timesteps, 10M) as ScaleMRL) as each env's ring,
    printed; refused if the device cannot hold it."""
    args, dist, tasks, num_envs = run.args, run.dist, run.tasks, run.sizes["num_envs"]
    lengths = [envs.TASKS[t].episode_length for t in tasks]
    one_episode_each = num_envs * max(lengths)  # a ring never overwrites the episode it is collecting
    if args.buffer_size is None:
        args.buffer_size = max(min(args.total_timesteps, 10_000_000), one_episode_each)
    if args.buffer_size < one_episode_each:
        raise ValueError(f"--buffer-size must hold one longest episode per env: >= {one_episode_each:,}")
    per_env = -(-args.buffer_size // num_envs)
    records = per_env + -(-per_env // min(lengths)) + 1  # its steps and the final records of their episodes
    if num_envs * records >= 2**31:  # int32 cumulative sums index the records
        raise ValueError(f"--buffer-size must be below {2**31 - 2 * num_envs:,} steps")
    # each rank's buffer holds its own envs' rings, of the single-process size
    local_envs = len(envs.shard_tasks(len(tasks), dist.rank, dist.world_size)) * args.envs_per_task
    obs_dim, action_dim = (max(getattr(envs.TASKS[t], k) for t in tasks) for k in ("obs_dim", "action_dim"))
    nbytes = ReplayBuffer.nbytes(local_envs, records, obs_dim, action_dim, run.sizes["feature_dim"])
    steps = args.buffer_size * local_envs // num_envs
    what = f"replay {'buffer' if dist.world_size == 1 else 'per rank'}: {steps:,} steps"
    layout = f"{local_envs} envs x {records:,} records x {nbytes // (local_envs * records)} bytes"
    if dist.is_main:
        print(f"{what} = {layout} ({nbytes / 2**30:.2f} GiB) on {run.device}")
    free = torch.cuda.mem_get_info(run.device)[0] if run.device.type == "cuda" else None
    if run.device.type == "cpu" and os.path.exists("/proc/meminfo"):  # what the OS can still give
        with open("/proc/meminfo") as f:
            free = next((int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:")), None)
    if free is not None and nbytes + 4 * local_envs * records > 0.9 * free:  # + the draws' int32 cumsum
        raise ValueError(f"the replay buffer does not fit in 90% of {free:,} free bytes: lower --buffer-size")
    return dict(obs_dim=obs_dim, action_dim=action_dim, replay_records=records, replay_bytes=nbytes)


def teardown(run: Run, signum: int = 0) -> None:
    """Closes the envs and logs; rank 0 writes features.npz (--save-features) and prints the final line. Preempted
    (`signum`: SIGTERM or SIGUSR1, the checkpoint written): a line naming it instead, then exit 128 + signum."""
    args, dist = run.args, run.dist
    for item in (run.train_env, run.eval_env, run.bar):
        if item is not None:
            item.close()
    if dist.is_main and args.save_features and not args.eval_only and not signum:
        if run.features is None:
            print("--save-features: no probe set yet (the run ended in the seeding phase); nothing written")
        else:
            arrays = {k: v.float().cpu().numpy() for k, v in run.features.items()}
            task_ids, names = run.probe["task"].cpu().numpy().astype(np.int64), np.array(run.tasks, dtype=str)
            np.savez(run.run_dir / "features.npz", **arrays, task_ids=task_ids, task_names=names)
    if dist.is_main:
        run.logs.close()
        step, latest = run.counters["global_step"], run.run_dir / "checkpoints" / "latest.pt"
        name = signal.Signals(signum).name if signum else ""
        stopped = f"{name}: saved {latest} at step {step}; resume: --checkpoint {latest}"
        print(stopped if signum else f"final: step={step} avg_score={run.avg_score:.3f}")
    if dist.world_size > 1:
        tdist.destroy_process_group()
    if signum:
        sys.exit(128 + signum)


# --- checkpoints ------------------------------------------------------------------------------------------

# 2: {format, args, sizes, agent, counters, rng, probe} (+ buffer in latest files), since issue 26's second pass
CHECKPOINT_FORMAT = 2
# what must match to load the networks (their input widths); RESUME_KEYS also to resume (the replay's shapes)
NETWORK_KEYS = ("model_size", "distributional", "embedding", "task_dim", "obs", "frame_stack", "feature_dim")
RESUME_KEYS = ("tasks", "world_size", "q_horizon", "envs_per_task", "buffer_size")
FLAGS = dict(task_dim="--embedding", feature_dim="--vision-model", world_size="torchrun --nproc-per-node")


def save(run: Run) -> None:
    """Rank 0 writes step_N.pt (no replay) and latest.pt (with its replay); rank r > 0 writes latest.rank{r}.pt
    beside it, with its own replay and RNG states and the same agent state (nothing is gathered)."""
    run.counters["elapsed"] = time.time() - run.start_time
    rng = dict(python=random.getstate(), numpy=np.random.get_state(), torch=torch.get_rng_state())
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()
    probe = None if run.probe is None else {k: v.cpu() for k, v in run.probe.items()}
    state = dict(format=CHECKPOINT_FORMAT, args=asdict(run.args), sizes=run.sizes, agent=run.agent.state())
    state |= dict(counters=dict(run.counters), rng=rng, probe=probe)
    files = {f"step_{run.counters['global_step']}.pt": state} if run.dist.is_main else {}
    latest = "latest.pt" if run.dist.is_main else f"latest.rank{run.dist.rank}.pt"
    files[latest] = state | {"buffer": run.buffer.state_dict()}
    folder = run.run_dir / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    for name, obj in files.items():  # written aside, then renamed: a killed run keeps the previous file whole
        torch.save(obj, folder / f".{name}.tmp")
        os.replace(folder / f".{name}.tmp", folder / name)
    if run.dist.is_main and run.args.keep_checkpoints:  # the newest N step_N.pt files
        steps = sorted(folder.glob("step_*.pt"), key=lambda f: int(f.stem[5:]))
        for old in steps[: -run.args.keep_checkpoints]:
            old.unlink()


def preempted(run: Run) -> int:
    """The signal a rank got (0: none); under torchrun asked of every rank each step, so that all stop at one step."""
    if run.dist.world_size == 1:
        return run.stop_signal
    flag = torch.tensor([run.stop_signal], device=run.device)
    tdist.all_reduce(flag, op=tdist.ReduceOp.MAX)
    return int(flag.item())


def load_checkpoint(path: str | Path) -> dict:
    """The checkpoint's contents; a missing, unreadable or older file is a ValueError."""
    if not Path(path).is_file():
        raise ValueError(f"checkpoint '{path}' does not exist")
    try:  # memory-mapped: evaluating or finetuning never reads latest.pt's replay buffer
        state = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    except Exception as e:  # a truncated or foreign file
        raise ValueError(f"cannot read '{path}' as a checkpoint: {type(e).__name__}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint '{path}' was written by an older td3_multitask.py; start a new run")
    return state


def check_checkpoint(state: dict, run: Run) -> dict:
    """The checkpoint must fit this run's networks (and its tasks, processes, envs and replay, to resume). Returns
    what this rank starts from: on rank r > 0 of a resume, the latest.rank{r}.pt beside it, of the same step."""
    theirs, mine, path = state["args"] | state["sizes"], asdict(run.args) | run.sizes, run.args.checkpoint
    for key in NETWORK_KEYS + (RESUME_KEYS if run.resuming else ()):
        if theirs[key] != mine[key]:
            flag = FLAGS.get(key, f"--{key.replace('_', '-')}")
            other = ", or --finetune / --eval-only" if key in RESUME_KEYS else ""
            made = f"checkpoint '{path}' was made with {key}={theirs[key]}, this run has {mine[key]}"
            raise ValueError(f"{made}: use the same {flag}{other}")
    if run.resuming and run.dist.rank:
        own_path = Path(path).with_name(f"{Path(path).stem}.rank{run.dist.rank}.pt")
        own = load_checkpoint(own_path)
        own_step, step = own["counters"]["global_step"], state["counters"]["global_step"]
        if own_step != step:  # an interrupted save
            raise ValueError(f"'{own_path}' is of step {own_step}, '{path}' of step {step}")
        state = own
    if run.resuming and "buffer" not in state:
        raise ValueError(f"checkpoint '{path}' holds no replay (only latest.pt does): resume from latest.pt")
    return state


def resume(run: Run, state: dict) -> None:
    """Restores what save wrote (latest.pt or latest.rank{r}.pt); only the envs start new episodes."""
    run.agent.load(state["agent"])
    run.buffer.load_state_dict(state["buffer"])
    random.setstate(state["rng"]["python"])
    np.random.set_state(state["rng"]["numpy"])
    torch.set_rng_state(state["rng"]["torch"])
    if "cuda" in state["rng"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["rng"]["cuda"])
    run.counters = dict(state["counters"])
    run.probe = None if state["probe"] is None else {k: v.to(run.device) for k, v in state["probe"].items()}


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


@torch.compiler.disable  # dynamo breaks the compiled update around the collective
def all_reduce_mean(params: list[torch.Tensor], dist: Dist) -> None:
    """The ranks' mean gradient in place, in one flat all-reduce (every parameter enters its loss: no None)."""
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


def gather_to_main(obj, dist: Dist) -> list | None:
    """Every rank's `obj` in a list on rank 0 (None elsewhere; [obj] in a single process)."""
    if dist.world_size == 1:
        return [obj]
    out = [None] * dist.world_size if dist.is_main else None
    tdist.gather_object(obj, out, dst=0, group=dist.group)
    return out


def env_seeds(seed: int, task_ids: np.ndarray, envs_per_task: int) -> list[int]:
    """reset() seeds of a vector env that may hold only this rank's share of the envs: each env gets the seed
    it has in the single-process env (gymnasium's reset(seed=s) seeds sub-env j with s + j)."""
    index = np.asarray(task_ids) * envs_per_task + np.arange(len(task_ids)) % envs_per_task
    return (seed + index).tolist()


# --- one GPU: CUDA graphs and the upload of observations ----------------------------------------------------


class CudaGraphed:
    """`fn(*args)` as one CUDA graph per key (the non-tensor arguments, the tensors' shapes and dtypes; a dict
    argument gives its values): `warmup` eager calls on a side stream (lazy optimizer state, cuBLAS workspaces,
    compilation), then a capture on static copies of the tensors, then replays on them. The outputs are the
    graph's own, rewritten by the next replay; fn updates its state in place and never syncs with the host. Each
    graph has a memory pool of its own: graphs that share one could hand one graph's buffers (a gradient another
    capture dropped) to another's outputs; private pools cost memory, not correctness."""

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
    zero = "total_timesteps learning_starts utd eval_every save_every seed keep_checkpoints"
    one = "batch_size buffer_size q_horizon eval_episodes log_every policy_delay probe_size envs_per_task"
    minimums = dict.fromkeys(zero.split(), 0) | dict.fromkeys(f"{one} frame_stack video_every".split(), 1)
    for name, low in minimums.items():
        if getattr(args, name) is not None and getattr(args, name) < low:
            raise ValueError(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(args, name)}")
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
