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
| model    | size (S/B/L/XL table below); ScaleMRL runs end up at B        | base                       |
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

Model sizes (`--model-size`): enc_dim / mlp_dim / latent_dim / encoder layers / num_q =
small 128/256/384/2/3, base 256/512/512/2/5, large 1024/1024/512/3/5, xlarge 2048/2048/704/4/7.

Replay (as Newt's torchrl buffer): records of T + 1 per episode (the reset observation first), windows of H + 1
records never crossing episodes; `--sampling episodes` (default) draws a
stored episode uniformly and then a window inside it, so a task's share of a batch is proportional to 1 / its
episode length (on `--suite mujoco` reacher, 50 steps, gets 69%); `--sampling windows` is uniform over
windows. The buffer's size in bytes and its device are printed at start, and a run whose buffer does not fit
in the device's free memory stops before any env is built. Checkpoints: `latest.pt` holds everything a resume
needs (replay, RNG states, probe); `step_N.pt` only networks, optimizers, scale and counters (enough for
--finetune and --eval-only).

Deviations from Newt, all deliberate: the replay keeps whole episodes per env in one ring each (capacity /
num_envs transitions per env, plus the episode being written) instead of one shared ring, stores observations
at the mixture's largest native size and actions at its largest native action size (zero padding restored at
sampling) and keeps task ids and masks per env instead of per record; the episode being written is sampled
too, as one more episode once it holds a window (Newt adds an episode at its end; MR.Q and TD3 here count the
open one, and the three scripts share one rule); actions are stored masked (seeding actions included) so padded
dims never enter a network; `--embedding minilm|clip|onehot` condition on this
project's instructions (or a one-hot) for tasks MMBench has no vector for.

Pixels (`--obs rgb`, as Newt's `obs=rgb`; nicklashansen/newt `common/world_model.py` encode, `common/layers.py`
enc, `envs/wrappers/embedding.py`): every env renders a 224 x 224 frame of each new observation, the frozen
DINOv2 (`--vision-model`, default facebook/dinov2-base from the local Hugging Face cache, never downloaded; float32
on the training device as Newt's PretrainedEncoder) turns each frame into its 768-d CLS feature once per env step,
in one no-grad batch with the final frames of the episodes that just ended, and `--frame-stack` k stacks the last
k feature vectors per env (Newt stacks features, default 1). The networks see what Newt's see: the encoder's
input is the padded state beside the stacked features, [s (128), f (768 k), e] (Newt: [s, e, f]; the task block
last here as in every first layer, the same function up to a permutation of the weight's columns); dynamics,
reward, policy and Q see only latents and are unchanged, and MPPI plans from the encoded [s, f]. The replay
stores the features, never pixels: records of native state + 768 k floats (`--suite dmcontrol` at k = 1: 3,436
instead of 364 bytes per transition). `config.json` records the vision model's name, parameter count and feature
dimension; checkpoints record obs, frame_stack and the feature dimension and refuse a run that differs. Missing
weights stop the run before anything is built with one line saying how to place them (exit 2). `--obs state`
computes exactly what it did before the flag existed.

Videos (`--capture-video`, every `--video-every` k-th evaluation): the first evaluation episode of each task's
first env as runs/<run>/videos/<task>/step_N.mp4 at 15 fps (Newt's VideoRecorder rate), one 224 x 224 frame per
action (the observation acted on: the reset frame first, the final state not shown, so T frames for a T-step
episode); to TensorBoard (`videos/<task>`, a GIF through moviepy 1.x, which torch's add_video needs: without it
one line at start and MP4 files only) and to wandb (the MP4) when they are on. Under --obs rgb the frames are the
ones the encoder sees; state runs render the recorded envs on demand during that episode only, and pay nothing
otherwise.

Compute: MPPI plans every env at once as one (num_envs, num_samples, horizon, 16) batch, with no host syncs in
the planner or the update; the Q ensemble is one batched matmul per layer. Every first layer applies its
task-embedding block once per task (TaskLinear), not once per sampled row, and SimNorm and Mish use CPU-friendly
forms of the same functions (on a 2-core CPU together 1.6-1.9x faster planning, 1.4x faster updates). Planning
dominates on a CPU (one acting step at the defaults on 2 cores: ~0.1 s for one env with the small model, ~5.4 s
for the 21 dmcontrol envs with the base model); use a GPU for suite runs, or `--no-mpc` to act from the policy prior.

GPU fast path (every flag off by default; without them the script computes exactly what it did before them):
`--compile` torch.compiles the whole update, one function that runs the world-model loss, zero_grad, backward,
gradient clip, Adam step and target EMA, then the same for the policy prior and the running scale's in-place
update (dynamo graph-breaks around zero_grad and backward, and under torchrun around the gradient all-reduce), and
acting (MPPI or the policy prior), in torch.compile's default mode. `--cudagraphs` (CUDA and one process only:
refused on the CPU and under torchrun, in one line) replays the update and acting as CUDA graphs, with or without
--compile (CudaGraphed: 3 eager warm-up calls on a side stream, then one capture per explore / use_plan / input
shape; one memory pool per agent; capturable Adam): every state tensor (weights, targets, Adam moments and steps,
the running scale) is updated in place, the Q-ensemble members come from the default CUDA generator, and what the
loop keeps (the planner mean fed back each step, the metrics read at log steps) is copied out of the graphs'
buffers. `--bf16` runs the networks' forwards in update and acting under bf16 autocast, CPU or CUDA (weights,
gradients and optimizer state stay float32); `--matmul-precision high` allows TF32. Each vector step's states
reach the device in one transfer, shared by acting and the replay (on CUDA through a pinned host buffer: a
non-blocking copy whose event is waited for before the buffer is rewritten), and sampling stays on the device
without host syncs.

Several GPUs (torchrun, data parallel; without torchrun nothing changes):

    torchrun --nproc-per-node 4 newt_multitask.py --suite dmcontrol
    torchrun --nnodes 2 --nproc-per-node 8 --rdzv-backend c10d --rdzv-endpoint HOST:29500 newt_multitask.py --suite dmcontrol

One process per GPU (LOCAL_RANK; NCCL, or gloo with `--device cpu`). Of W ranks, rank r steps tasks r, r + W, ...
(every env reset with the seed it has in a single process) into its own replay, which holds the per-env share a
single process gives those envs, and plans with MPPI for its own envs only. The networks start from rank 0's
weights and every update is the single-process update of the global batch: `--batch-size` is the global batch,
each rank samples `--batch-size / W` windows from its own replay (so each rank's tasks get 1/W of every batch, as
in Newt's multi-GPU trainer: the deviation from a single process, whose sampling rule spans all tasks), gradients
are averaged in one flat all-reduce per optimizer step, the running scale's P5 and P95 are taken over the gathered
Q(z_0) of the whole batch, and the two random Q-ensemble members of the TD target and the policy loss come from a
generator seeded alike on every rank. `--utd`, `--learning-starts`, evaluation and checkpoint intervals and the
constrained-planning schedule count env steps over all ranks, as in one process. Rank 0 alone prints and writes
files: eval.csv gathers every rank's evaluation of its own tasks, train metrics are the mean over the ranks, the
probe is drawn by each rank for its tasks and gathered. step_N.pt holds rank 0's networks, optimizers, scale and
counters (the same on every rank) and `world_size`; latest.pt stores the replay and RNG states as lists indexed
by rank, so a resume needs the same world size (only rank 0 reads the file and scatters the rest), while
`--finetune` and `--eval-only` from either file also work in one process. At the end every rank's weights are
compared with rank 0's bit for bit (`weights identical on all W ranks`). Under --obs rgb each rank loads the
frozen encoder on its own GPU and renders and encodes frames for its own envs; with --capture-video each rank
records its own tasks and encodes their MP4s (a temporary file each, outside the run dir) and only the small MP4
files are gathered to rank 0, which writes them and logs them (the simpler of the correct choices: gathering raw
frames would move T x 150 KB per task).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import os
import random
import subprocess
import sys
import time
import typing
from collections import deque
from dataclasses import asdict, dataclass
from datetime import timedelta
from pathlib import Path
from typing import Literal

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
    suite: str = "dmcontrol"
    """MMBench suite to train on (dmcontrol, dmcontrol-ext, mujoco, metaworld, ...)"""
    tasks: list[str] | None = None
    """explicit task list; overrides --suite; one task = a single-task run"""
    obs: Literal["state", "rgb"] = "state"
    """what the networks observe: state (the padded state vector) or rgb (as Newt: the padded state followed by the
    frozen DINOv2's CLS features of a 224 x 224 render of every env, computed once per env step)"""
    vision_model: str = envs.VISION_MODEL
    """--obs rgb: the frozen image encoder, a model name in the local Hugging Face cache or a folder with config.json
    and the weights (never downloaded)"""
    frame_stack: int = 1
    """--obs rgb: feature vectors stacked per env, oldest first (Newt stacks DINOv2 features, not frames; 1 as Newt)"""
    capture_video: bool = False
    """record one evaluation episode per task as runs/<run>/videos/<task>/step_N.mp4 (and to TensorBoard / wandb)"""
    video_every: int = 1
    """with --capture-video: record at every k-th evaluation of this process (the first one always)"""
    embedding: Literal["mmbench", "minilm", "clip", "onehot"] = "mmbench"
    """task vector that conditions every network: mmbench (MMBench's own 512-d CLIP vectors, as Newt), minilm
    (384-d, of this project's instructions; for tasks MMBench has no vector for), clip (512-d, CLIP text tower on
    the instructions; needs the weights locally), onehot (the task's index in the registry)"""
    envs_per_task: int = 1
    """parallel environments per task (Newt: 1)"""
    model_size: Literal["small", "base", "large", "xlarge"] = "base"
    """network widths/depths (table in the module docstring)"""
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
    log_every: int = 5000
    """env steps between train.csv / TensorBoard training rows"""
    track: bool = False
    """log to Weights & Biases (needs `pip install wandb`)"""
    wandb_project: str = "scalable-mtrl"
    """Weights & Biases project"""
    compile: bool = False
    """torch.compile the whole update (forwards, losses, optimizer steps, target EMA, running scale; graph breaks at
    the backward passes) and acting"""
    cudagraphs: bool = False
    """replay the update and acting as CUDA graphs (CUDA, one process; with or without --compile)"""
    bf16: bool = False
    """bf16 autocast of the networks' forward passes in update and acting (weights, gradients, optimizer state
    stay float32)"""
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
    """replay sampling: episodes = one stored episode uniformly, then a window inside it (Newt's SliceSampler: a
    task's share of a batch is proportional to 1 / its episode length); windows = uniform over all windows"""
    lr: float = 3e-4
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


MODEL_SIZES = {
    "small": dict(enc_dim=128, mlp_dim=256, latent_dim=384, num_enc_layers=2, num_q=3),
    "base": dict(enc_dim=256, mlp_dim=512, latent_dim=512, num_enc_layers=2, num_q=5),
    "large": dict(enc_dim=1024, mlp_dim=1024, latent_dim=512, num_enc_layers=3, num_q=5),
    "xlarge": dict(enc_dim=2048, mlp_dim=2048, latent_dim=704, num_enc_layers=4, num_q=7),
}
LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0
EVAL_SEED_OFFSET = 10_000
# Settings a checkpoint must share with the run that loads it (networks and buffer layout depend on them).
CHECKPOINT_KEYS = (
    "model_size", "embedding", "embedding_dim", "horizon", "num_bins", "simnorm_dim", "obs", "frame_stack",
    "vision_feature_dim",
)  # fmt: skip
# What checkpoints written before --obs rgb existed held (state observations)
OBS_DEFAULTS = {"obs": "state", "frame_stack": 1, "vision_feature_dim": 0}
VIDEO_FPS = 15  # Newt's VideoRecorder
# First-layer input order [x, action, task embedding]; checkpoints of the earlier [x, e, a] order have no tag and
# would load without a shape error, so they are refused by it.
NET_LAYOUT = "task-embedding-last"


# ---------------------------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------------------------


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
    """x tanh(softplus(x)); without autograd as x n(n+2) / (n(n+2) + 2) with n = e^x (the same function).

    The rational form needs one exp instead of three transcendentals: ~3x faster on CPU, which matters in MPPI
    (planning is all no-grad forwards). Under autograd the fused kernel is kept, its backward being cheaper.
    """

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
    """Linear over [x, e_task] called as `layer((x, task_emb, task))`: W [x, e] + b = W_x x + (W_e e + b)[task].

    The task block is computed once per task and looked up instead of multiplied for every row: the embedding is
    half of every first layer's input, a third of the planner's matmul work. The weight is one (out, in + E) matrix.
    """

    def __init__(self, in_dim: int, task_dim: int, out_dim: int):
        super().__init__(in_dim + task_dim, out_dim)
        self.x_dim = in_dim

    def forward(self, inputs):
        x, task_emb, task = inputs
        w_x, w_e = self.weight.split([self.x_dim, task_emb.shape[-1]], dim=1)
        # an embedding lookup: its backward is a fast dense scatter (index_put's is serial on CPU)
        per_task = F.embedding(
            expand_task(task, x.shape[:-1]).reshape(-1), F.linear(task_emb, w_e, self.bias)
        )
        out = torch.addmm(per_task, x.reshape(-1, self.x_dim), w_x.T)
        return out.view(*x.shape[:-1], self.out_features)


def mlp(
    in_dim: int, hidden: list[int], out_dim: int, out_act: nn.Module | None = None, task_dim: int = 0
) -> nn.Sequential:
    """NormedLinear hidden layers; the output is NormedLinear with `out_act` if given, else a plain Linear.

    With `task_dim`, the first layer is a TaskLinear and the network is called as `net((x, task_emb, task))`.
    """
    dims = [in_dim, *hidden]
    layers = [NormedLinear(i, o) for i, o in zip(dims[:-1], dims[1:], strict=True)]
    if task_dim:
        layers[0][0] = TaskLinear(in_dim, task_dim, hidden[0])
    layers.append(
        NormedLinear(dims[-1], out_dim, out_act) if out_act is not None else nn.Linear(dims[-1], out_dim)
    )
    return nn.Sequential(*layers)


class QEnsemble(nn.Module):
    """`num_q` Q-networks [z, a, e] -> 2 NormedLinear(mlp_dim) -> num_bins logits, as one batched computation.

    Weights are stacked over members and applied with batched matmuls; `members` picks a subset (the two random
    members of a min/avg reduction) and `detach` evaluates with frozen weights (gradient only through inputs).
    With `task_dim`, the last `task_dim` input rows of the first layer take the task embedding, applied once per
    task as in TaskLinear: call `q(x, task_emb, task)` with x = [z, a].
    """

    def __init__(
        self, num_q: int, in_dim: int, mlp_dim: int, out_dim: int, dropout: float, task_dim: int = 0
    ):
        super().__init__()
        dims = [in_dim + task_dim, mlp_dim, mlp_dim, out_dim]
        self.weights = nn.ParameterList(
            [nn.Parameter(torch.empty(num_q, i, o)) for i, o in zip(dims[:-1], dims[1:], strict=True)]
        )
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
        self.vmax = vmax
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
        return (
            F.one_hot(low, self.num_bins) * (1 - frac)
            + F.one_hot((low + 1) % self.num_bins, self.num_bins) * frac
        )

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


# ---------------------------------------------------------------------------------------------------------------
# World model
# ---------------------------------------------------------------------------------------------------------------


class WorldModel(nn.Module):
    """Encoder, latent dynamics, reward, policy prior and Q ensemble (+ EMA target), all task-conditioned.

    `task` indexes rows of the task tables (embedding, action mask, discount) and its shape is a prefix of the input's
    leading shape (the embedding is broadcast over the remaining dims). With `rgb_dim` (--obs rgb) the encoder's
    input is [padded state (128), image features (rgb_dim), e], Newt's [state, e, rgb] with the task block last;
    every other network sees only latents and is unchanged.
    """

    def __init__(
        self,
        args: Args,
        task_emb: np.ndarray,
        action_masks: np.ndarray,
        discounts: np.ndarray,
        rgb_dim: int = 0,
    ):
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

    def q(
        self,
        z,
        a,
        task,
        reduce: Literal["min", "avg"],
        target: bool = False,
        detach: bool = False,
        generator: torch.Generator | None = None,
    ):
        """Decoded Q of two distinct random ensemble members (drawn from `generator`, default the global RNG),
        reduced by min or mean -> (..., 1)."""
        members = torch.randperm(self.num_q, device=z.device, generator=generator)[:2]
        net = self.target_qs if target else self.qs
        values = self.twohot.decode(net(*self._in(z, task, a), members=members, detach=detach))
        return values.min(0).values if reduce == "min" else values.mean(0)


# ---------------------------------------------------------------------------------------------------------------
# Replay buffer
# ---------------------------------------------------------------------------------------------------------------


def replay_slots(capacity: int, env_lengths: np.ndarray, total_envs: int | None = None) -> np.ndarray:
    """Episode slots per env: whole episodes holding its share (capacity / total_envs, by default over these
    envs; under torchrun over all ranks' envs) of transitions, plus the one being written."""
    return -(-capacity // ((total_envs or len(env_lengths)) * env_lengths)) + 1


def replay_bytes(
    capacity: int, env_lengths: np.ndarray, obs_dim: int, action_dim: int, total_envs: int | None = None
) -> int:
    """Bytes of an EpisodeReplay's storage: float32 observation, action and reward per record."""
    rows = int((replay_slots(capacity, env_lengths, total_envs) * (env_lengths + 1)).sum())
    return rows * (obs_dim + action_dim + 1) * 4


def free_memory(device: torch.device) -> int:
    """Bytes free for new allocations: CUDA's free memory, or the kernel's MemAvailable on the CPU."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    with open("/proc/meminfo") as f:
        fields = dict(line.split(":", 1) for line in f)
    return int(fields["MemAvailable"].split()[0]) * 1024


class EpisodeReplay:
    """Whole episodes per env in rings on the training device, sampled as (horizon+1)-record windows.

    Env i owns one contiguous region of the storage: `slots[i]` episode slots of T_i + 1 records (as Newt): record
    0 is the reset observation, record k holds (obs_k, a_{k-1}, r_{k-1}); the final record of an episode holds the
    true last observation. Every MMBench episode has exactly T_i steps, so all indexing is arithmetic on per-env
    counters (kept on the host and mirrored on the device when an episode ends). Observations are stored at the
    mixture's largest native size and actions at its largest native action size (the padding is zeros and is
    restored at sampling); task ids and action masks belong to the env, not to the record. Under --obs rgb each
    record also holds `feature_dim` image-feature columns (the stacked DINOv2 features, never pixels) after the
    state: observations come in and go out as [padded state (128), features].

    Sampling follows torchrl's SliceSampler as Newt uses it: a window never crosses episodes, a finished episode
    has T_i - H + 1 windows and the episode being written has pos_i - H + 1 (its records so far), so it counts as
    one more episode once it has a window (the rule of all three multitask scripts here; Newt adds an episode to
    its buffer when it ends, so there the open one is not sampled: at most one episode per env differs).
    `episodes`: one stored episode uniformly, then a window start uniformly inside it (a task's share of a batch
    is proportional to its number of stored episodes, i.e. to 1 / T_i); `windows`: uniformly over all windows (a
    share proportional to its stored records).

    `capacity` counts transitions over `total_envs` envs (default: these); under torchrun each rank's buffer holds
    its envs with the per-env share a single process gives them.
    """

    def __init__(
        self,
        capacity: int,
        task_ids: np.ndarray,
        episode_lengths: np.ndarray,
        obs_dim: int,
        action_dim: int,
        horizon: int,
        device,
        sampling: str = "episodes",
        total_envs: int | None = None,
        feature_dim: int = 0,
    ):
        n = len(task_ids)
        self.T = episode_lengths[task_ids].astype(np.int64)
        self.slots = replay_slots(capacity, self.T, total_envs)
        rows = self.slots * (self.T + 1)
        self.base = np.concatenate([[0], np.cumsum(rows)[:-1]]).astype(np.int64)  # first row of each env
        self.obs = torch.zeros(int(rows.sum()), obs_dim + feature_dim, device=device)
        self.action = torch.zeros(int(rows.sum()), action_dim, device=device)
        self.reward = torch.zeros(int(rows.sum()), device=device)
        self.obs_dim, self.action_dim, self.feature_dim = obs_dim, action_dim, feature_dim
        self.pos = np.zeros(n, dtype=np.int64)  # record index inside the current episode
        self.episodes = np.zeros(n, dtype=np.int64)  # finished episodes per env
        self.horizon, self.device, self.sampling, self.env_ids = horizon, device, sampling, np.arange(n)
        self._T, self._slots, self._base = (
            torch.as_tensor(x, device=device) for x in (self.T, self.slots, self.base)
        )
        self.task = torch.as_tensor(task_ids, device=device)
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

    def _rows(self, env):
        return self.base[env] + (self.episodes[env] % self.slots[env]) * (self.T[env] + 1) + self.pos[env]

    def start(self, obs):
        """Begin a new episode in every env (run start or resume) with its reset observation."""
        self.pos[:] = 0
        self._write(self.env_ids, obs, np.zeros((len(obs), self.action_dim), np.float32), np.zeros(len(obs)))
        self._sync_open()  # the open episodes restart empty (a resume drops the interrupted ones)

    def _write(self, env, obs, action, reward):
        rows = torch.as_tensor(self._rows(env), device=self.device)
        if self.feature_dim:  # [state, features]: the state's zero padding is dropped
            obs = torch.cat([obs[:, : self.obs_dim], obs[:, envs.MAX_OBS_DIM :]], dim=-1)
        else:
            obs = obs[:, : self.obs_dim]
        self.obs[rows] = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        self.action[rows] = torch.as_tensor(
            action[:, : self.action_dim], dtype=torch.float32, device=self.device
        )
        self.reward[rows] = torch.as_tensor(reward, dtype=torch.float32, device=self.device)

    def add(self, last_obs, action, reward, done, reset_obs):
        """One vector step: `last_obs` is the true next obs (final obs where done), `reset_obs` the env's obs."""
        self.pos += 1
        self._write(self.env_ids, last_obs, action, reward)
        if done.any():
            ended = np.flatnonzero(done)
            self.episodes[ended] += 1
            self.pos[ended] = 0
            self._write(
                ended,
                reset_obs[ended],
                np.zeros((len(ended), self.action_dim), np.float32),
                np.zeros(len(ended)),
            )
            self._sync_counts()
        else:
            self._sync_open()

    def padded_obs(self, rows: torch.Tensor) -> torch.Tensor:
        """Stored observations at `rows`, the state zero-padded back to MAX_OBS_DIM (features after it)."""
        obs = self.obs[rows]
        if not self.feature_dim:
            return F.pad(obs, (0, envs.MAX_OBS_DIM - self.obs_dim))
        state, features = obs.split([self.obs_dim, self.feature_dim], dim=-1)
        return torch.cat([F.pad(state, (0, envs.MAX_OBS_DIM - self.obs_dim)), features], dim=-1)

    def sample(self, batch_size: int):
        """(obs (B, H+1, 128 [+ features]), action (B, H, 16), reward (B, H), task (B,)) without host syncs."""
        B, H, dev = batch_size, self.horizon, self.device
        per_finished = (self._T - H + 1).clamp_min(0)  # windows of a finished episode
        per_open = (self._pos - H + 1).clamp_min(0)  # windows of the episode being written
        if self.sampling == "episodes":  # episodes with a window, then one of them uniformly
            finished, opened = self._available * (per_finished > 0), (per_open > 0).long()
        else:  # windows, then one of them uniformly
            finished, opened = self._available * per_finished, per_open
        counts = finished + opened
        env = torch.multinomial(counts.double(), B, replacement=True)
        pick = (torch.rand(B, device=dev, dtype=torch.float64) * counts[env]).long()
        pick = torch.minimum(pick, counts[env] - 1)
        finished_part = finished[env]
        is_open = pick >= finished_part
        if self.sampling == "episodes":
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
        dims = [self.obs_dim, self.action_dim] + ([self.feature_dim] if self.feature_dim else [])
        return {"slots": self.slots.tolist(), "T": self.T.tolist(), "dims": dims}

    def state_dict(self):
        """The layout, the counters and, per env, only the rows written so far (its region's prefix), on the CPU."""
        used = np.minimum(self.episodes + 1, self.slots) * (self.T + 1)
        rows = torch.as_tensor(
            np.concatenate([b + np.arange(u) for b, u in zip(self.base, used, strict=True)])
        )
        rows = rows.to(self.device)
        return {
            "layout": self._layout(),
            "used": used,
            "episodes": self.episodes.copy(),
            "obs": self.obs[rows].cpu(),
            "action": self.action[rows].cpu(),
            "reward": self.reward[rows].cpu(),
        }

    def load_state_dict(self, state):
        if state.get("layout") != self._layout():
            raise ValueError(
                "checkpoint replay layout differs from this run's (tasks, buffer size or version)"
            )
        rows = np.concatenate([b + np.arange(u) for b, u in zip(self.base, state["used"], strict=True)])
        rows = torch.as_tensor(rows, device=self.device)
        self.obs[rows] = state["obs"].to(self.device)
        self.action[rows] = state["action"].to(self.device)
        self.reward[rows] = state["reward"].to(self.device)
        self.episodes[:] = state["episodes"]
        self._sync_counts()


# ---------------------------------------------------------------------------------------------------------------
# Observations: the padded state, under --obs rgb followed by frozen DINOv2 features; evaluation videos
# ---------------------------------------------------------------------------------------------------------------


def load_vision_encoder(args: Args, device):
    """The frozen DINOv2 of --obs rgb on the training device (float32, as Newt's PretrainedEncoder), or None for
    state runs. Missing weights raise envs.NotAvailableError (a ValueError: one line, exit 2) before anything is
    built; what the libraries print on the way is dropped then (passed on after a successful load)."""
    if args.obs != "rgb":
        return None
    captured = io.StringIO()
    with contextlib.redirect_stderr(captured):
        encoder = envs.VisionEncoder(args.vision_model, device=device)
    sys.stderr.write(captured.getvalue())
    return encoder


class HostToDevice:
    """float32 host rows -> a new tensor on `device`. On CUDA through one pinned host buffer and a non_blocking
    copy, whose event is waited for before the buffer is rewritten (the next call): the copy overlaps the host's
    work and never reads rows the host is already overwriting. On the CPU a plain torch.as_tensor."""

    def __init__(self, device):
        self.device = torch.device(device)
        self.pinned: torch.Tensor | None = None  # flat, grown to the largest call
        self.copied = torch.cuda.Event() if self.device.type == "cuda" else None

    def __call__(self, array: np.ndarray) -> torch.Tensor:
        if self.copied is None:
            return torch.as_tensor(array, dtype=torch.float32, device=self.device)
        self.copied.synchronize()  # the last copy out of the buffer is done (returns at once before the first)
        if self.pinned is None or self.pinned.numel() < array.size:
            self.pinned = torch.empty(array.size, dtype=torch.float32, pin_memory=True)
        host = self.pinned[: array.size].view(array.shape)
        host.numpy()[...] = array
        out = host.to(self.device, non_blocking=True)
        self.copied.record()
        return out


class Observer:
    """Turns a vector env's observations into the networks' input, a float32 tensor on the training device.

    --obs state: the padded state (N, 128). --obs rgb: [padded state (N, 128), stacked features (N, F x k)], the
    features being the frozen encoder's CLS token of `infos["rgb"]` (the frame of each env's new observation),
    stacked per env by envs.FeatureStack (k = --frame-stack). Every step's frames are encoded in one batch under
    no_grad together with the `infos["final_rgb"]` rows of the envs that finished, whose features close the
    finished episode (the true last observation of the bootstrap target). Each step's states travel to the device
    in one transfer (HostToDevice: pinned on CUDA), with the true last states when an episode ended.
    """

    def __init__(self, device, encoder=None, num_envs: int = 0, frame_stack: int = 1):
        self.device, self.encoder = device, encoder
        self.upload = HostToDevice(device)
        self.stack = None
        if encoder is not None:
            self.stack = envs.FeatureStack(num_envs, frame_stack, encoder.feature_dim, device)

    @property
    def feature_dim(self) -> int:
        """Image-feature columns after the state (0 for --obs state)."""
        return 0 if self.stack is None else self.stack.dim

    def reset(self, obs, infos) -> torch.Tensor:
        if self.stack is None:
            return self.upload(obs)
        return torch.cat([self.upload(obs), self.stack.reset(self.encoder.encode(infos["rgb"]))], dim=-1)

    def step(self, obs, infos, done: np.ndarray, with_last: bool = True):
        """(input of `obs`, input of the true last observation: the final one where `done`). With
        `with_last=False` (evaluation) the second is None and the final frames are not encoded."""
        n = len(obs)
        ended = np.flatnonzero(done) if with_last else np.zeros(0, dtype=np.int64)
        rows = obs  # one transfer: the last states follow when they differ (an episode ended)
        if len(ended):
            rows = np.concatenate([obs, np.where(done[:, None], infos["final_obs"], obs)])
        states = self.upload(rows)
        state = states[:n]
        last_state = (states[n:] if len(ended) else state) if with_last else None
        if self.stack is None:
            return state, last_state
        frames = infos["rgb"]
        if len(ended):
            frames = np.concatenate([frames, infos["final_rgb"][ended]])
        features = self.encoder.encode(frames)
        final = None
        if len(ended):
            final = torch.zeros_like(features[:n])
            final[torch.as_tensor(ended, device=final.device)] = features[n:]
        stacked, final_stacked = self.stack.step(features[:n], done, final)
        next_in = torch.cat([state, stacked], dim=-1)
        if not with_last:
            return next_in, None
        if final_stacked is not None:
            is_done = torch.as_tensor(done, device=stacked.device).unsqueeze(-1)
            stacked = torch.where(is_done, final_stacked, stacked)
        return next_in, torch.cat([last_state, stacked], dim=-1)


def tensorboard_video_available() -> bool:
    """Whether SummaryWriter.add_video can write: torch's summary encodes a GIF with `moviepy.editor`, which only
    moviepy 1.x has (2.x removed it; then add_video prints a warning and writes nothing)."""
    import importlib.util

    try:
        return importlib.util.find_spec("moviepy.editor") is not None
    except ImportError:  # moviepy itself missing
        return False


def mp4_bytes(frames: np.ndarray) -> bytes:
    """(T, H, W, 3) uint8 frames as an H.264 MP4 (envs.write_video through a temporary file, not in the run dir):
    the recording rank encodes its own tasks' videos and only the small files travel to rank 0."""
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        return envs.write_video(Path(folder) / "episode.mp4", frames, fps=VIDEO_FPS).read_bytes()


# ---------------------------------------------------------------------------------------------------------------
# MPPI planning
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlanConfig:
    horizon: int
    iterations: int
    num_samples: int
    num_elites: int
    num_pi_trajs: int
    min_std: float
    max_std: float
    temperature: float
    constrained: bool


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


def initial_distribution(prev_mean, is_first, pi_actions, pi_weight, cfg: PlanConfig):
    """MPPI's starting mean and std (N, H, A). Warm start: the last step's mean shifted one step earlier (zeros
    appended; envs at an episode start begin from zero), std = max_std. Constrained planning blends both with the
    policy trajectories' (N, P, H, A) mean and std by `pi_weight`; the std is the unbiased one (torch's default,
    as Newt), clamped to [min_std, max_std]."""
    n = prev_mean.shape[0]
    mean = torch.cat([prev_mean[:, 1:], torch.zeros_like(prev_mean[:, :1])], dim=1)
    mean = torch.where(is_first.view(n, 1, 1), torch.zeros_like(mean), mean)
    std = torch.full_like(mean, cfg.max_std)
    if cfg.constrained and pi_actions.shape[1] > 1:
        pi_std = pi_actions.std(1).clamp(cfg.min_std, cfg.max_std)
        mean = torch.lerp(mean, pi_actions.mean(1), pi_weight)
        std = torch.lerp(std, pi_std, pi_weight)
    return mean, std


@torch.no_grad()
def plan(wm, obs, task, prev_mean, is_first, pi_weight, explore: bool, cfg: PlanConfig):
    """MPPI over all envs at once. obs (N, 128), task (N,), prev_mean (N, H, A), is_first (N,) bool,
    pi_weight: 0-dim tensor (constrained-planning blend). Returns (action (N, A), mean (N, H, A)).

    `wm` needs encode/next/reward/pi/q and action_mask/discount tables (the WorldModel, or a hand-made model).
    """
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


# ---------------------------------------------------------------------------------------------------------------
# Data parallelism (torchrun)
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Dist:
    """This process's place in a torchrun job; `group` is a gloo group for object and flag collectives (None in a
    single process)."""

    rank: int
    world_size: int
    local_rank: int
    group: object | None

    @property
    def is_main(self) -> bool:
        return self.rank == 0


SINGLE_PROCESS = Dist(0, 1, 0, None)


def init_distributed(args: Args) -> Dist:
    """Joins the torchrun job (NCCL on CUDA, gloo on the CPU, the collectives' timeout --dist-timeout); without
    torchrun (no WORLD_SIZE, or 1) a single process and nothing else changes."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size == 1:
        return SINGLE_PROCESS
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    cuda = args.device != "cpu" and torch.cuda.is_available()
    if cuda:
        torch.cuda.set_device(local_rank)
    timeout = timedelta(seconds=args.dist_timeout)
    torch_dist.init_process_group(backend="nccl" if cuda else "gloo", timeout=timeout)
    group = torch_dist.new_group(backend="gloo", timeout=timeout) if cuda else torch_dist.group.WORLD
    return Dist(rank, world_size, local_rank, group)


def broadcast_state(tensors: list[torch.Tensor], dist: Dist):
    """Rank 0's values into every rank's `tensors` (once, at start-up: each rank initialised from its own seed)."""
    if dist.world_size == 1:
        return
    with torch.no_grad():
        for t in tensors:
            torch_dist.broadcast(t, src=0)


def average_gradients(params: list[torch.Tensor], dist: Dist):
    """Gradients averaged over the ranks in one flat all-reduce. Every rank's loss is the mean over its equal share
    of the batch, so the average is the gradient of the global-batch mean loss (the single-process update)."""
    if dist.world_size > 1:  # checked first: a single process's compiled update has no graph break here
        _all_reduce_gradients(params, dist)


@torch.compiler.disable  # a collective: dynamo graph-breaks around it and runs it eagerly
def _all_reduce_gradients(params: list[torch.Tensor], dist: Dist):
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    grads = [p.grad for p in params]
    flat = torch._utils._flatten_dense_tensors(grads)
    torch_dist.all_reduce(flat)
    flat.div_(dist.world_size)
    torch._foreach_copy_(grads, torch._utils._unflatten_dense_tensors(flat, grads))


def all_gather_batch(x: torch.Tensor, dist: Dist) -> torch.Tensor:
    """A per-row tensor of the global batch: every rank's rows, concatenated in rank order (no host sync)."""
    return x if dist.world_size == 1 else _all_gather_rows(x, dist)


@torch.compiler.disable  # a collective: dynamo graph-breaks around it and runs it eagerly
def _all_gather_rows(x: torch.Tensor, dist: Dist) -> torch.Tensor:
    out = x.new_empty((dist.world_size * x.shape[0], *x.shape[1:]))
    torch_dist.all_gather_single(out, x.contiguous())
    return out


def mean_over_ranks(values: dict[str, torch.Tensor], dist: Dist) -> dict[str, float]:
    """Scalar metrics averaged over the ranks (one all-reduce; called at log steps only)."""
    stacked = torch.stack([v.detach().float().reshape(()) for v in values.values()])
    if dist.world_size > 1:
        torch_dist.all_reduce(stacked)
        stacked = stacked / dist.world_size
    return dict(zip(values, stacked.tolist(), strict=True))


def all_ranks(flag: bool, dist: Dist) -> bool:
    """Whether `flag` holds on every rank (a host flag: one tiny all-reduce on the gloo group)."""
    if dist.world_size == 1:
        return bool(flag)
    t = torch.tensor(int(flag))
    torch_dist.all_reduce(t, op=torch_dist.ReduceOp.MIN, group=dist.group)
    return bool(t)


def broadcast_object(obj, dist: Dist):
    """Rank 0's `obj` on every rank."""
    if dist.world_size == 1:
        return obj
    box = [obj]
    torch_dist.broadcast_object_list(box, src=0, group=dist.group)
    return box[0]


def gather_object(obj, dist: Dist) -> list | None:
    """Every rank's `obj` in rank order on rank 0, None elsewhere."""
    if dist.world_size == 1:
        return [obj]
    out = [None] * dist.world_size if dist.is_main else None
    torch_dist.gather_object(obj, out, dst=0, group=dist.group)
    return out


def scatter_object(objs: list | None, dist: Dist):
    """Rank r receives rank 0's `objs[r]`."""
    if dist.world_size == 1:
        return objs[0]
    out = [None]
    torch_dist.scatter_object_list(out, objs if dist.is_main else None, src=0, group=dist.group)
    return out[0]


def weights_identical(tensors: list[torch.Tensor], dist: Dist) -> bool:
    """Whether every rank's `tensors` equal rank 0's bit for bit."""
    flat = torch.cat([t.detach().reshape(-1).float() for t in tensors])
    reference = flat.clone()
    torch_dist.broadcast(reference, src=0)
    return all_ranks(torch.equal(flat, reference), dist)


# ---------------------------------------------------------------------------------------------------------------
# Agent
# ---------------------------------------------------------------------------------------------------------------


def percentile(x: torch.Tensor, p: float) -> torch.Tensor:
    """Linearly interpolated percentile of a 1-D tensor (torch.quantile's rule) with host-side indices only."""
    pos = p / 100 * (x.shape[0] - 1)
    low = int(pos)
    ordered = x.sort().values
    return torch.lerp(ordered[low], ordered[min(low + 1, x.shape[0] - 1)], pos - low)


class CudaGraphed:
    """fn(*args) replayed as a CUDA graph per key (the non-tensor arguments and the tensor shapes): the first
    `warmup` calls run eagerly on a side stream (lazy optimizer state, cuBLAS workspaces, compilation), the next one
    captures, later ones copy the tensor arguments into the graph's static inputs and replay. Outputs are the
    graph's own tensors: valid until the next call with the same key, and, since the graphs of one agent share
    `pool` (replayed one at a time on one stream, so one graph's temporaries may lie where another's outputs are),
    until any of them replays: callers copy what they keep.

    `fn` must update every piece of state in place (a rebound attribute would be frozen in the graph) and make no
    host sync; its RNG is the default CUDA generator, which the graphs advance on every replay."""

    def __init__(self, fn, pool, warmup: int = 3):
        self.fn, self.pool, self.warmup = fn, pool, warmup
        self.eager_calls: dict[tuple, int] = {}
        self.graphs: dict[tuple, tuple[torch.cuda.CUDAGraph, tuple, object]] = {}

    def __call__(self, *args):
        key = tuple((a.shape, a.dtype, a.device) if isinstance(a, torch.Tensor) else a for a in args)
        if key in self.graphs:
            graph, static_args, static_out = self.graphs[key]
            for static, arg in zip(static_args, args, strict=True):
                if isinstance(static, torch.Tensor):
                    static.copy_(arg)
            graph.replay()
            return static_out
        if self.eager_calls.get(key, 0) < self.warmup:
            self.eager_calls[key] = self.eager_calls.get(key, 0) + 1
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                out = self.fn(*args)
            torch.cuda.current_stream().wait_stream(side)
            return out
        static_args = tuple(a.clone() if isinstance(a, torch.Tensor) else a for a in args)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, pool=self.pool):
            static_out = self.fn(*static_args)
        graph.replay()  # capturing records the kernels without running them: this call's work happens here
        self.graphs[key] = (graph, static_args, static_out)
        return static_out


def match_capturable(optim: torch.optim.Optimizer, capturable: bool):
    """A loaded optimizer state takes this run's `capturable` (the checkpoint may come from a run with or without
    --cudagraphs, and load_state_dict adopts the saved flag): every group's flag, and each step counter where
    torch.optim keeps it (on the parameter's device when capturable, else on the CPU)."""
    for group in optim.param_groups:
        group["capturable"] = capturable
        for p in group["params"]:
            state = optim.state.get(p, {})
            if "step" in state:
                state["step"] = state["step"].to(p.device if capturable else "cpu", torch.float32)


class Agent:
    """World model + optimizers + running Q scale; `act` and `update` are free of host syncs.

    Under torchrun (`dist`) `update` takes this rank's share of the global batch and performs the single-process
    update of the whole batch: gradients are averaged over the ranks, the running scale's percentiles are taken
    over the gathered Q(z_0) of all ranks, and the two random ensemble members come from `update_rng`, a generator
    seeded alike on every rank (in a single process they come from the global RNG, as without torchrun).

    `update` is one function (world-model step, target EMA, policy step, running scale), compiled whole under
    --compile and replayed as one CUDA graph under --cudagraphs, as is acting (a graph per explore / use_plan /
    shape); every state tensor is updated in place so that a captured graph keeps updating the live state.
    """

    def __init__(self, args: Args, vec, device, dist: Dist = SINGLE_PROCESS, rgb_dim: int = 0):
        self.args, self.device, self.dist = args, device, dist
        self.model = WorldModel(args, vec.task_embeddings, vec.action_masks, vec.discounts, rgb_dim).to(
            device
        )
        m = self.model
        # capturable: the Adam step counters live on the device, so a captured step advances them
        self.capturable = args.cudagraphs
        self.model_optim = torch.optim.Adam(
            [
                {"params": m.encoder.parameters(), "lr": args.lr * args.enc_lr_scale},
                {"params": [*m.dynamics.parameters(), *m.reward_net.parameters(), *m.qs.parameters()]},
            ],
            lr=args.lr,
            capturable=self.capturable,
        )
        self.pi_params = list(m.pi_net.parameters())
        self.pi_optim = torch.optim.Adam(self.pi_params, lr=args.lr, eps=1e-5, capturable=self.capturable)
        self.model_params = [p for g in self.model_optim.param_groups for p in g["params"]]
        self.scale = torch.ones((), device=device)
        self.update_rng = None if dist.world_size == 1 else torch.Generator(device).manual_seed(args.seed)
        rho = args.rho ** torch.arange(args.horizon + 1, dtype=torch.float32, device=device)
        self.rho = rho / rho.sum()
        self.plan_cfg = PlanConfig(
            args.horizon,
            args.iterations,
            args.num_samples,
            args.num_elites,
            args.num_pi_trajs,
            args.min_std,
            args.max_std,
            args.temperature,
            args.constrained_planning,
        )
        self.target_params, self.online_q_params = list(m.target_qs.parameters()), list(m.qs.parameters())
        self._update, self._act = self._update_impl, self._act_impl
        if args.compile:  # default mode: the graphs, if any, are CudaGraphed's
            self._update, self._act = torch.compile(self._update), torch.compile(self._act)
        if args.cudagraphs:
            pool = torch.cuda.graph_pool_handle()
            self._update, self._act = CudaGraphed(self._update, pool), CudaGraphed(self._act, pool)

    def autocast(self):
        """--bf16: bf16 autocast of the networks' forwards (the weights, their gradients and the optimizer state stay
        float32); otherwise nothing."""
        return (
            torch.autocast(self.device.type, torch.bfloat16) if self.args.bf16 else contextlib.nullcontext()
        )

    def _act_impl(self, obs, task, prev_mean, is_first, pi_weight, explore: bool, use_plan: bool):
        with self.autocast():
            if use_plan:
                action, mean = plan(
                    self.model, obs, task, prev_mean, is_first, pi_weight, explore, self.plan_cfg
                )
            else:
                with torch.no_grad():
                    sample, deterministic, _ = self.model.pi(self.model.encode(obs, task), task)
                action, mean = (sample if explore else deterministic), prev_mean
        return action.float(), mean.float()

    def act(self, obs, task, prev_mean, is_first, pi_weight, explore: bool, use_plan: bool):
        """(action (N, A), planner mean (N, H, A)); the mean is fed back as the next step's `prev_mean`."""
        action, mean = self._act(obs, task, prev_mean, is_first, pi_weight, explore, use_plan)
        # graph outputs: the mean is fed back next step, and other graphs' replays overwrite both
        if self.args.cudagraphs:
            action, mean = action.clone(), mean.clone()
        return action, mean

    def pi_weight(self, step: int) -> float:
        """Newt's constrained-planning blend towards the policy prior (1 until `start`, then linear decay)."""
        a = self.args
        if not a.constrained_planning:
            return 0.0
        if step < a.constrained_start:
            return 1.0
        # Newt divides by max(1, final) (common/math.py interp_dist): final = 0 switches the prior off at once
        return max(0.0, 1.0 - (step - a.constrained_start) / max(1, a.constrained_final))

    def _model_loss(self, obs, action, reward, task):
        """Joint world-model loss over the latent rollout; returns (total, rollout latents (detached: the policy
        loss's input), loss terms)."""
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
        value_ce = m.twohot.loss(
            m.q_logits(zs[:, :-1], action, task), td_target.unsqueeze(0)
        )  # (num_q, B, H)
        reward_loss = (reward_ce.mean(0) * rho[:-1]).sum()
        value_loss = (value_ce.mean(1) * rho[:-1]).sum(-1).mean()
        total = a.consistency_coef * consistency + a.reward_coef * reward_loss + a.value_coef * value_loss
        return total, zs.detach(), (consistency, reward_loss, value_loss)

    def _pi_loss(self, zs, action, task):
        """Max-Q + entropy + behaviour prior on detached latents; Q weights frozen (gradient only via actions)."""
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
        percentiles are those of the global batch (all ranks' rows)."""
        q0 = all_gather_batch(q0, self.dist)
        self.scale.lerp_(torch.clamp(percentile(q0, 95) - percentile(q0, 5), min=1.0), self.args.tau)

    def update(self, obs, action, reward, task) -> dict[str, torch.Tensor]:
        """One gradient update of the world model and the policy prior on a sampled batch; returns its metrics
        (0-dim tensors, read by the loop at log steps)."""
        metrics = self._update(obs, action, reward, task)
        # graph outputs, overwritten by later replays: one copy, read (at log steps) as views of it
        if self.args.cudagraphs:
            metrics = dict(zip(metrics, torch.stack(list(metrics.values())).unbind(), strict=True))
        return metrics

    def _update_impl(self, obs, action, reward, task) -> dict[str, torch.Tensor]:
        a = self.args
        with self.autocast():
            total, zs, (consistency, reward_loss, value_loss) = self._model_loss(obs, action, reward, task)
        self.model_optim.zero_grad(set_to_none=True)
        total.backward()
        average_gradients(self.model_params, self.dist)
        grad_norm = nn.utils.clip_grad_norm_(self.model_params, a.grad_clip_norm)
        self.model_optim.step()
        # without no_grad the targets would turn into non-leaves holding an ever longer autograd history
        with torch.no_grad():
            torch._foreach_lerp_(self.target_params, self.online_q_params, a.tau)

        with self.autocast():
            pi_loss, q0, entropy = self._pi_loss(zs, action, task)
        self.pi_optim.zero_grad(set_to_none=True)
        pi_loss.backward()
        average_gradients(self.pi_params, self.dist)
        pi_grad_norm = nn.utils.clip_grad_norm_(self.pi_params, a.grad_clip_norm)
        self.pi_optim.step()
        self.update_scale(q0.float())
        return {
            "total_loss": total.detach(),
            "consistency_loss": consistency.detach(),
            "reward_loss": reward_loss.detach(),
            "value_loss": value_loss.detach(),
            "policy_loss": pi_loss.detach(),
            "q_mean": q0.mean(),
            "pi_entropy": entropy,
            "pi_scale": self.scale.clone(),
            "grad_norm": grad_norm,
            "pi_grad_norm": pi_grad_norm,
        }

    def state_dict(self):
        state = {
            "model": self.model.state_dict(),
            "model_optim": self.model_optim.state_dict(),
            "pi_optim": self.pi_optim.state_dict(),
            "scale": self.scale.clone(),
        }
        if self.update_rng is not None:
            state["update_rng"] = self.update_rng.get_state()
        return state

    def load_state_dict(self, state, weights_only: bool = False):
        self.model.load_state_dict(state["model"])
        if not weights_only:
            for optim, key in ((self.model_optim, "model_optim"), (self.pi_optim, "pi_optim")):
                optim.load_state_dict(state[key])
                match_capturable(optim, self.capturable)
            self.scale.copy_(state["scale"])
            if self.update_rng is not None and "update_rng" in state:
                self.update_rng.set_state(state["update_rng"])

    def tensors(self) -> list[torch.Tensor]:
        """Every parameter and buffer of the networks (target Q ensemble included) and the running scale: what the
        ranks must hold identically."""
        return [*self.model.parameters(), *self.model.buffers(), self.scale]


TRAIN_METRICS = (
    "total_loss",
    "consistency_loss",
    "reward_loss",
    "value_loss",
    "policy_loss",
    "q_mean",
    "pi_entropy",
    "pi_scale",
    "grad_norm",
    "pi_grad_norm",
)


# ---------------------------------------------------------------------------------------------------------------
# Representation and training-dynamics metrics (at each evaluation, on a fixed probe set of replay states)
# ---------------------------------------------------------------------------------------------------------------

DORMANT_TAUS = (0.0, 0.025)
REPR_NETS = ("actor", "critic", "model")
REPR_METRICS = (
    "srank_z",
    "pca95_z",
    *[f"dormant_tau{tau:g}_{net}" for net in REPR_NETS for tau in DORMANT_TAUS],
)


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
    (member, unit) is a unit, normalised within its member's layer. Aggregated over all layers of `nets`.
    """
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
        rows = np.concatenate([
            buffer.base[e] + (slot[:, None] * (buffer.T[e] + 1) + np.arange(buffer.T[e] + 1)).ravel()
            for e in envs_t
            for slot in [(buffer.episodes[e] - 1 - np.arange(buffer.available[e])) % buffer.slots[e]]
        ])  # fmt: skip
        picked.append(rng.choice(rows, min(size, len(rows)), replace=False))
    rows = np.concatenate(picked)
    env = np.searchsorted(buffer.base, rows, side="right") - 1  # the region each row lies in
    rows, env = (torch.as_tensor(x, device=buffer.device) for x in (rows, env))
    return buffer.padded_obs(rows), buffer.task[env]


def probe_metrics(
    model: WorldModel, obs: torch.Tensor, task: torch.Tensor
) -> tuple[dict[str, float], torch.Tensor]:
    """SRank / 95%-d of the latent z and dormant fractions of actor, critic and model on the probe, in eval mode.

    The policy's action is its deterministic tanh(mean) (no sampling, so the global RNG is not consumed)."""
    was_training = model.training
    model.eval()
    with torch.no_grad():
        z = model.encode(obs, task)
        mean = model.pi_net(model._in(z, task)).chunk(2, dim=-1)[0]
        action = torch.tanh(mean * model.mask(task, mean))
        out = {"srank_z": float(srank(z)), "pca95_z": float(pca_dim(z))}
        nets = {
            "actor": ([model.pi_net], lambda: model.pi_net(model._in(z, task))),
            "critic": ([model.qs], lambda: model.qs(*model._in(z, task, action))),
            "model": (
                [model.encoder, model.dynamics, model.reward_net],
                lambda: (
                    model.encode(obs, task),
                    model.next(z, action, task),
                    model.reward_logits(z, action, task),
                ),
            ),
        }
        for name, (modules, forward) in nets.items():
            for tau, frac in dormant_fractions(modules, forward).items():
                out[f"dormant_tau{tau:g}_{name}"] = frac
    model.train(was_training)
    return out, z


# ---------------------------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------------------------


def evaluate(
    agent: Agent,
    vec,
    episodes: int,
    seed: int | list[int],
    step: int,
    use_plan: bool,
    observer: Observer | None = None,
    videos: dict | None = None,
) -> list[dict]:
    """Deterministic actions until every sub-env finished `episodes` episodes; one row per task of `vec`'s envs, in
    task-list order (means; success is None for tasks without a success notion). `seed`: the vector env's reset
    seed(s); `observer`: what the networks see (default: the state).

    With `videos` (a dict), the first episode of each task's first env is recorded into videos[task] as MP4 bytes:
    one 224 x 224 frame per action, the observation acted on (the reset frame first, the episode's final state not
    shown), so a video has exactly the episode's length in frames. Under --obs rgb the frames are the ones the
    encoder sees (`infos["rgb"]`); state runs render the recorded envs on demand during that episode only."""
    device, n, h = agent.device, vec.num_envs, agent.args.horizon
    observer = observer or Observer(device)
    obs, infos = vec.reset(seed=seed)
    obs_t = observer.reset(obs, infos)
    task = torch.as_tensor(vec.task_ids, device=device)
    prev_mean = torch.zeros(n, h, envs.MAX_ACTION_DIM, device=device)
    is_first = torch.ones(n, dtype=torch.bool, device=device)
    pi_weight = torch.tensor(agent.pi_weight(step), device=device)
    done_count = np.zeros(n, dtype=np.int64)
    results = {k: [[] for _ in range(n)] for k in ("episode_return", "score", "success")}
    recording = {}  # env -> its frames so far
    if videos is not None:
        recording = {int(np.flatnonzero(vec.task_ids == k)[0]): [] for k in np.unique(vec.task_ids)}
    while (done_count < episodes).any():
        live = [i for i in recording if done_count[i] == 0]
        if live:
            shots = infos["rgb"][live] if "rgb" in infos else vec.render_rgb(envs.RENDER_SIZE, env_ids=live)
            for i, frame in zip(live, shots, strict=True):
                recording[i].append(frame)
        action, prev_mean = agent.act(obs_t, task, prev_mean, is_first, pi_weight, False, use_plan)
        obs, _, term, trunc, infos = vec.step(action.cpu().numpy())
        done = term | trunc
        obs_t, _ = observer.step(obs, infos, done, with_last=False)
        for i in np.flatnonzero(done):
            if done_count[i] < episodes:
                for key in results:
                    results[key][i].append(float(infos["final_info"][key][i]))
            if (
                done_count[i] == 0 and i in recording
            ):  # encoded at once: only unfinished videos stay in memory
                videos[vec.task_names[vec.task_ids[i]]] = mp4_bytes(np.stack(recording.pop(i)))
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


# ---------------------------------------------------------------------------------------------------------------
# Run bookkeeping
# ---------------------------------------------------------------------------------------------------------------


class CsvLog:
    """Appends rows to a CSV (header written once), flushed after every write so killed runs keep them."""

    def __init__(self, path: Path, header: list[str]):
        new = not path.exists() or path.stat().st_size == 0
        self.file = open(path, "a", newline="")
        self.writer = csv.writer(self.file)
        if new:
            self.writer.writerow(header)
            self.file.flush()

    def write(self, row: list):
        self.writer.writerow(row)
        self.file.flush()


def fmt(x: float) -> str:
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.6g}"


def run_metadata(args: Args, device, tasks: list[str]) -> dict:
    import dm_control
    import gymnasium
    import mujoco

    try:
        commit = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"],
                capture_output=True,
                text=True,
                cwd=Path(__file__).parent,
                timeout=10,
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        commit = None
    versions = {
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "numpy": np.__version__,
        "gymnasium": gymnasium.__version__,
        "mujoco": mujoco.__version__,
        "dm_control": getattr(dm_control, "__version__", "unknown"),
    }
    return {
        **asdict(args),
        "resolved_tasks": tasks,
        "device": str(device),
        "versions": versions,
        "git_commit": commit,
        "model": MODEL_SIZES[args.model_size],
    }


def save_checkpoint(path: Path, state: dict):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


# latest.pt entries that under torchrun are lists indexed by rank
PER_RANK_KEYS = ("buffer", "rng")


def checkpoint_states(
    agent: Agent,
    buffer: EpisodeReplay,
    state: dict,
    resume_state: dict,
    rank_states: list[dict] | None = None,
) -> tuple[dict, dict]:
    """Contents of (step_N.pt, latest.pt): networks, optimizers, scale and the counters in `state` in both; the
    replay (GBs at the references' 10M transitions) and the rest of a resume's needs (`resume_state`) only in
    latest.pt. Under torchrun `rank_states` holds every rank's {"buffer": ..., "rng": ...} in rank order (rank 0's
    own included) and latest.pt stores each of PER_RANK_KEYS as that list."""
    step = {**state, "agent": agent.state_dict()}
    if rank_states is None:
        per_rank = {"buffer": buffer.state_dict()}
    else:
        per_rank = {k: [r[k] for r in rank_states] for k in PER_RANK_KEYS}
    return step, {**step, **resume_state, **per_rank}


def rng_state(all_devices: bool = True) -> dict:
    """Python, numpy, torch and CUDA RNG states; CUDA's of every device, or with all_devices=False of this process's
    device only (under torchrun, where each process owns one GPU)."""
    cuda = None
    if torch.cuda.is_available():
        cuda = torch.cuda.get_rng_state_all() if all_devices else torch.cuda.get_rng_state()
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "cuda": cuda,
    }


def set_rng_state(state: dict):
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if state["cuda"] is not None and torch.cuda.is_available():
        if isinstance(state["cuda"], torch.Tensor):  # this process's device only (torchrun)
            torch.cuda.set_rng_state(state["cuda"])
        else:
            torch.cuda.set_rng_state_all(state["cuda"])


def validate(args: Args):
    checks = [
        (args.total_timesteps >= 0, f"--total-timesteps must be >= 0, got {args.total_timesteps}"),
        (args.utd >= 0, f"--utd must be >= 0, got {args.utd}"),
        (args.learning_starts is None or args.learning_starts >= 0, "--learning-starts must be >= 0"),
        (args.eval_every is None or args.eval_every >= 0, "--eval-every must be >= 0"),
        (args.save_every is None or args.save_every > 0, "--save-every must be > 0"),
        (args.eval_episodes >= 1, "--eval-episodes must be >= 1"),
        (args.envs_per_task >= 1, "--envs-per-task must be >= 1"),
        (
            args.batch_size >= 1 and args.buffer_size >= 1 and args.log_every >= 1,
            "--batch-size, --buffer-size and --log-every must be >= 1",
        ),
        (args.horizon >= 1 and args.iterations >= 1, "--horizon and --iterations must be >= 1"),
        (0 <= args.num_pi_trajs < args.num_samples, "--num-pi-trajs must be in [0, --num-samples)"),
        (1 <= args.num_elites <= args.num_samples, "--num-elites must be in [1, --num-samples]"),
        (0 < args.min_std <= args.max_std, "need 0 < --min-std <= --max-std"),
        (
            args.constrained_start >= 0 and args.constrained_final >= 0,
            "--constrained-start and --constrained-final must be >= 0",
        ),
        (0 <= args.tau <= 1, "--tau must be in [0, 1]"),
        (args.num_bins >= 2, "--num-bins must be >= 2"),
        (
            MODEL_SIZES[args.model_size]["latent_dim"] % args.simnorm_dim == 0,
            "--simnorm-dim must divide the latent dim",
        ),
        (
            not (args.finetune or args.eval_only) or args.checkpoint,
            "--finetune and --eval-only need --checkpoint",
        ),
        (not (args.finetune and args.eval_only), "--finetune and --eval-only are exclusive"),
        (args.dist_timeout > 0, "--dist-timeout must be > 0"),
        (args.frame_stack >= 1 and args.video_every >= 1, "--frame-stack and --video-every must be >= 1"),
    ]
    for ok, message in checks:
        if not ok:
            raise ValueError(message)


# ---------------------------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------------------------


def load_checkpoint(
    path: str,
    device,
    args: Args,
    tasks: list[str],
    embedding_dim: int,
    world_size: int = 1,
    vision_feature_dim: int = 0,
) -> dict:
    """A checkpoint that fits this run (one-line ValueError otherwise). latest.pt holds the replay buffer and the
    resume state; step_N.pt only networks, optimizers, scale and counters (enough to finetune or evaluate). A
    resume needs the world size the checkpoint was written with (its replay and RNG states are per rank;
    checkpoints from before torchrun support have none and count as 1); finetuning and evaluation do not."""
    if not Path(path).is_file():
        raise ValueError(f"checkpoint '{path}' does not exist")
    try:
        ckpt = torch.load(path, map_location=device, weights_only=False)
        valid = isinstance(ckpt, dict) and {"config", "agent", "global_step"} <= set(ckpt)
    except Exception:  # unreadable or not a torch file
        valid = False
    if not valid:
        raise ValueError(f"'{path}' is not a newt_multitask checkpoint")
    if ckpt.get("layout") != NET_LAYOUT:
        raise ValueError(f"'{path}' was written by an older newt_multitask.py (other layer layout)")
    # "task_encoder": the --embedding flag's former name; OBS_DEFAULTS: what checkpoints before --obs rgb held
    config = {"embedding": ckpt["config"].get("task_encoder"), **OBS_DEFAULTS, **ckpt["config"]}
    this_run = {**asdict(args), "embedding_dim": embedding_dim, "vision_feature_dim": vision_feature_dim}
    for key in CHECKPOINT_KEYS:
        if key in config and config[key] != this_run[key]:
            flag = key in asdict(args)
            hint = f"; pass --{key.replace('_', '-')} {config[key]}" if flag else ""
            raise ValueError(f"checkpoint has {key}={config[key]!r}, this run {this_run[key]!r}{hint}")
    if not args.finetune and config["tasks"] != tasks:
        raise ValueError(
            f"checkpoint was trained on tasks {config['tasks']}; resume/eval needs the same tasks (use --finetune "
            "for new tasks)"
        )
    if not (args.finetune or args.eval_only) and "buffer" not in ckpt:
        raise ValueError(
            f"'{path}' holds no replay buffer (only latest.pt does); resume from checkpoints/latest.pt, or use it "
            "with --finetune or --eval-only"
        )
    written = ckpt.get("world_size", 1)
    if not (args.finetune or args.eval_only) and written != world_size:
        how = (
            "without torchrun (one process)"
            if written == 1
            else f"with torchrun --nproc-per-node {written} newt_multitask.py ... ({written} processes in all)"
        )
        raise ValueError(
            f"'{path}' was written with world size {written} and this run has world size {world_size}; resume it "
            f"{how}, or use it with --finetune or --eval-only"
        )
    return ckpt


def read_checkpoint(
    args: Args, device, tasks: list[str], embedding_dim: int, dist: Dist, vision_feature_dim: int = 0
) -> dict:
    """load_checkpoint; under torchrun only rank 0 reads the file, and its one-line error or the checkpoint (less
    the per-rank replay and RNG lists, which rank 0 keeps to scatter) reach every rank, so no other machine needs
    the file."""
    if dist.world_size == 1:
        return load_checkpoint(
            args.checkpoint, device, args, tasks, embedding_dim, vision_feature_dim=vision_feature_dim
        )
    ckpt, error = None, None
    if dist.is_main:
        try:  # on the CPU: the objects sent to the other ranks must not name rank 0's GPU
            ckpt = load_checkpoint(
                args.checkpoint, "cpu", args, tasks, embedding_dim, dist.world_size, vision_feature_dim
            )
        except ValueError as exc:
            error = str(exc)
    error = broadcast_object(error, dist)
    if error is not None:
        raise ValueError(error)
    shared = broadcast_object(
        {k: v for k, v in ckpt.items() if k not in PER_RANK_KEYS} if ckpt else None, dist
    )
    return ckpt if dist.is_main else shared


def main(args: Args):
    validate(args)
    dist = init_distributed(args)
    try:
        train(args, dist)
    finally:
        if dist.world_size > 1:
            torch_dist.destroy_process_group()


def train(args: Args, dist: Dist):
    tasks = envs.resolve_tasks(args.suite, args.tasks)
    if args.cudagraphs and dist.world_size > 1:  # the update's collectives cannot be captured
        raise ValueError("--cudagraphs runs in one process; under torchrun use --compile")
    auto = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(auto if args.device == "auto" else args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but CUDA is not available; valid: auto, cpu")
    if device.type == "cuda" and dist.world_size > 1:
        device = torch.device("cuda", dist.local_rank)
    if args.cudagraphs and device.type != "cuda":
        raise ValueError(
            f"--cudagraphs needs CUDA (this run's device is {device.type}); on CPU use --compile"
        )
    torch.set_float32_matmul_precision(args.matmul_precision)
    if args.batch_size % dist.world_size:
        raise ValueError(
            f"--batch-size {args.batch_size} is not divisible by the {dist.world_size} processes (each rank samples "
            "an equal share of the global batch)"
        )
    local_tasks = envs.shard_tasks(
        len(tasks), dist.rank, dist.world_size
    )  # more processes than tasks: one line
    # The task vectors first: a missing optional model fails here, before anything is built, with one line (what
    # the libraries print on the way, e.g. download retries, is dropped then; on success it is passed on).
    captured = io.StringIO()
    with contextlib.redirect_stderr(captured):
        task_emb = envs.task_embeddings(tasks, args.embedding)
    sys.stderr.write(captured.getvalue())
    embedding_dim = int(task_emb.shape[1])
    # --obs rgb: the frozen image encoder next (missing weights: one line, before anything is built)
    vision = load_vision_encoder(args, device)
    vision_feature_dim = 0 if vision is None else vision.feature_dim
    rgb_dim = vision_feature_dim * args.frame_stack  # image-feature columns after the state
    ckpt = None
    if args.checkpoint:
        ckpt = read_checkpoint(args, device, tasks, embedding_dim, dist, vision_feature_dim)
    resume = ckpt is not None and not (args.finetune or args.eval_only)

    # The replay must fit before any env is built or stepped. A resumed run keeps its replay layout even when it
    # extends the budget (the ring then wraps). Under torchrun each rank holds its own envs' share.
    specs = [envs.TASKS[t] for t in tasks]
    n_global = len(tasks) * args.envs_per_task  # the envs a single process steps
    local_lengths = np.repeat([specs[t].episode_length for t in local_tasks], args.envs_per_task).astype(
        np.int64
    )
    obs_dim, action_dim = max(sp.obs_dim for sp in specs), max(sp.action_dim for sp in specs)
    capacity = ckpt["buffer_capacity"] if resume else min(args.buffer_size, max(args.total_timesteps, 1))
    buffer_bytes = replay_bytes(capacity, local_lengths, obs_dim + rgb_dim, action_dim, n_global)
    record_bytes = (obs_dim + rgb_dim + action_dim + 1) * 4  # float32 observation, action, reward
    if not args.eval_only and buffer_bytes > free_memory(device):
        raise ValueError(
            f"the replay buffer needs {buffer_bytes / 1e9:.2f} GB for {capacity:,} transitions but {device} has "
            f"{free_memory(device) / 1e9:.2f} GB free; lower --buffer-size"
        )

    random.seed(args.seed + dist.rank)
    np.random.seed(args.seed + dist.rank)
    torch.manual_seed(args.seed + dist.rank)
    # --obs rgb: every env renders its new observation inside each reset and step (infos["rgb"], "final_rgb")
    shard = dict(rank=dist.rank, world_size=dist.world_size, render_size=envs.RENDER_SIZE if vision else None)
    vec = envs.make_multitask_env(tasks, args.seed, args.envs_per_task, encoder=args.embedding, **shard)
    eval_vec = envs.make_multitask_env(
        tasks, args.seed + EVAL_SEED_OFFSET, args.envs_per_task, encoder=args.embedding, **shard
    )
    n = vec.num_envs
    # Each env's index among all ranks' envs: reset seeds are seed + that index, so every env resets as it would in
    # a single process (whose vector env gives env j the seed + j).
    env_index = np.flatnonzero(np.isin(np.repeat(np.arange(len(tasks)), args.envs_per_task), local_tasks))

    def env_seeds(seed: int) -> list[int]:
        return [seed + int(j) for j in env_index]

    max_len = int(vec.episode_lengths.max())
    learning_starts = 5 * n_global * max_len if args.learning_starts is None else args.learning_starts
    eval_every = 20 * 500 * n_global if args.eval_every is None else args.eval_every
    save_every = args.save_every or (5 * eval_every if eval_every else args.total_timesteps or 1)

    if args.run_dir:
        run_dir = Path(args.run_dir)
    elif resume or args.eval_only:
        run_dir = Path(args.checkpoint).resolve().parent.parent
    else:
        label = (
            args.suite if args.tasks is None else "-".join(tasks) if len(tasks) <= 2 else f"{len(tasks)}tasks"
        )
        run_dir = Path("runs") / f"{args.exp_name}__{label}__{args.seed}__{int(time.time())}"
    run_dir = Path(broadcast_object(str(run_dir), dist))  # rank 0's clock names it
    if dist.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)

    agent = Agent(args, vec, device, dist, rgb_dim)
    observer = Observer(device, vision, n, args.frame_stack)
    eval_observer = Observer(device, vision, eval_vec.num_envs, args.frame_stack)
    if ckpt is not None:
        try:
            agent.load_state_dict(ckpt["agent"], weights_only=args.finetune)
        except RuntimeError as exc:
            raise ValueError(
                f"checkpoint networks do not fit this configuration ({str(exc).splitlines()[0]})"
            ) from None
    broadcast_state(agent.tensors(), dist)  # each rank initialised from its own seed; rank 0's weights win
    num_params = sum(p.numel() for p in agent.model.parameters() if p.requires_grad)
    log = print if dist.is_main else lambda *_: None  # other ranks print only errors
    log(
        f"newt: {len(tasks)} tasks, {n_global} envs, model {args.model_size} ({num_params / 1e6:.2f}M params), "
        f"device {device}, run dir {run_dir}"
    )
    if dist.world_size > 1:
        log(
            f"torchrun: {dist.world_size} processes, {n} envs on rank 0 (task i on rank i mod {dist.world_size}), "
            f"{args.batch_size // dist.world_size} of every {args.batch_size} windows from each rank's replay"
        )
    log(f"task embedding: {args.embedding} ({embedding_dim}-d)")
    if vision is not None:
        log(
            f"observations: rgb: state ({obs_dim} of {envs.MAX_OBS_DIM} dims) + {args.frame_stack} x "
            f"{vision_feature_dim}-d CLS features of {vision.name} ({vision.num_parameters:,} params, frozen) on "
            f"{device}, {envs.RENDER_SIZE}x{envs.RENDER_SIZE} frames encoded once per env step"
        )
    tb_video = args.capture_video and tensorboard_video_available()
    if args.capture_video and not tb_video:
        log(
            "--capture-video: MP4 files only; TensorBoard's add_video needs moviepy 1.x (pip install "
            "moviepy==1.0.3)"
        )
    if not args.eval_only:
        held = f": {capacity:,} transitions"
        if dist.world_size > 1:  # each rank sizes and checks its own
            held = (
                f" per rank: {capacity * n // n_global:,} of {capacity:,} transitions on rank 0 ({n} of "
                f"{n_global} envs)"
            )
        log(
            f"replay{held}, {buffer_bytes:,} bytes ({buffer_bytes / 1e9:.2f} GB) on {device}; observations stored "
            f"at {obs_dim} of {envs.MAX_OBS_DIM} dims, actions at {action_dim} of {envs.MAX_ACTION_DIM}; "
            f"sampling {args.sampling}; {record_bytes:,} bytes per transition ({obs_dim + rgb_dim} observation "
            f"floats{f', {rgb_dim} of them image features' if rgb_dim else ''})"
        )

    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    writer = eval_log = None
    if dist.is_main:  # rank 0 alone writes files
        meta = run_metadata(args, device, tasks)
        meta.update(
            learning_starts=learning_starts,
            eval_every=eval_every,
            save_every=save_every,
            num_params=num_params,
            embedding_dim=embedding_dim,
            buffer_capacity=capacity,
            buffer_bytes=buffer_bytes,
            world_size=dist.world_size,
            bytes_per_transition=record_bytes,
            vision_model_name=None if vision is None else vision.name,
            vision_num_parameters=None if vision is None else vision.num_parameters,
            vision_feature_dim=None if vision is None else vision_feature_dim,
        )
        if not args.eval_only:
            (run_dir / "config.json").write_text(json.dumps(meta, indent=2, default=str))
        if args.track:
            try:
                import wandb
            except ImportError:
                raise ValueError("--track needs Weights & Biases: pip install wandb") from None
            wandb.init(project=args.wandb_project, config=meta, name=run_dir.name, sync_tensorboard=True)
        writer = SummaryWriter(str(run_dir))
        eval_log = CsvLog(
            run_dir / "eval.csv",
            ["step", "wallclock_s", "task", "suite", "episode_return", "score", "success"],
        )
    start_time = time.time()
    global_step, num_updates, utd_tokens, wallclock_offset = 0, 0, 0.0, 0.0
    if resume:
        global_step, num_updates = ckpt["global_step"], ckpt["num_updates"]
        utd_tokens, wallclock_offset = ckpt["utd_tokens"], ckpt["wallclock_s"]

    def write_videos(step: int, videos: dict[str, bytes]):
        """runs/<run>/videos/<task>/step_N.mp4 (rank 0), and each to TensorBoard (a GIF, when moviepy allows) and
        wandb (the MP4) when they are on."""
        for name in [t for t in tasks if t in videos]:
            path = run_dir / "videos" / name / f"step_{step}.mp4"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(videos[name])
            if tb_video:
                import imageio

                frames = np.stack(imageio.mimread(str(path), format="FFMPEG", memtest=False))
                writer.add_video(f"videos/{name}", frames.transpose(0, 3, 1, 2)[None], step, fps=VIDEO_FPS)
            if args.track:
                import wandb

                wandb.log({f"videos/{name}": wandb.Video(str(path), format="mp4")})

    evaluations = 0

    def run_eval(step: int) -> float:
        """Every rank evaluates its own tasks; rank 0 writes all rows in task-list order and returns the average
        score over all tasks (NaN on the other ranks). With --capture-video (every --video-every-th evaluation)
        each rank records and encodes its own tasks' videos and rank 0 writes the gathered MP4s."""
        nonlocal evaluations
        videos = {} if args.capture_video and evaluations % args.video_every == 0 else None
        evaluations += 1
        seed = args.seed + EVAL_SEED_OFFSET + step
        rows = evaluate(
            agent,
            eval_vec,
            args.eval_episodes,
            env_seeds(seed),
            step,
            args.mpc and step > 0,
            eval_observer,
            videos,
        )
        gathered = gather_object((rows, videos), dist)
        if not dist.is_main:
            return float("nan")
        rows = sorted((r for part, _ in gathered for r in part), key=lambda r: tasks.index(r["task"]))
        if videos is not None:
            write_videos(step, {name: mp4 for _, part in gathered for name, mp4 in part.items()})
        wall = wallclock_offset + time.time() - start_time
        for r in rows:
            eval_log.write(
                [
                    step,
                    f"{wall:.1f}",
                    r["task"],
                    r["suite"],
                    fmt(r["episode_return"]),
                    fmt(r["score"]),
                    fmt(r["success"]),
                ]
            )
            writer.add_scalar(f"eval/score/{r['task']}", r["score"], step)
            writer.add_scalar(f"eval/return/{r['task']}", r["episode_return"], step)
        for suite in sorted({r["suite"] for r in rows}):
            writer.add_scalar(
                f"eval/suite_score/{suite}", np.mean([r["score"] for r in rows if r["suite"] == suite]), step
            )
        avg = float(np.mean([r["score"] for r in rows]))
        writer.add_scalar("eval/avg_score", avg, step)
        return avg

    if args.eval_only:
        avg = run_eval(ckpt["global_step"])
        log(f"final: step={ckpt['global_step']} avg_score={avg:.3f}")
        return

    buffer = EpisodeReplay(
        capacity,
        vec.task_ids,
        vec.episode_lengths,
        obs_dim,
        action_dim,
        args.horizon,
        device,
        args.sampling,
        total_envs=n_global,
        feature_dim=rgb_dim,
    )
    train_scores = deque(maxlen=max(n, 10))  # this rank's (rank 0's in the progress bar)
    if resume:
        if dist.world_size == 1:
            mine = {k: ckpt[k] for k in PER_RANK_KEYS}
        else:  # rank 0 read the file: each rank gets its own replay and RNG states
            mine = scatter_object(
                [{k: ckpt[k][r] for k in PER_RANK_KEYS} for r in range(dist.world_size)]
                if dist.is_main
                else None,
                dist,
            )
        try:
            buffer.load_state_dict(mine["buffer"])
        except (ValueError, RuntimeError) as exc:
            raise ValueError(str(exc).splitlines()[0]) from None
        if dist.is_main:
            train_scores.extend(ckpt["train_scores"])
        set_rng_state(mine["rng"])
        del mine
    train_log = None
    if dist.is_main:
        train_log = CsvLog(
            run_dir / "train.csv", ["step", "wallclock_s", "sps", "avg_score", *TRAIN_METRICS, *REPR_METRICS]
        )
    # The probe: every task's states, held by rank 0 (the metrics are computed there); `probe_drawn` on every rank.
    probe = ckpt.get("probe") if resume else None
    probe_drawn = probe is not None
    probe = None if probe is None or not dist.is_main else tuple(x.to(device) for x in probe)

    def run_repr(step: int):
        """Draw the probe once (first evaluation past seeding with data for every task: each rank draws its own
        tasks' states, rank 0 gathers them in task order), then log its metrics (rank 0)."""
        nonlocal probe, probe_drawn
        if not probe_drawn and step >= learning_starts:
            local = draw_probe(buffer, vec.task_ids, args.probe_size, args.seed + EVAL_SEED_OFFSET)
            probe_drawn = all_ranks(local is not None, dist)
            if probe_drawn:
                parts = gather_object(tuple(x.cpu() for x in local), dist)
                if dist.is_main:
                    obs, task = (torch.cat(xs) for xs in zip(*parts, strict=True))
                    order = torch.argsort(task, stable=True)  # a single process's order: task by task
                    probe = (obs[order].to(device), task[order].to(device))
        if not (probe_drawn and dist.is_main):
            return
        values, _ = probe_metrics(agent.model, *probe)
        for k, v in values.items():
            writer.add_scalar(f"repr/{k}", v, step)
        wall = wallclock_offset + time.time() - start_time
        train_log.write(
            [step, f"{wall:.1f}", "", "", *[""] * len(TRAIN_METRICS), *[fmt(values[k]) for k in REPR_METRICS]]
        )

    def checkpoint(step: int):
        """step_N.pt: networks, optimizers, scale and counters; latest.pt adds what a resume needs (the replay).
        Under torchrun every rank's replay and RNG states are gathered to rank 0, which writes both files."""
        rank_states = None
        if dist.world_size > 1:
            rank_states = gather_object(
                {"buffer": buffer.state_dict(), "rng": rng_state(all_devices=False)}, dist
            )
        if not dist.is_main:
            return
        state = {
            "config": {
                **asdict(args),
                "tasks": tasks,
                "embedding_dim": embedding_dim,
                "vision_feature_dim": vision_feature_dim,
            },
            "layout": NET_LAYOUT,
            "world_size": dist.world_size,
            "global_step": step,
            "num_updates": num_updates,
            "utd_tokens": utd_tokens,
            "wallclock_s": wallclock_offset + time.time() - start_time,
        }
        resume_state = {
            "rng": rng_state(),
            "buffer_capacity": capacity,
            "train_scores": list(train_scores),
            "probe": None if probe is None else tuple(x.cpu() for x in probe),
        }
        step_state, latest_state = checkpoint_states(agent, buffer, state, resume_state, rank_states)
        save_checkpoint(run_dir / "checkpoints" / f"step_{step}.pt", step_state)
        save_checkpoint(run_dir / "checkpoints" / "latest.pt", latest_state)

    last_avg, last_eval_step = (float("nan"), -1) if resume else (run_eval(global_step), global_step)
    obs, infos = vec.reset(seed=env_seeds(args.seed + global_step))
    obs_t = observer.reset(obs, infos)
    buffer.start(obs_t)
    task = torch.as_tensor(vec.task_ids, device=device)
    masks = vec.action_masks[vec.task_ids]
    prev_mean = torch.zeros(n, args.horizon, envs.MAX_ACTION_DIM, device=device)
    is_first = torch.ones(n, dtype=torch.bool, device=device)
    pi_weight = torch.zeros((), device=device)
    metrics, next_log = None, (global_step // args.log_every + 1) * args.log_every
    next_eval = (global_step // eval_every + 1) * eval_every if eval_every else None
    next_save = (global_step // save_every + 1) * save_every
    # Updates start when every rank's replay holds a window (asked of the ranks until it does: readiness never
    # reverts), so all ranks update at the same vector steps.
    all_ready = False
    sps_step, sps_time = global_step, time.time()
    bar = tqdm(
        total=args.total_timesteps,
        initial=global_step,
        unit="step",
        dynamic_ncols=True,
        disable=not dist.is_main,
    )
    while global_step < args.total_timesteps:
        if global_step < learning_starts and not args.finetune:
            actions = np.random.uniform(-1, 1, (n, envs.MAX_ACTION_DIM)).astype(np.float32)
        else:
            pi_weight.fill_(agent.pi_weight(global_step))
            use_plan = args.mpc and global_step >= learning_starts
            action, prev_mean = agent.act(obs_t, task, prev_mean, is_first, pi_weight, True, use_plan)
            actions = action.cpu().numpy()
        next_obs, rewards, term, trunc, infos = vec.step(actions)
        done = term | trunc
        next_t, last_t = observer.step(next_obs, infos, done)  # last: the final observation where done
        buffer.add(last_t, actions * masks, rewards, done, next_t)
        for i in np.flatnonzero(done):
            train_scores.append(float(infos["final_info"]["score"][i]))
        is_first = torch.as_tensor(done, device=device)
        obs_t = next_t
        global_step += n_global
        bar.update(n_global)

        if global_step >= learning_starts:
            all_ready = all_ready or all_ranks(buffer.ready, dist)
            if all_ready:
                utd_tokens += n_global * args.utd
                for _ in range(int(utd_tokens)):
                    metrics = agent.update(*buffer.sample(args.batch_size // dist.world_size))
                    num_updates += 1
                utd_tokens -= int(utd_tokens)

        if global_step >= next_log:
            next_log += args.log_every
            values = mean_over_ranks(metrics, dist) if metrics is not None else {}
            if dist.is_main:
                sps = (global_step - sps_step) / max(time.time() - sps_time, 1e-9)
                sps_step, sps_time = global_step, time.time()
                avg_score = float(np.mean(train_scores)) if train_scores else float("nan")
                writer.add_scalar("charts/sps", sps, global_step)
                writer.add_scalar("charts/avg_score", avg_score, global_step)
                writer.add_scalar("charts/num_updates", num_updates, global_step)
                for k, v in values.items():
                    writer.add_scalar(
                        f"charts/{k}" if k in ("q_mean", "pi_scale", "pi_entropy") else f"losses/{k}",
                        v,
                        global_step,
                    )
                train_log.write(
                    [
                        global_step,
                        f"{wallclock_offset + time.time() - start_time:.1f}",
                        f"{sps:.1f}",
                        fmt(avg_score),
                        *[fmt(values.get(k)) for k in TRAIN_METRICS],
                        *[""] * len(REPR_METRICS),
                    ]
                )
                bar.set_postfix(sps=f"{sps:.0f}", score=f"{last_avg:.3f}")
        if next_eval is not None and global_step >= next_eval:
            next_eval += eval_every
            last_avg, last_eval_step = run_eval(global_step), global_step
            run_repr(global_step)
            bar.set_postfix(score=f"{last_avg:.3f}")
        if global_step >= next_save and global_step < args.total_timesteps:
            next_save += save_every
            checkpoint(global_step)
    bar.close()
    if last_eval_step != global_step:
        last_avg = run_eval(global_step)
        run_repr(global_step)
    if args.save_features and probe is not None:  # rank 0
        z = probe_metrics(agent.model, *probe)[1]
        np.savez(
            run_dir / "features.npz",
            z=z.float().cpu().numpy(),
            task_ids=probe[1].cpu().numpy().astype(np.int64),
            task_names=np.array(tasks, dtype=str),
        )
    checkpoint(global_step)
    if dist.world_size > 1:
        if not weights_identical(agent.tensors(), dist):
            raise ValueError(
                f"the {dist.world_size} ranks' network weights diverged (compared with rank 0's)"
            )
        log(f"weights identical on all {dist.world_size} ranks")
    if writer is not None:
        writer.close()
    vec.close()
    eval_vec.close()
    log(f"final: step={global_step} avg_score={last_avg:.3f}")


if __name__ == "__main__":
    cli_args = parse_args()
    try:
        main(cli_args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
