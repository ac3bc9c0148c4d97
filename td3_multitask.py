"""Encoder-free multitask TD3: the "no predictive representation" ablation of multitask MR.Q on MMBench.

TD3 (Fujimoto, van Hoof & Meger, 2018, "Addressing Function Approximation Error in Actor-Critic Methods")
learns a deterministic policy pi(s, e) and an ensemble of critics Q_i(s, e, a) directly on the raw
zero-padded state s (128 dims) concatenated with the frozen task embedding e (MMBench's own 512-d vector of
the task by default, so the input is the paper's "512 + d_obs"). It is multitask MR.Q (Fujimoto et al., 2025;
multitask port johanobandoc/ScaleMRL) with the encoder, the state-action embedding and the model head removed:
the critics see [s, e, a] where MR.Q's see zsa, the actor sees [s, e] where MR.Q's sees [zs, e]. Everything else
follows MR.Q's `mmbench` preset and mrq_multitask.py (the same ensemble member rule, replay layout, metric code
and flags), so a row of this script's eval.csv can be read next to a row of mrq_multitask.py's.

Losses, for a replay window s_0, a_0, r_0..r_{H-1}, s_H of one episode of task k (discount g = gamma_k):
    a'  = clip(tanh(pi_targ(s_H, e)) + clip(eps, -c, c), -1, 1) * mask_k,   eps ~ N(0, sigma_targ^2)
    y   = sum_{t<H} g^t alive_t r_t + alive_H g^H min(Q_targ_i, Q_targ_j)(s_H, e, a'),  {i, j} ~ 2 random members
          (alive_t = prod_{u<t} (1 - terminated_u); MMBench never terminates, so alive = 1 there)
    L_Q = mean_i CE(Q_i(s_0, e, a_0 * mask_k), twohot(symlog y))   (or mean_i (Q_i - y)^2 with --no-distributional)
    a   = tanh(pre) * mask_k,  pre = pi(s_0, e)
    L_pi = -mean( mean(Q_i, Q_j)(s_0, e, a) / S ) + w_pre * mean_valid(pre^2),  S = RunningScale of Q (P95 - P5, min 1)
Only the two drawn members are evaluated, for the target and for the actor (both members when num_q = 2), as
MR.Q does. Every `policy_delay` critic updates the actor takes one step and the targets move by Polyak averaging,
theta_targ <- theta_targ + tau (theta - theta_targ). Acting: a = clip(tanh(pi(s, e)) + N(0, sigma_expl^2), -1, 1)
* mask_k while training, tanh(pi(s, e)) * mask_k in evaluation; uniform random (unmasked) actions while seeding.

Defaults and where they come from (ScaleMRL = MR.Q's `mmbench` preset, johanobandoc/ScaleMRL `tdmpc2/config.py`):

| hyperparameter | value | source / reason |
|---|---|---|
| task embedding | `mmbench`: MMBench's fixed 512-d CLIP text vector of each task | Newt / ScaleMRL (`--embedding minilm` for tasks without one) |
| batch size | 1024 | ScaleMRL |
| optimizer, lr, weight decay | AdamW, 3e-4, 1e-4 (actor and critic) | ScaleMRL value/policy optimizers |
| discount | per task from envs.py (0.99 for 500-step tasks, 0.95 for 100-step) | ScaleMRL / MMBench |
| multi-step return H | 5 | ScaleMRL Q horizon (README passes horizon=5) |
| replay sampling | one stored episode uniformly, then a window start uniformly inside it (`--sampling episodes`) | torchrl's SliceSampler in Newt / ScaleMRL: a task's share is proportional to 1/episode length; `--sampling windows` draws every window alike |
| replay capacity | min(total timesteps, 10M) env steps over all envs, at least one longest episode per env | ScaleMRL (10M) |
| critic | distributional, 101-bin two-hot on symlog in [-10, 10], soft CE; decode symexp(E[bin]) | ScaleMRL default (`--no-distributional`: scalar critic, MSE as in TD3) |
| ensemble size | from model size: small 3, base 5, large 5, xlarge 7 | ScaleMRL / Newt size table |
| target Q / policy Q | min / mean of 2 random members (fresh each update; both when num_q = 2) | ScaleMRL and mrq_multitask.py (TD3's clipped double Q for an ensemble) |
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
| evaluation | every 10,000 x num_envs env steps, 2 episodes per task, deterministic | Newt / ScaleMRL trainer |
| float32 matmuls | `--matmul-precision highest` (exact fp32; `high` allows TF32) | as mrq_multitask.py |
| fast path | off: eager float32 (`--compile`, `--cudagraphs`, `--bf16` below) | the references run eager float32 |

Model sizes. The actor and every critic member keep the depth of MR.Q's policy and Q networks (two hidden
layers); one width per size is used for both. It is the multiple of 32 whose total (actor + critic ensemble)
is closest to MR.Q's total (encoder + za + zsa + model head + Q ensemble + policy, Newt's size table) with the
default 512-d MMBench embedding. Both counts are printed at start (MR.Q's is computed from its architecture).

| size | hidden width x layers | members | TD3 params (mmbench) | MR.Q params (mmbench) |
|---|---|---|---|---|
| small | 352 x 2 | 3 | 1.53M | 1.53M |
| base | 640 x 2 | 5 | 5.32M | 5.23M |
| large | 1280 x 2 | 5 | 15.56M | 15.45M |
| xlarge | 2560 x 2 | 7 | 67.80M | 67.07M |

Replay buffer. One device buffer for all envs, a ring per env, as mrq_multitask.py's: every step is one record
(s_t, a_t * mask_k, r_t, terminated_t) and the last observation of an episode gets a record of its own, so no
observation is stored twice. Observations are kept at the mixture's widest native observation and actions at
its widest action (zero-padded to 128 / 16 when sampled); flags are bytes. A window start is valid when its H
steps and the next observation lie in one episode (after a termination also the last H - 1 starts: the alive
mask covers the rest). For episode sampling each stored episode (the one still being collected included, with
the windows it has so far) keeps the number of its valid starts at its first one; an int32 cumulative sum over
these marks (computed once per env step, for all of that step's updates) draws the episode, a uniform offset
the start. The buffer's size in bytes (21 DMControl envs at 10M steps: 3.71e9 bytes; 370 per record) and its
device are printed at start, and a buffer that does not fit in 90% of the device's free memory is refused before
any env is built.

Pixels (`--obs rgb`; default `--obs state`, whose runs are unchanged). Newt trains MMBench's rgb tasks on a frozen
DINOv2 (`facebook/dinov2-base`, the CLS token of a 224 x 224 frame, 768-d) and feeds those features *beside* the
state: its encoder's input is [s, e, f] (nicklashansen/newt `tdmpc2/common/world_model.py` encode() and
`common/layers.py` enc(): state + task_dim + rgb width). TD3 has no encoder, so its networks take that same
input: the actor sees [s, f, e] and every critic [s, f, e, a], with s the padded state (128), f the features of
the last `--frame-stack` frames (Newt stacks features, envs.FeatureStack; default 1) and e the task embedding
(the order inside the first layer's input is immaterial to an MLP). The widths of the size table stay; only the
first layers grow (768 x (hidden + ensemble x hidden) more weights), and the MR.Q count printed beside ours adds
the same 768 inputs to its encoder. Each vector env renders every step (`render_size=224`); this step's frames
(infos["rgb"], the next observations) and the finished episodes' last frames (infos["final_rgb"], the true last
observations for the bootstrap target) are encoded in one batch per env step on the training device, without
gradients (float32 as in Newt; `--vision-bf16` runs it under bf16 autocast on CUDA). The encoder is `envs.VisionEncoder`: weights from
`--vision-model` (a folder with config.json and the weights, or a name in the local Hugging Face cache), never
downloaded; missing ones stop the run before anything starts, in one line (exit 2). The replay buffer stores
the features, not pixels: a record's observation is the mixture's widest native state + 768 x frame-stack
floats (21 DMControl tasks: 370 bytes a record for state, 370 + 3,072 = 3,442 for rgb; the buffer line prints
the record size). config.json records the vision model, its parameter count and feature dimension; a
checkpoint loads only into a run with the same `--obs`, `--frame-stack` and feature dimension. Under torchrun
each rank renders and encodes its own envs (one encoder per rank).

Videos (`--capture-video`, every `--video-every` k-th evaluation, the first included). The first evaluation
episode of every task is recorded: the frames the policy acted on, from the reset frame to the frame before the
last step, so a video has exactly the episode's length in frames (224 x 224, 15 fps). `--obs rgb` records its
observation frames; a state run renders only those recorded episodes (on demand), so it pays nothing otherwise.
Files: runs/<run>/videos/<task>/step_N.mp4 (envs.write_video, H.264); TensorBoard `videos/<task>` when
SummaryWriter.add_video can run (it needs moviepy 1.x: `pip install moviepy==1.0.3` adds only moviepy, decorator
4.4.2 and proglog and keeps every pin; a line at start says when it is missing) and wandb `videos/<task>` under
`--track`. Under torchrun each rank records its own tasks, encodes their MP4s (a few hundred kB each) and
sends the bytes to rank 0, which alone writes files and logs (so every task gets its video; no frames cross
processes).

Runs. A resume (`--checkpoint .../latest.pt`, same tasks, sizes, horizon, envs per task and buffer) restores
networks, optimizers, RunningScale, counters, RNG states and the replay buffer, so it continues the same run;
only the envs restart their episodes (their states are not saved) and the interrupted episodes end at their last
stored step. Only `latest.pt` carries the buffer; the periodic `step_N.pt` hold networks, optimizers, scale,
counters, RNG states and the probe set. `--finetune` loads the four networks only (task embeddings are inputs, so
new tasks need no new weights) and starts a fresh run with fresh optimizers, buffer and seeding phase.
`--eval-only` evaluates the checkpoint's policy on the given tasks (any tasks) in a new run dir. Both work from
either file. A checkpoint made with another encoder or embedding size is refused.

Representation metrics (the functions of mrq_multitask.py). At the first evaluation after seeding,
`--probe-size` stored states per task are drawn from the buffer once and kept (checkpoints hold them). Each
evaluation then adds one train.csv row (and TensorBoard `repr/*`) with srank / pca95 of `input` = [s, e] and
`critic_hidden` (member 0's last hidden layer on [s, e, pi(s, e)]), and the dormant fractions (tau 0 and 0.025)
of the actor's and the critic's hidden units. `--save-features` writes those features with their task ids to
features.npz at the end.

Several GPUs. The script runs data-parallel under torchrun (without WORLD_SIZE it is one process as before):
    torchrun --nproc-per-node 4 td3_multitask.py --suite dmcontrol --model-size large --utd 2
    torchrun --nnodes 2 --nproc-per-node 8 --rdzv-backend c10d --rdzv-endpoint HOST:29500 td3_multitask.py --suite dmcontrol
One process per device (LOCAL_RANK picks the GPU; NCCL on CUDA, gloo on CPU, `--dist-timeout` on every
collective). Task i runs on rank i mod world size, in train and eval envs, and each rank keeps the replay of its
own envs (the single-process rings, so the buffer splits across ranks); every count (`--utd`, learning starts,
eval / save / log intervals, total timesteps) is of all ranks' env steps, so all ranks update at the same steps.
Weights start as rank 0's (broadcast) and stay identical: `--batch-size` is the global batch, each rank samples
batch / world windows from its own buffer (so each rank's tasks get 1/world of every batch, as in Newt's
multi-GPU trainer, rather than the share a single buffer gives them), and the gradients of the critic, and of the
actor on its (delayed) steps, are averaged in one flat all-reduce each. The update reads two batch statistics,
both over the global batch (one all-gather): the P5 / P95 of Q for the RunningScale and the number of real
action dims that normalises the pre-activation penalty. The two critic members come from a generator seeded
from --seed, the same on every rank. Seeds are --seed + rank (torch, numpy, python); each env keeps its
single-process seed. Rank 0 alone writes files and prints; each rank evaluates its own tasks and rank 0 writes
all rows (and the representation metrics over every rank's probe states); train metrics are the mean over
ranks. step_N.pt holds rank 0's networks, optimizers, scale and counters and "world_size"; latest.pt adds the
replay buffers and RNG states as lists indexed by rank. A resume needs the same world size (only rank 0 reads
the file); `--finetune` and `--eval-only` take a distributed checkpoint in a single process or under torchrun.
At the end the ranks check that their weights are bit-identical ("weights identical on all N ranks").

The fast path (all off by default; a run without them is the eager float32 run). `--compile` torch.compiles the
whole update, one function per variant (critic step; critic step + actor step + target update): the forwards and
losses, zero_grad, backward (dynamo breaks the graph there, LeanRL's recipe), the gradient all-reduce (under
torchrun, outside the graph), the critic's gradient clip, the fused AdamW steps (which run as their own fused
kernels), the in-place RunningScale update and the Polyak averaging (`torch._foreach_lerp_`); acting is
compiled too, with static shapes. `--cudagraphs` (CUDA, a single process; torchrun is refused) replays that same
update, compiled or not, and acting as CUDA graphs (CudaGraphed): one graph per variant and per acting shape
and mode (training and evaluation envs, explore or not), each after 3 eager warm-up calls on a side stream; the
optimizers are capturable, every piece of state is updated in place, nothing inside syncs with the host (the
P5 / P95 of the RunningScale come from a sort with host-side indices instead of torch.quantile; the numbers are
the same) and the two critic members are drawn from the agent's generator just before the step and passed in,
so every path draws the same members. `--bf16` runs the networks' forward passes under bf16 autocast (update
and acting, CPU or CUDA); weights, gradients, optimizer state and losses stay float32. Each env step's
observations go to the device once, for acting and for the replay buffer (on CUDA through a pinned host buffer
and a non-blocking copy); replay and sampling stay on the training device and sample without host syncs.

UTD is counted over all envs, so a single-task run gets only 0.075 updates per env step (1,312 updates in
20k steps; cartpole-balance scored 0.38 there). The learning check (tests/test_td3.py, marker slow) therefore
uses `--utd 0.5 --batch-size 128`, which draws about as many samples per env step as the preset (64 vs 77).

Usage:
    python td3_multitask.py --suite dmcontrol --model-size base
    python td3_multitask.py --tasks cartpole-balance --total-timesteps 20000
    python td3_multitask.py --checkpoint runs/RUN/checkpoints/latest.pt --suite dmcontrol           # resume
    python td3_multitask.py --checkpoint CKPT --finetune --tasks walker-run-backward               # finetune
    python td3_multitask.py --checkpoint CKPT --eval-only --suite dmcontrol                         # evaluate
    python td3_multitask.py --suite dmcontrol --obs rgb --capture-video --video-every 5            # pixels
    python td3_multitask.py --suite dmcontrol --compile --cudagraphs                               # fast path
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
    """env steps (over all envs) of uniform random actions before the first update (default: 5 x num_envs x
    longest episode; at least num_envs x (q_horizon + 2), so that every ring holds a full window)"""
    batch_size: int = 1024
    """replay windows per gradient update"""
    buffer_size: int | None = None
    """replay capacity in env steps over all envs (default: min(total timesteps, 10M), at least one longest
    episode per env)"""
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
    """torch.compile the whole update (forward, losses, backward, gradient clip, optimizer steps, target and scale
    updates) and acting"""
    cudagraphs: bool = False
    """replay the update and acting as CUDA graphs (CUDA, one process; with or without --compile)"""
    bf16: bool = False
    """bf16 autocast around the networks' forward passes in update and acting (weights, optimizer state and
    gradients stay float32)"""
    matmul_precision: Literal["highest", "high", "medium"] = "highest"
    """float32 matmul precision: highest = exact fp32; high/medium allow TF32 on CUDA, medium bf16 on CPU"""
    probe_size: int = 256
    """probe states per task (drawn once from the replay buffer) for the representation metrics"""
    save_features: bool = False
    """write the probe features with their task ids to <run_dir>/features.npz at the end of the run"""
    dist_timeout: float = 600.0
    """seconds a process waits for the others in a collective before the whole job fails (torchrun only)"""
    obs: Literal["state", "rgb"] = "state"
    """network observation: the padded state; or (rgb) the padded state and the frozen DINOv2 features of a
    224 x 224 frame, as Newt's encoder input (module docstring)"""
    vision_model: str = envs.VISION_MODEL
    """--obs rgb: a folder holding config.json and the weights, or a model name in the local Hugging Face
    cache (never downloaded)"""
    frame_stack: int = 1
    """--obs rgb: feature vectors of the last k frames per observation (Newt stacks features; Newt's default 1)"""
    vision_bf16: bool = False
    """--obs rgb: run the frozen encoder under bf16 autocast (CUDA only; Newt runs it in float32; features stored
    as float32)"""
    capture_video: bool = False
    """MP4 of the first evaluation episode of every task, runs/<run>/videos/<task>/step_N.mp4 (and TensorBoard
    / wandb videos when they are on)"""
    video_every: int = 1
    """with --capture-video: record every k-th evaluation (the first is always recorded)"""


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


def parse_args(argv: list[str] | None = None) -> Args:
    """tyro, with a one-line error for a bad choice (tyro's own message is a multi-line box)."""
    argv = sys.argv[1:] if argv is None else argv
    pre = argparse.ArgumentParser(add_help=False)
    choices = {
        f"--{name.replace('_', '-')}": [str(c) for c in typing.get_args(hint)]
        for name, hint in typing.get_type_hints(Args).items()
        if typing.get_origin(hint) is Literal
    }
    for flag in choices:
        pre.add_argument(flag)
    known, _ = pre.parse_known_args(argv)
    for flag, valid in choices.items():
        value = getattr(known, flag[2:].replace("-", "_"))
        if value is not None and value not in valid:
            fail(f"invalid {flag} '{value}'; valid: {', '.join(valid)}")
    return tyro_cli(argv)


def fail(message: str) -> typing.NoReturn:
    print(f"{Path(__file__).name}: error: {message}", file=sys.stderr)
    sys.exit(2)


# Encoder-free widths matched to MR.Q's parameter count (module docstring); num_q is MR.Q's ensemble size.
MODEL_SIZES = {
    "small": dict(hidden_dim=352, num_layers=2, num_q=3),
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
Q_SCALE_QUANTILES = (0.05, 0.95)  # RunningScale's spread: P95 - P5 of the batch's Q
EVAL_SEED_OFFSET = 10_000  # evaluation at step N resets its envs with seed + 10,000 + N (as mrq_multitask.py)
DEFAULT_BUFFER_STEPS = 10_000_000
RENDER_SIZE = envs.RENDER_SIZE  # 224 x 224 frames, MMBench's rgb observations (and the videos)
VIDEO_FPS = 15
FREE_MEMORY_SHARE = 0.9  # of the device's free memory the buffer may take (the rest: networks, batches)


def mrq_param_count(size: str, task_dim: int, num_bins: int = NUM_BINS, feature_dim: int = 0) -> int:
    """Parameters of ScaleMRL's MR.Q at `size` (online networks; LayerNorms affine as in Newt's NormedLinear);
    `feature_dim` image features join its encoder's input under --obs rgb, as in Newt."""
    c = MRQ_SIZES[size]

    def linear(i, o):
        return i * o + o

    def mlp(i, hidden, o):  # NormedLinear hidden layers (Linear + affine LayerNorm), plain Linear output
        return sum(linear(a, b) + 2 * b for a, b in zip([i, *hidden[:-1]], hidden, strict=True)) + linear(
            hidden[-1], o
        )

    e, m, z = c["enc_dim"], c["mlp_dim"], c["latent_dim"]
    encoder = mlp(envs.MAX_OBS_DIM + feature_dim + task_dim, [e] * max(c["num_enc_layers"] - 1, 1), z) + 2 * z
    za = linear(envs.MAX_ACTION_DIM, MRQ_ZA_DIM)
    zsa = mlp(z + MRQ_ZA_DIM, [m, m], z)
    head = linear(
        z, 1 + z + num_bins
    )  # done, next zs, reward logits (mrq_multitask.py keeps the done output)
    q_ensemble = c["num_q"] * mlp(z, [m, m], num_bins)
    policy = mlp(z + task_dim, [m, m], envs.MAX_ACTION_DIM)
    return encoder + za + zsa + head + q_ensemble + policy


# ----------------------------------------------------------------------------------------------------------
# Several processes (torchrun): the few collectives of data-parallel training
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Dist:
    """This process's place in a torchrun job; Dist() (rank 0 of 1, no group) without torchrun."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    group: typing.Any = None
    """gloo process group for the object collectives (rows, checkpoints); None in a single process"""

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def env_world_size() -> int:
    """The number of processes torchrun started (1 without torchrun), known before any process group exists."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def init_distributed(args: Args) -> Dist:
    """Join the torchrun job (NCCL on CUDA, gloo on CPU; LOCAL_RANK picks the GPU); Dist() without torchrun."""
    if env_world_size() == 1:
        return Dist()
    local_rank = int(os.environ["LOCAL_RANK"])
    cuda = args.device != "cpu" and torch.cuda.is_available()
    if cuda:
        torch.cuda.set_device(local_rank)
    timeout = timedelta(seconds=args.dist_timeout)  # a hung rank fails the job instead of blocking it forever
    tdist.init_process_group(backend="nccl" if cuda else "gloo", timeout=timeout)
    group = tdist.new_group(backend="gloo", timeout=timeout) if cuda else tdist.group.WORLD
    return Dist(tdist.get_rank(), tdist.get_world_size(), local_rank, group)


def average_gradients(params: list[torch.Tensor], dist: Dist) -> None:
    """Mean of the ranks' gradients in place: one flat all-reduce (a missing gradient counts as zeros)."""
    if dist.world_size > 1:
        _all_reduce_gradients(params, dist)


@torch.compiler.disable  # dynamo breaks the compiled update around the collective
def _all_reduce_gradients(params: list[torch.Tensor], dist: Dist) -> None:
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    grads = [p.grad for p in params]
    flat = torch._utils._flatten_dense_tensors(grads)
    tdist.all_reduce(flat)
    flat /= dist.world_size
    torch._foreach_copy_(grads, torch._utils._unflatten_dense_tensors(flat, grads))


@torch.compiler.disable
def _all_gather(x: torch.Tensor, dist: Dist) -> torch.Tensor:
    out = x.new_empty((dist.world_size * x.shape[0], *x.shape[1:]))
    tdist.all_gather_single(out, x.contiguous())  # all_gather_into_tensor's name since torch 2.13
    return out


def all_ranks(x: torch.Tensor, dist: Dist) -> torch.Tensor:
    """Every rank's x (same shape on all) concatenated along dim 0 in rank order; x itself in one process."""
    return x if dist.world_size == 1 else _all_gather(x, dist)


def broadcast_state(module: nn.Module, dist: Dist) -> None:
    """Rank 0's parameters and buffers (targets and the running scale included) on every rank; once, at start."""
    if dist.world_size == 1:
        return
    for tensor in module.state_dict().values():  # detached views: the broadcast writes into the module
        tdist.broadcast(tensor, src=0)


def broadcast_object(obj, dist: Dist):
    """Rank 0's `obj` on every rank (picklable; over the gloo group)."""
    if dist.world_size == 1:
        return obj
    box = [obj]
    tdist.broadcast_object_list(box, src=0, group=dist.group)
    return box[0]


def gather_to_main(obj, dist: Dist):
    """A list of every rank's `obj` on rank 0 (None elsewhere); `obj` itself in a single process."""
    if dist.world_size == 1:
        return obj
    out = [None] * dist.world_size if dist.is_main else None
    tdist.gather_object(obj, out, dst=0, group=dist.group)
    return out


def scatter_from_main(objs: list | None, dist: Dist):
    """objs[r] (a list on rank 0) on rank r."""
    if dist.world_size == 1:
        return objs
    out = [None]
    tdist.scatter_object_list(out, objs if dist.is_main else None, src=0, group=dist.group)
    return out[0]


def fail_on_any_rank(error: str | None, dist: Dist) -> None:
    """Every rank exits 2 with the first rank's error, if any rank has one (no rank is left in a collective)."""
    if dist.world_size > 1:
        errors = [None] * dist.world_size
        tdist.all_gather_object(errors, error, group=dist.group)
        error = next((e for e in errors if e is not None), None)
    if error is not None:
        fail(error)


def weights_identical(module: nn.Module, dist: Dist) -> bool:
    """Whether every rank's parameters and buffers equal rank 0's bit for bit (True in a single process)."""
    if dist.world_size == 1:
        return True
    mine = torch._utils._flatten_dense_tensors([t.detach() for t in module.state_dict().values()])
    main = mine.clone()
    tdist.broadcast(main, src=0)
    same = torch.tensor([int(torch.equal(mine, main))], device=mine.device)
    tdist.all_reduce(same, op=tdist.ReduceOp.MIN)
    return bool(same.item())


def gather_probe(probe: dict[str, torch.Tensor], dist: Dist) -> dict[str, torch.Tensor]:
    """Every rank's probe states (drawn from its own tasks' buffer) on every rank, grouped by task id in task
    order as a single process draws them; the probe set is small (probe_size states per task)."""
    if dist.world_size == 1:
        return probe
    parts = [None] * dist.world_size
    tdist.all_gather_object(parts, {k: v.cpu() for k, v in probe.items()}, group=dist.group)
    whole = {k: torch.cat([part[k] for part in parts]) for k in probe}
    order = torch.argsort(whole["task"], stable=True)
    return {k: v[order].to(probe[k].device) for k, v in whole.items()}


def env_seeds(seed: int, task_ids: np.ndarray, envs_per_task: int) -> list[int]:
    """reset() seeds of a vector env that may hold only this rank's share of the envs: each env gets the seed
    it has in the single-process env (gymnasium's reset(seed=s) seeds sub-env j with s + j)."""
    index = np.asarray(task_ids) * envs_per_task + np.arange(len(task_ids)) % envs_per_task
    return (seed + index).tolist()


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
    """num_q Newt mlps on [s, e, a] with stacked weights (E, in, out): one batched matmul per layer.

    `members` evaluates only those members (the target and the actor loss need two), as MR.Q's QEnsemble does.
    Output (E, B, NUM_BINS) logits, or (E, B, 1) for a scalar critic.
    """

    def __init__(self, task_dim: int, hidden_dim: int, num_layers: int, num_q: int, out_dim: int,
                 obs_dim: int = envs.MAX_OBS_DIM):  # fmt: skip
        super().__init__()
        self.num_q = num_q
        dims = [obs_dim + task_dim + envs.MAX_ACTION_DIM] + [hidden_dim] * num_layers + [out_dim]
        self.weights = nn.ParameterList(
            nn.Parameter(torch.empty(num_q, a, b)) for a, b in zip(dims[:-1], dims[1:], strict=True)
        )
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(num_q, 1, b)) for b in dims[1:])
        self.ln_weights = nn.ParameterList(
            nn.Parameter(torch.ones(num_q, 1, hidden_dim)) for _ in range(num_layers)
        )
        self.ln_biases = nn.ParameterList(
            nn.Parameter(torch.zeros(num_q, 1, hidden_dim)) for _ in range(num_layers)
        )
        self.act = (
            nn.Mish()
        )  # one module for every hidden layer: the dormant-unit hook sees one call per layer

    def hidden(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        """(B, in) -> (E, B, hidden): the last hidden layer of the chosen members (all when None)."""
        pick = (lambda p: p) if members is None else (lambda p: p[members])
        h = x.expand(self.num_q if members is None else len(members), *x.shape)
        for w, b, ln_w, ln_b in zip(
            self.weights[:-1], self.biases[:-1], self.ln_weights, self.ln_biases, strict=True
        ):
            h = torch.baddbmm(pick(b), h, pick(w))
            h = self.act(torch.addcmul(pick(ln_b), F.layer_norm(h, h.shape[-1:]), pick(ln_w)))
        return h

    def forward(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        pick = (lambda p: p) if members is None else (lambda p: p[members])
        return torch.baddbmm(pick(self.biases[-1]), self.hidden(x, members), pick(self.weights[-1]))


# ----------------------------------------------------------------------------------------------------------
# Representation and training-dynamics metrics (the code of mrq_multitask.py; only at evaluation, on a fixed
# probe set of replay states)
# ----------------------------------------------------------------------------------------------------------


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


DORMANT_TAUS = (0.0, 0.025)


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


FEATURES = ("input", "critic_hidden")
NETWORKS = ("actor", "critic")
METRIC_COLUMNS = [f"{m}_{f}" for f in FEATURES for m in ("srank", "pca95")] + [
    f"dormant_tau{t:g}_{n}" for n in NETWORKS for t in DORMANT_TAUS
]


# ----------------------------------------------------------------------------------------------------------
# Replay buffer
# ----------------------------------------------------------------------------------------------------------


def take(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """t[idx] for an index tensor of any shape, via index_select: 1.5-3.5x faster than advanced indexing on CPU."""
    return t.index_select(0, idx.flatten()).view(*idx.shape, *t.shape[1:])


class ReplayBuffer:
    """All envs in one device buffer: a ring of `capacity` records per env; flat index env * capacity + slot.

    A record is one step (obs_t, a_t, r_t, terminated_t); an episode's last observation gets a record of its
    own (action and reward 0), so every observation is stored once. `valid` marks window starts whose
    `horizon` steps and following observation belong to one episode (after a termination the last starts stay
    valid: the alive mask drops what follows). `episode_starts` holds, at the first valid start of every
    stored episode, the number of its valid starts (0 elsewhere); the open episode of each env counts the
    windows it has so far. Overwriting the oldest record of a ring removes at most that start, and the count
    moves one slot on.

    Observations come in and go out at the networks' width, the padded state (128) followed by
    `feature_dim` image features under --obs rgb; a record keeps the first `obs_dim` state dims (the mixture's
    widest) and the features, so obs is stored `obs_dim + feature_dim` wide.
    """

    # (width, dtype) of every per-record tensor; None = one value per record. `obs` / `action` widths are set
    # per buffer (the mixture's widest observation and action).
    FIELDS = {"obs": (0, torch.float32), "action": (0, torch.float32), "reward": (None, torch.float32),
              "terminated": (None, torch.bool), "valid": (None, torch.bool),
              "episode_starts": (None, torch.int32)}  # fmt: skip
    SAMPLING_BYTES = 4  # per record: the int32 cumulative sum of a draw

    def __init__(self, num_envs: int, capacity: int, horizon: int, env_tasks, obs_dim: int, action_dim: int,
                 sampling: str, device: torch.device | str, feature_dim: int = 0):  # fmt: skip
        if sampling not in ("episodes", "windows"):
            raise ValueError(f"unknown sampling '{sampling}'; valid: episodes, windows")
        self.num_envs, self.capacity, self.horizon, self.sampling = num_envs, capacity, horizon, sampling
        self.obs_dim, self.action_dim, self.device = obs_dim, action_dim, torch.device(device)
        self.feature_dim = feature_dim
        n = num_envs * capacity
        for name, (width, dtype) in self.FIELDS.items():
            width = {"obs": obs_dim + feature_dim, "action": action_dim}.get(name, width)
            shape = (n,) if width is None else (n, width)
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
        per_record = 0
        for name, (width, dtype) in cls.FIELDS.items():
            width = {"obs": obs_dim + feature_dim, "action": action_dim}.get(name, width)
            per_record += (width or 1) * torch.empty((), dtype=dtype).element_size()
        return num_envs * capacity * per_record

    @staticmethod
    def records_per_env(steps_per_env: int, shortest_episode: int) -> int:
        """Ring size that holds `steps_per_env` steps and the final records of the episodes among them."""
        return steps_per_env + -(-steps_per_env // shortest_episode) + 1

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
        state = obs[..., : self.obs_dim] if self.feature_dim else obs
        state = F.pad(state, (0, envs.MAX_OBS_DIM - self.obs_dim))
        return torch.cat([state, obs[..., self.obs_dim :]], -1) if self.feature_dim else state

    def _overwrite(self, slot: torch.Tensor) -> None:
        """The records at `slot` (one per env) are about to be replaced: their window starts leave the buffer.

        Only the oldest record of a ring is overwritten, so an old episode loses its first valid start and its
        count moves to the next slot (its next start). Runs on the device, without reading the counts back.
        """
        env_base = slot - slot % self.capacity
        nxt = env_base + (slot % self.capacity + 1) % self.capacity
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
            final = self._t(self.base[done] + self.pos[done], torch.long)
            self._overwrite(final)
            self.obs[final] = self._stored(final_obs, done)
            self.action[final], self.reward[final], self.terminated[final] = 0.0, 0.0, False
            # the final observation completes the window of start last - (horizon - 1); after a termination
            # the later starts count too (their steps past the end are masked)
            ep_len, term = self.ep_len[done], terminated[done]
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

    def close_episodes(self) -> None:
        """After a resume the envs start new episodes; the open ones just stop with the windows they have."""
        self.ep_len[:] = 0
        self.ep_first[:] = self.pos

    def sample_starts(self, batch_size: int) -> torch.Tensor:
        """(B,) flat indices of window starts: a stored episode, then a start in it; or any valid start."""
        if self.marks_csum is None:  # O(records): done once per env step, shared by that step's updates
            marks = self.episode_starts > 0 if self.sampling == "episodes" else self.valid
            self.marks_csum = marks.cumsum(0, dtype=torch.int32)
        csum = self.marks_csum
        total = csum[-1].long()
        k = (torch.rand(batch_size, dtype=torch.float64, device=self.device) * total).long()
        k = torch.minimum(k, total - 1)  # rand * total can round up to total
        idx = torch.searchsorted(csum, k.int(), right=True)  # the (k+1)-th marked record
        if self.sampling == "windows":
            return idx
        n = self.episode_starts[idx].long()
        offset = (torch.rand(batch_size, dtype=torch.float64, device=self.device) * n).long()
        slot = (idx % self.capacity + torch.minimum(offset, n - 1)) % self.capacity
        return idx - idx % self.capacity + slot

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        """Windows at the networks' widths: obs, next_obs (B, 128 + feature_dim); action (B, 16); reward,
        terminated (B, H)"""
        start = self.sample_starts(batch_size)
        env, slot = start // self.capacity, start % self.capacity
        steps = (slot[:, None] + torch.arange(self.horizon + 1, device=self.device)) % self.capacity
        rows = env[:, None] * self.capacity + steps
        obs = take(self.obs, torch.stack([rows[:, 0], rows[:, -1]]))
        obs = self._widen(obs)
        return {
            "obs": obs[0],
            "action": F.pad(take(self.action, start), (0, envs.MAX_ACTION_DIM - self.action_dim)),
            "reward": take(self.reward, rows[:, :-1]),
            "terminated": take(self.terminated, rows[:, :-1]).float(),
            "next_obs": obs[1],
            "task": self.env_tasks[env],
        }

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

    def state_dict(self) -> dict:
        filled = int(self.count.max())

        def rows(t: torch.Tensor) -> torch.Tensor:  # only the written part of every env's ring
            return t.view(self.num_envs, self.capacity, *t.shape[1:])[:, :filled].cpu().clone()

        host = {k: getattr(self, k).copy() for k in ("pos", "ep_len", "ep_first", "count")}
        return dict({k: rows(getattr(self, k)) for k in self.FIELDS}, capacity=self.capacity, **host)

    def load_state_dict(self, state: dict) -> None:
        shape = (self.num_envs, self.capacity, self.obs_dim + self.feature_dim, self.action_dim)
        saved = (*state["obs"].shape[:1], state["capacity"], state["obs"].shape[2], state["action"].shape[2])
        if saved != shape:
            raise ValueError(
                f"checkpoint buffer has envs x records x obs x action = {saved}, this run {shape}; resume "
                "with the same --tasks, --envs-per-task and --buffer-size"
            )
        for k in self.FIELDS:
            t = getattr(self, k)
            t.view(self.num_envs, self.capacity, *t.shape[1:])[:, : state[k].shape[1]] = state[k].to(
                self.device
            )
        for k in ("pos", "ep_len", "ep_first", "count"):
            setattr(self, k, state[k].copy())
        self.marks_csum = None


# ----------------------------------------------------------------------------------------------------------
# Pixel observations (--obs rgb) and videos (--capture-video)
# ----------------------------------------------------------------------------------------------------------


class PixelObservations:
    """--obs rgb for one vector env made with render_size: the networks' observation [s, f] of every env.

    s is the padded state (128) and f the frozen encoder's features of the env's last `frame_stack` frames
    (envs.FeatureStack), computed on the training device once per env step: this step's frames (infos["rgb"],
    the next observations) and the finished episodes' last frames (infos["final_rgb"]) in one batch."""

    def __init__(self, encoder, num_envs: int, frame_stack: int, device: torch.device):
        self.encoder, self.device = encoder, device
        self.stack = envs.FeatureStack(num_envs, frame_stack, encoder.feature_dim, device)

    def reset(self, obs: np.ndarray, info: dict) -> torch.Tensor:
        features = self.stack.reset(self.encoder.encode(info["rgb"]))
        return torch.cat([torch.as_tensor(obs, device=self.device), features], -1)

    def step(
        self, obs: np.ndarray, infos: dict, done: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(next observations, the finished episodes' last observations (rows flagged by `done`) or None)."""
        ended = np.flatnonzero(done)
        frames = infos["rgb"] if not len(ended) else np.concatenate([infos["rgb"], infos["final_rgb"][ended]])
        encoded = self.encoder.encode(frames)
        n = len(obs)
        final = None
        if len(ended):
            final = torch.zeros_like(encoded[:n])
            final[torch.as_tensor(ended, device=self.device)] = encoded[n:]
        features, final_features = self.stack.step(encoded[:n], torch.as_tensor(done), final)
        next_obs = torch.cat([torch.as_tensor(obs, device=self.device), features], -1)
        if final_features is None:
            return next_obs, None
        final_obs = torch.as_tensor(infos["final_obs"], device=self.device)
        return next_obs, torch.cat([final_obs, final_features], -1)


def mp4_bytes(frames: np.ndarray) -> bytes:
    """(T, H, W, 3) uint8 frames as the bytes of an H.264 MP4 (envs.write_video into a temporary file)."""
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        return envs.write_video(Path(folder) / "episode.mp4", frames, fps=VIDEO_FPS).read_bytes()


def tensorboard_video_support() -> bool:
    """SummaryWriter.add_video imports `moviepy.editor`, which only moviepy 1.x has (torch prints and skips
    otherwise)."""
    import importlib.util

    try:
        return (
            importlib.util.find_spec("moviepy") is not None
            and importlib.util.find_spec("moviepy.editor") is not None
        )
    except (ImportError, ValueError):
        return False


# ----------------------------------------------------------------------------------------------------------
# Agent
# ----------------------------------------------------------------------------------------------------------


def smoothed_action(mean_action: torch.Tensor, mask: torch.Tensor, std: float, clip: float) -> torch.Tensor:
    """TD3's target policy smoothing: clipped Gaussian noise, clipped action, padded dims zeroed."""
    noise = (torch.randn_like(mean_action) * std).clamp(-clip, clip)
    return (mean_action + noise).clamp(-1.0, 1.0) * mask


def nstep_target(
    reward: torch.Tensor, terminated: torch.Tensor, discount: torch.Tensor, next_q: torch.Tensor
) -> torch.Tensor:
    """y = sum_t g^t alive_t r_t + alive_H g^H min_i next_q_i; reward, terminated (B, H), next_q (E, B)."""
    horizon = reward.shape[1]
    powers = discount[:, None] ** torch.arange(horizon + 1, device=reward.device)
    alive = torch.cumprod(torch.cat([torch.ones_like(terminated[:, :1]), 1 - terminated], 1), 1)
    ret = (powers[:, :-1] * alive[:, :-1] * reward).sum(1)
    return ret + alive[:, -1] * powers[:, -1] * next_q.min(0).values


def two_members(num_q: int, generator: torch.Generator) -> torch.Tensor | None:
    """Two distinct random ensemble members (Newt's Q reduction); None (= both) for a twin critic, as MR.Q.

    Drawn from the agent's own generator, seeded from --seed alike on every rank, so that all ranks of a
    torchrun job evaluate the same two members without a collective (the per-rank global RNGs differ). update()
    draws them outside the compiled / captured step and passes them in (inside a CUDA graph a custom generator
    would have to be registered with it), so eager, --compile and --cudagraphs draw the same members."""
    return None if num_q == 2 else torch.randperm(num_q, generator=generator, device=generator.device)[:2]


def quantiles(x: torch.Tensor, levels: tuple[float, ...]) -> list[torch.Tensor]:
    """torch.quantile(x, q) of a 1-D x without NaNs for each q (its linear rule and float32 arithmetic): one sort
    and host-side indices, so no host sync (torch.quantile checks q on the host) and a CUDA graph can hold it."""
    ordered = x.sort().values
    out = []
    for q in levels:
        rank = np.float32(q) * np.float32(x.shape[0] - 1)  # torch.quantile's float32 position
        below, above = int(np.floor(rank)), int(np.ceil(rank))
        out.append(torch.lerp(ordered[below], ordered[above], float(rank - below)))
    return out


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


class CudaGraphed:
    """fn(*args) replayed as a CUDA graph per key (the non-tensor arguments and the tensor shapes): the first
    `warmup` calls run eagerly on a side stream (lazy optimizer state, cuBLAS workspaces, compilation), the next
    one captures, later ones copy the tensor arguments into the graph's static inputs and replay. Outputs are the
    graph's own tensors: valid until the next call with the same key.

    Arguments may be tensors, None, bools, ints and dicts / tuples of them (a replay batch): the tree's structure
    and its non-tensor leaves are part of the key. fn must update every piece of state in place (a rebound
    attribute would stay frozen in the graph), keep its counters outside and never sync with the host. The
    capture itself runs no kernel, so the capturing call replays once to do its work."""

    def __init__(self, fn, pool, warmup: int = 3):
        self.fn, self.pool, self.warmup = fn, pool, warmup
        self.calls: dict = {}  # key -> eager calls so far
        self.graphs: dict = {}  # key -> (graph, static tensor inputs, static outputs)

    def __call__(self, *args):
        leaves, spec = torch.utils._pytree.tree_flatten(args)
        is_tensor = [isinstance(x, torch.Tensor) for x in leaves]
        key = (
            spec,
            tuple(("tensor", x.shape, x.dtype) if t else x for x, t in zip(leaves, is_tensor, strict=True)),
        )
        if key in self.graphs:
            graph, static_inputs, static_out = self.graphs[key]
            for static, x in zip(
                static_inputs, (x for x, t in zip(leaves, is_tensor, strict=True) if t), strict=True
            ):
                static.copy_(x)
            graph.replay()
            return static_out
        if self.calls.get(key, 0) < self.warmup:
            self.calls[key] = self.calls.get(key, 0) + 1
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                out = self.fn(*args)
            torch.cuda.current_stream().wait_stream(side)
            return out
        static_leaves = [x.clone() if t else x for x, t in zip(leaves, is_tensor, strict=True)]
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, pool=self.pool):
            static_out = self.fn(*torch.utils._pytree.tree_unflatten(static_leaves, spec))
        static_inputs = [x for x, t in zip(static_leaves, is_tensor, strict=True) if t]
        self.graphs[key] = (graph, static_inputs, static_out)
        graph.replay()
        return static_out


class HostToDevice:
    """One vector step's observations to the device in one copy: on CUDA through a pinned host buffer and a
    non-blocking copy, after whose event the buffer may be rewritten (the next step; long done by then, since an
    action was read back in between); elsewhere torch.as_tensor."""

    def __init__(self, device: torch.device):
        self.device, self.pinned, self.copied = device, None, None

    def __call__(self, x: np.ndarray) -> torch.Tensor:
        x = np.asarray(x, dtype=np.float32)
        if self.device.type != "cuda":
            return torch.as_tensor(x, device=self.device)
        if self.pinned is None or self.pinned.shape != x.shape:
            self.pinned, self.copied = torch.empty(x.shape, pin_memory=True), torch.cuda.Event()
        else:
            self.copied.synchronize()
        self.pinned.numpy()[...] = x
        out = self.pinned.to(self.device, non_blocking=True)
        self.copied.record()
        return out


class TD3Agent(nn.Module):
    """Actor, critic ensemble, their targets and optimizers; act() and update() never sync with the host.

    update() and act() run `update_fn` / `act_fn`: the eager step, its torch.compile (--compile) and / or its
    CUDA graphs (--cudagraphs, one per actor-step-or-not and per acting shape). The step functions change every
    piece of state in place (parameters, targets, optimizer state, q_scale), so a captured graph sees it.
    """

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
        dist: Dist | None = None,
        obs_dim: int = envs.MAX_OBS_DIM,
    ):
        super().__init__()
        self.args, self.num_updates = args, 0
        self.dist = dist or Dist()
        self.member_gen = torch.Generator(device=device).manual_seed(args.seed)
        self.register_buffer("task_emb", torch.as_tensor(task_embeddings, dtype=torch.float32))
        self.register_buffer("action_mask", torch.as_tensor(action_masks, dtype=torch.float32))
        self.register_buffer("discount", torch.as_tensor(discounts, dtype=torch.float32))
        self.register_buffer("q_scale", torch.ones(()))
        self.register_buffer("bins", torch.linspace(VMIN, VMAX, NUM_BINS))
        task_dim = self.task_emb.shape[1]
        self.actor = Actor(task_dim, hidden_dim, num_layers, obs_dim)
        self.critic = CriticEnsemble(
            task_dim, hidden_dim, num_layers, num_q, NUM_BINS if args.distributional else 1, obs_dim
        )
        self.apply(init_weights)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.to(device)
        self.device_type = torch.device(device).type
        # capturable: the step counts live on the device, so a CUDA graph advances them
        opt = dict(lr=args.lr, weight_decay=args.weight_decay, fused=self.device_type in ("cpu", "cuda"),
                   capturable=args.cudagraphs)  # fmt: skip
        self.actor_params, self.critic_params = list(self.actor.parameters()), list(self.critic.parameters())
        self.actor_opt = torch.optim.AdamW(self.actor_params, **opt)
        self.critic_opt = torch.optim.AdamW(self.critic_params, **opt)
        self.act_fn, self.update_fn = self._act, self._update
        # static shapes: one compiled graph per acting shape (train / eval envs), none dynamic
        if args.compile:
            self.act_fn, self.update_fn = (torch.compile(f, dynamic=False) for f in (self._act, self._update))
        if args.cudagraphs:
            # a private memory pool per graph (pool None): graphs sharing one could hand a buffer one capture
            # dropped (another graph's gradient) to this graph's outputs
            self.act_fn, self.update_fn = (CudaGraphed(f, None) for f in (self.act_fn, self.update_fn))

    def autocast(self) -> torch.autocast:
        """bf16 autocast around the networks' forward passes under --bf16 (a no-op context otherwise); no weight
        cache, which a CUDA graph could not hold across replays."""
        return torch.autocast(self.device_type, torch.bfloat16, enabled=self.args.bf16, cache_enabled=False)

    def q_values(self, out: torch.Tensor) -> torch.Tensor:
        """Critic outputs (E, B, bins) -> scalar Q (E, B)."""
        if self.args.distributional:
            return symexp(torch.softmax(out, -1) @ self.bins)
        return out[..., 0]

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

    def critic_loss(
        self, batch: dict[str, torch.Tensor], members: torch.Tensor | None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        a, task = self.args, batch["task"]
        emb, mask = self.task_emb[task], self.action_mask[task]
        with torch.no_grad():
            next_state = torch.cat([batch["next_obs"], emb], -1)
            with self.autocast():
                mean_action = torch.tanh(self.actor_target(next_state).float())
            next_action = smoothed_action(mean_action, mask, a.target_policy_noise, a.noise_clip)
            with self.autocast():
                next_out = self.critic_target(torch.cat([next_state, next_action], -1), members).float()
            target = nstep_target(
                batch["reward"], batch["terminated"], self.discount[task], self.q_values(next_out)
            )
        with self.autocast():
            out = self.critic(torch.cat([batch["obs"], emb, batch["action"] * mask], -1)).float()
        if a.distributional:
            loss = -(two_hot(target) * F.log_softmax(out, -1)).sum(-1).mean()
        else:
            loss = (out[..., 0] - target).pow(2).mean()
        return loss, {"q_mean": self.q_values(out.detach()).mean(), "target_mean": target.mean()}

    def actor_loss(
        self, batch: dict[str, torch.Tensor], members: torch.Tensor | None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        emb, mask = self.task_emb[batch["task"]], self.action_mask[batch["task"]]
        state = torch.cat([batch["obs"], emb], -1)
        with self.autocast():
            pre = self.actor(state).float()
            out = self.critic(torch.cat([state, torch.tanh(pre) * mask], -1), members).float()
        q = self.q_values(out).mean(0)
        with torch.no_grad():
            # the two statistics of the global batch this loss reads, in one collective under torchrun: the
            # P5 / P95 of Q over every rank's share and the number of real action dims in the whole batch
            world = self.dist.world_size
            shares = all_ranks(torch.cat([q, mask.sum()[None]]), self.dist).view(world, -1)
            low, high = quantiles(shares[:, :-1].flatten(), Q_SCALE_QUANTILES)
            q_scale = torch.lerp(self.q_scale, (high - low).clamp(min=1.0), SCALE_TAU)
            # the global count over world: the ranks' mean of this loss is then the global batch's loss
            action_dims = shares[:, -1].sum() / world
        loss = -(q / q_scale).mean() + self.args.pre_activ_weight * (pre.pow(2) * mask).sum() / action_dims
        return loss, {"q_scale": q_scale}

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One critic step; every `policy_delay`-th call also one actor step and the target update.

        Under torchrun `batch` is this rank's equal share of the global batch: the gradients are averaged over
        the ranks before clipping and stepping, and the actor's batch statistics are reduced (actor_loss), so
        every rank takes the single-process step on the whole batch. num_updates is the same on every rank, so
        the ranks take their (delayed) actor steps, and so their actor all-reduce, at the same updates.
        Under --cudagraphs the metrics are the graph's output tensors: read (or copy) them before the next call.
        """
        actor_step = self.num_updates % self.args.policy_delay == 0
        critic_members = two_members(self.critic.num_q, self.member_gen)
        actor_members = two_members(self.critic.num_q, self.member_gen) if actor_step else None
        metrics = self.update_fn(batch, critic_members, actor_members, actor_step)
        self.num_updates += 1
        return metrics

    def _update(
        self,
        batch: dict[str, torch.Tensor],
        critic_members: torch.Tensor | None,
        actor_members: torch.Tensor | None,
        actor_step: bool,
    ) -> dict[str, torch.Tensor]:
        """The step update() compiles / captures: the critic's, then (actor_step) the actor's and the targets'."""
        loss, metrics = self.critic_loss(batch, critic_members)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        average_gradients(self.critic_params, self.dist)
        metrics["critic_grad_norm"] = nn.utils.clip_grad_norm_(self.critic_params, self.args.value_grad_clip)
        self.critic_opt.step()
        metrics["value_loss"] = loss.detach()
        if actor_step:
            loss, actor_metrics = self.actor_loss(batch, actor_members)
            self.actor_opt.zero_grad(set_to_none=True)
            loss.backward(inputs=self.actor_params)
            average_gradients(self.actor_params, self.dist)
            self.actor_opt.step()
            self.q_scale.copy_(actor_metrics["q_scale"])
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
        for name, net, fwd in (("actor", self.actor, lambda: self.actor(inp)),
                               ("critic", self.critic, lambda: self.critic(critic_in))):  # fmt: skip
            for tau, frac in dormant_fractions(net, fwd).items():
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


def evaluate(
    agent: TD3Agent,
    env,
    episodes: int,
    seed: int,
    pixels: PixelObservations | None = None,
    record: bool = False,
) -> tuple[list[dict], dict[str, np.ndarray]]:
    """Deterministic episodes until every env has finished `episodes`; one row per task of the env (means over
    its episodes; under torchrun the env holds this rank's tasks only).

    `success` is NaN (an empty eval.csv cell) for tasks without a success notion. With `pixels` the env renders
    every step (--obs rgb) and the policy sees [s, f]. With `record`, the first episode of every env (one per
    task) is kept as (T, 224, 224, 3) frames, T = the episode's length: the frames the policy acted on, from
    the reset frame to the one before the last step (the final state's frame is not included). They are the
    rgb observations' frames under --obs rgb; state runs render only the recorded episodes, on demand.
    """
    device = agent.bins.device
    to_device = HostToDevice(device)
    obs, info = env.reset(seed=env_seeds(seed, env.task_ids, 1))
    x = to_device(obs) if pixels is None else pixels.reset(obs, info)
    task = torch.as_tensor(env.task_ids, device=device)
    finished = [[] for _ in range(env.num_envs)]
    recording = np.full(env.num_envs, record)
    frames = [[] for _ in range(env.num_envs)]

    def capture(infos: dict) -> None:
        ids = np.flatnonzero(recording)
        if len(ids):
            shots = infos["rgb"][ids] if pixels is not None else env.render_rgb(RENDER_SIZE, ids)
            for j, shot in zip(ids, shots, strict=True):
                frames[j].append(shot)

    capture(info)
    while min(len(f) for f in finished) < episodes:
        action = agent.act(x, task, explore=False).cpu().numpy()
        obs, _, terminated, truncated, infos = env.step(action)
        done = terminated | truncated
        recording &= ~done
        capture(infos)
        x = to_device(obs) if pixels is None else pixels.step(obs, infos, done)[0]
        if "final_info" in infos:
            info = infos["final_info"]
            for j in np.flatnonzero(info["_score"]):
                if len(finished[j]) < episodes:
                    finished[j].append((info["episode_return"][j], info["score"][j], info["success"][j]))
    rows = []
    for i in np.unique(env.task_ids):
        name = env.task_names[i]
        ret, score, success = np.mean(
            [e for j in np.flatnonzero(env.task_ids == i) for e in finished[j]], axis=0
        )
        spec = envs.TASKS[name]
        rows.append(dict(task=name, suite=spec.suite, episode_return=ret, score=score,
                         success=success if spec.has_success else float("nan")))  # fmt: skip
    videos = {env.task_names[env.task_ids[j]]: np.stack(f) for j, f in enumerate(frames) if f}
    return rows, videos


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
# must match to load networks (the observation keys set the networks' input width)
CONFIG_KEYS = ("model_size", "distributional", "embedding", "task_dim", "obs", "frame_stack", "vision_dim")
CONFIG_DEFAULTS = {"obs": "state", "frame_stack": 1, "vision_dim": 0}  # of checkpoints written before --obs
RESUME_KEYS = ("tasks", "q_horizon", "envs_per_task", "buffer_size")  # must also match to resume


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
    config: dict, agent: TD3Agent, counters: dict, probe: dict | None = None, rng: dict | list | None = None
) -> dict:
    """What step_N.pt holds: networks, optimizers, scale, counters, RNG states, probe (no replay buffer).

    Everything but `rng` is the same on every rank; `rng` is this process's RNG states, or under torchrun the
    list of every rank's (gather_to_main)."""
    return {
        "world_size": agent.dist.world_size,
        "config": config,
        "networks": agent.networks_state(),
        "optimizers": {"actor": agent.actor_opt.state_dict(), "critic": agent.critic_opt.state_dict()},
        "q_scale": agent.q_scale.clone(),
        "num_updates": agent.num_updates,
        "member_rng": agent.member_gen.get_state(),
        "counters": dict(counters),
        "rng": rng_state() if rng is None else rng,
        "probe": None if probe is None else {k: v.cpu() for k, v in probe.items()},
    }


def restore_checkpoint(state: dict, agent: TD3Agent, buffer: ReplayBuffer) -> dict:
    """Inverse of checkpoint_state plus the buffer of latest.pt; returns the step counters."""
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


def atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def save_checkpoint(folder: Path, state: dict, buffer_state: dict | list) -> Path:
    """step_{N}.pt without the replay buffer, then latest.pt with it (`buffer.state_dict()`, or under torchrun
    the list of every rank's); each written atomically."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"step_{state['counters']['global_step']}.pt"
    atomic_save(state, path)
    atomic_save({**state, "buffer": buffer_state}, folder / "latest.pt")
    return path


def load_checkpoint(path: str) -> dict:
    """The checkpoint's contents; a missing, truncated or foreign file is a ValueError."""
    if not Path(path).is_file():
        raise ValueError(f"checkpoint '{path}' does not exist")
    try:
        # memory-mapped: evaluating or finetuning never reads latest.pt's replay buffer
        state = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
        state["config"], state["networks"]
    except Exception as e:  # a truncated or foreign file
        raise ValueError(
            f"cannot read checkpoint '{path}' as a td3_multitask.py checkpoint: {type(e).__name__}"
        ) from None
    return state


def check_checkpoint(state: dict, path: str, config: dict, resume: bool, world_size: int = 1) -> None:
    """The checkpoint must fit this run's networks (and tasks, envs, buffer and world size, when resuming)."""
    saved = state["config"]
    for key in CONFIG_KEYS + (RESUME_KEYS if resume else ()):
        mine = config.get(key, CONFIG_DEFAULTS.get(key))
        if saved.get(key, CONFIG_DEFAULTS.get(key)) != mine:
            flag = {"task_dim": "--embedding", "vision_dim": "--vision-model"}.get(
                key, f"--{key.replace('_', '-')}"
            )
            hint = "resume with the same --tasks, or use --finetune" if key == "tasks" else f"pass its {flag}"
            raise ValueError(
                f"checkpoint '{path}' was made with {key}={saved.get(key, CONFIG_DEFAULTS.get(key))}; this run "
                f"has {key}={mine} "
                f"({hint})"
            )
    if resume and "buffer" not in state:
        raise ValueError(
            f"checkpoint '{path}' holds no replay buffer (only latest.pt does): resume from latest.pt, "
            "or use --finetune / --eval-only"
        )
    saved_world = state.get("world_size", 1)  # checkpoints from before torchrun support: one process
    if resume and saved_world != world_size:
        raise ValueError(
            f"checkpoint '{path}' was written by {saved_world} process(es) and this run has {world_size}: "
            f"a resume needs the same world size (torchrun --nproc-per-node {saved_world} td3_multitask.py ..."
            f"{' or no torchrun' if saved_world == 1 else ''}), or use --finetune / --eval-only"
        )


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


def free_memory(device: torch.device) -> int | None:
    """Bytes the device can still allocate (CUDA: free device memory; CPU: MemAvailable); None if unknown."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


# ----------------------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------------------


def validate(args: Args, world_size: int = 1) -> list[str]:
    """Raise ValueError with a one-line message for any bad input; return the resolved task list."""
    for name in ("total_timesteps", "learning_starts", "utd", "eval_every", "save_every", "seed"):
        if (getattr(args, name) or 0) < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    for name in ("batch_size", "buffer_size", "q_horizon", "eval_episodes", "log_every", "policy_delay",
                 "probe_size", "envs_per_task", "frame_stack", "video_every"):  # fmt: skip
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
        raise ValueError(
            f"--q-horizon must be <= the shortest episode of the tasks ({shortest}), got {args.q_horizon}"
        )
    if args.batch_size % world_size:
        raise ValueError(
            f"--batch-size must be divisible by the {world_size} processes (each samples an equal share), "
            f"got {args.batch_size}"
        )
    envs.shard_tasks(len(tasks), 0, world_size)  # more processes than tasks is a ValueError with its line
    return tasks


def buffer_plan(args: Args, tasks: list[str], num_envs: int, saved_steps: int | None) -> tuple[int, int]:
    """(capacity in env steps over all envs, ring records per env) of the replay buffer."""
    lengths = [envs.TASKS[t].episode_length for t in tasks]
    one_episode_each = num_envs * max(lengths)  # a ring never overwrites the episode it is collecting
    if args.buffer_size is not None:
        steps = args.buffer_size
        if steps < one_episode_each:
            raise ValueError(
                f"--buffer-size must hold one longest episode per env: >= {one_episode_each:,}, got {steps:,}"
            )
    elif saved_steps is not None:  # a resume keeps its buffer
        steps = saved_steps
    else:
        steps = max(min(args.total_timesteps, DEFAULT_BUFFER_STEPS), one_episode_each)
    records = ReplayBuffer.records_per_env(-(-steps // num_envs), min(lengths))
    if num_envs * records >= 2**31:  # int32 cumulative sums index the records
        raise ValueError(
            f"--buffer-size must be below {2**31 - 2 * num_envs:,} steps over all envs, got {steps:,}"
        )
    return steps, records


def next_multiple(step: int, every: int) -> float:
    """The first multiple of `every` after `step` (never, for every = 0)."""
    return (step // every + 1) * every if every > 0 else math.inf


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    try:  # before any process group, env or file: every rank prints the same line
        tasks = validate(args, env_world_size())
    except ValueError as e:
        fail(str(e))
    dist = init_distributed(args)
    try:
        train(args, tasks, dist)
    finally:
        if dist.world_size > 1:
            tdist.destroy_process_group()


def resume_state(ckpt: dict | None, dist: Dist) -> dict:
    """This rank's view of latest.pt: the shared part from rank 0, its own replay buffer and RNG states.

    Only rank 0 reads the file (no other machine needs it); it broadcasts the networks, optimizers and counters
    and scatters the per-rank lists."""
    if dist.world_size == 1:
        return ckpt
    per_rank = (
        [{"buffer": b, "rng": r} for b, r in zip(ckpt["buffer"], ckpt["rng"], strict=True)]
        if dist.is_main
        else None
    )
    shared = broadcast_object(
        {k: v for k, v in ckpt.items() if k not in ("buffer", "rng")} if dist.is_main else None, dist
    )
    return {**shared, **scatter_from_main(per_rank, dist)}


def train(args: Args, tasks: list[str], dist: Dist) -> None:
    main_rank = dist.is_main  # alone writes files and prints
    resume = bool(args.checkpoint) and not (args.finetune or args.eval_only)
    ckpt, error = None, None
    # only rank 0 reads the checkpoint; the others get from it what they need through collectives
    if args.checkpoint and main_rank:
        try:
            ckpt = load_checkpoint(args.checkpoint)
        except ValueError as e:
            error = str(e)
    fail_on_any_rank(error, dist)
    saved_config = broadcast_object(None if ckpt is None else ckpt["config"], dist)
    try:
        if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()):
            device = torch.device("cuda" if dist.world_size == 1 else f"cuda:{dist.local_rank}")
        else:
            device = torch.device("cpu")
        num_envs = len(tasks) * args.envs_per_task  # over all ranks: what a single process steps
        local_envs = len(envs.shard_tasks(len(tasks), dist.rank, dist.world_size)) * args.envs_per_task
        obs_dim = max(envs.TASKS[t].obs_dim for t in tasks)  # the buffer stores the mixture's widest task
        action_dim = max(envs.TASKS[t].action_dim for t in tasks)
        vision, feature_dim = None, 0  # the frozen image encoder and the width of f (--obs rgb)
        if args.obs == "rgb":  # missing weights: envs.NotAvailableError (a ValueError) with its one line
            dtype = torch.bfloat16 if device.type == "cuda" and args.vision_bf16 else None
            vision = envs.VisionEncoder(args.vision_model, device=device, dtype=dtype)
            feature_dim = vision.feature_dim * args.frame_stack
        record_bytes = ReplayBuffer.nbytes(1, 1, obs_dim, action_dim, feature_dim)
        buffer_steps, buffer_records, buffer_bytes = None, None, 0
        if not args.eval_only:  # sized and checked before any env is built or stepped
            saved = saved_config.get("buffer_size") if resume else None
            buffer_steps, buffer_records = buffer_plan(args, tasks, num_envs, saved)
            # each rank's buffer holds its own envs' rings, of the single-process size
            buffer_bytes = ReplayBuffer.nbytes(local_envs, buffer_records, obs_dim, action_dim, feature_dim)
            if main_rank:
                what = "replay buffer" if dist.world_size == 1 else "replay per rank"
                local_steps = buffer_steps * local_envs // num_envs
                width = f"obs {obs_dim}" + (f" + features {feature_dim}" if feature_dim else "")
                print(f"{what}: {local_steps:,} steps ({local_envs} envs x {buffer_records:,} records, "
                      f"{width}, action {action_dim}) = {buffer_bytes:,} bytes "
                      f"({buffer_bytes / 2**30:.2f} GiB) on {device}; {record_bytes:,} bytes per record")  # fmt: skip
            need = buffer_bytes + local_envs * buffer_records * ReplayBuffer.SAMPLING_BYTES
            free = free_memory(device)
            if free is not None and need > FREE_MEMORY_SHARE * free:
                raise ValueError(
                    f"the replay buffer needs {need:,} bytes on {device} (with its sampling workspace) but "
                    f"{device} has {free:,} free (at most {FREE_MEMORY_SHARE:.0%} go to the buffer): lower "
                    f"--buffer-size (now {buffer_steps:,} steps)"
                )
        # computed once (CLIP runs a model); a missing vector or model is envs.NotAvailableError, a ValueError
        task_embeddings = envs.task_embeddings(tasks, args.embedding)
        task_dim = int(task_embeddings.shape[1])
        config = {"tasks": tasks, "model_size": args.model_size, "distributional": args.distributional,
                  "embedding": args.embedding, "task_dim": task_dim, "q_horizon": args.q_horizon,
                  "envs_per_task": args.envs_per_task, "buffer_size": buffer_steps, "obs": args.obs,
                  "frame_stack": args.frame_stack, "vision_dim": vision.feature_dim if vision else 0}  # fmt: skip
        if ckpt is not None:
            check_checkpoint(ckpt, args.checkpoint, config, resume, dist.world_size)
        if args.track and main_rank:
            try:
                import wandb
            except ImportError:
                raise ValueError("--track needs Weights & Biases: pip install wandb") from None
        random.seed(args.seed + dist.rank)
        np.random.seed(args.seed + dist.rank)
        torch.manual_seed(args.seed + dist.rank)
        # the envs' own embeddings are never read: onehot costs nothing; each rank builds its own tasks' envs
        # --obs rgb renders inside every step; a state run with --capture-video renders the recorded episodes
        shard = dict(encoder="onehot", rank=dist.rank, world_size=dist.world_size,
                     render_size=RENDER_SIZE if args.obs == "rgb" else None)  # fmt: skip
        train_env = None
        if not args.eval_only:
            train_env = envs.make_multitask_env(tasks, args.seed, envs_per_task=args.envs_per_task, **shard)
        eval_env = envs.make_multitask_env(tasks, args.seed + EVAL_SEED_OFFSET, **shard)
        if args.obs == "rgb" or args.capture_video:  # a domain without a renderer fails here, in one line
            eval_env.reset(seed=args.seed)
            eval_env.render_rgb(RENDER_SIZE)
    except ValueError as e:
        error = str(e)
    fail_on_any_rank(error, dist)

    torch.set_float32_matmul_precision(args.matmul_precision)
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    if main_rank:
        print(f"task embedding: {args.embedding} ({task_dim}-d)")
    max_len = max(envs.TASKS[t].episode_length for t in tasks)
    learning_starts = (
        SEEDING_ROUNDS * num_envs * max_len if args.learning_starts is None else args.learning_starts
    )
    learning_starts = max(learning_starts, num_envs * (args.q_horizon + 2))  # every ring holds a full window
    eval_every = 10_000 * num_envs if args.eval_every is None else args.eval_every
    save_every = 5 * (eval_every or 10_000 * num_envs) if args.save_every is None else args.save_every
    size = MODEL_SIZES[args.model_size]
    env_tables = (task_embeddings, eval_env.action_masks, eval_env.discounts)
    agent = TD3Agent(
        *env_tables, args, **size, device=device, dist=dist, obs_dim=envs.MAX_OBS_DIM + feature_dim
    )
    actor_params = sum(p.numel() for p in agent.actor.parameters())
    critic_params = sum(p.numel() for p in agent.critic.parameters())
    mrq_params = mrq_param_count(args.model_size, task_dim, feature_dim=feature_dim)
    if main_rank:
        if vision is not None:
            print(f"vision encoder: {vision.name} ({vision.num_parameters:,} params, {vision.feature_dim}-d "
                  f"features x {args.frame_stack} frames, frozen, on {device}"
                  f"{', bf16 autocast' if vision.autocast else ''})")  # fmt: skip
        features_note = f", features {feature_dim}" if feature_dim else ""
        print(
            f"params ({args.model_size}, task_dim {task_dim}{features_note}): td3 {actor_params + critic_params:,} "
            f"(actor {actor_params:,} + {size['num_q']} critics {critic_params:,}) | mrq {mrq_params:,}"
        )

    buffer = None
    if not args.eval_only:
        buffer = ReplayBuffer(local_envs, buffer_records, args.q_horizon, train_env.task_ids, obs_dim,
                              action_dim, args.sampling, device, feature_dim)  # fmt: skip
    counters = dict(global_step=0, update_tokens=0.0, next_eval=next_multiple(0, eval_every),
                    next_save=next_multiple(0, save_every), next_log=args.log_every, elapsed=0.0)  # fmt: skip
    probe = None  # fixed probe states {"obs", "task"} of every task (on every rank), drawn after seeding
    if resume:
        state = resume_state(ckpt, dist)
        counters = restore_checkpoint(state, agent, buffer)
        if state.get("probe") is not None:
            probe = {k: v.to(device) for k, v in state["probe"].items()}
        del state
    elif args.checkpoint:
        if main_rank:  # the other ranks get the weights from the broadcast below
            agent.load_networks(ckpt["networks"])
        saved_step = broadcast_object(ckpt["counters"]["global_step"] if main_rank else None, dist)
        counters["global_step"] = saved_step if args.eval_only else 0
    del ckpt
    broadcast_state(agent, dist)  # identical weights: each rank initialised its own from its seed
    label = args.suite if not args.tasks else (tasks[0] if len(tasks) == 1 else f"{len(tasks)}tasks")
    if args.run_dir:
        run_dir = Path(args.run_dir)
    elif resume:
        run_dir = Path(args.checkpoint).resolve().parent.parent
    else:
        run_dir = Path("runs") / f"{args.exp_name}__{label}__{args.seed}__{int(time.time())}"
    resolved = dict(tasks=tasks, num_envs=num_envs, world_size=dist.world_size, learning_starts=learning_starts,
                    eval_every=eval_every, save_every=save_every, device=str(device), embedding=args.embedding,
                    task_dim=task_dim, **size, td3_params=actor_params + critic_params, mrq_params=mrq_params,
                    buffer_size=buffer_steps, buffer_records_per_env=buffer_records, buffer_bytes=buffer_bytes,
                    buffer_obs_dim=obs_dim, buffer_action_dim=action_dim, buffer_feature_dim=feature_dim,
                    buffer_bytes_per_record=record_bytes, network_obs_dim=envs.MAX_OBS_DIM + feature_dim,
                    obs=args.obs, vision_model=vision.name if vision else None,
                    vision_params=vision.num_parameters if vision else None,
                    vision_feature_dim=vision.feature_dim if vision else None,
                    frame_stack=args.frame_stack if vision else None, run_dir=str(run_dir),
                    resumed_from=args.checkpoint if resume else None)  # fmt: skip
    meta = dict(args=asdict(args), resolved=resolved, versions=package_versions(), git_commit=git_commit())
    writer = eval_log = train_log = None
    if main_rank:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(meta, indent=2, default=str))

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
        if args.capture_video and not tensorboard_video_support():
            print("--capture-video: MP4s under videos/ only; TensorBoard's add_video needs moviepy 1.x "
                  "(pip install moviepy==1.0.3), so no videos go to TensorBoard")  # fmt: skip
        eval_log = CSVLog(run_dir / "eval.csv", EVAL_COLUMNS)
        if not args.eval_only:
            train_log = CSVLog(run_dir / "train.csv", TRAIN_COLUMNS)
    start_time, elapsed0 = time.time(), counters["elapsed"]
    avg_score = float("nan")
    features = None  # probe features of the latest evaluation (for --save-features)
    eval_pixels = (
        None if vision is None else PixelObservations(vision, eval_env.num_envs, args.frame_stack, device)
    )
    tb_video = main_rank and args.capture_video and tensorboard_video_support()

    def write_videos(step: int, videos: dict[str, bytes] | list[dict[str, bytes]]) -> None:
        """Rank 0 writes videos/<task>/step_N.mp4 of every rank's recorded tasks, and logs them when it can."""
        if dist.world_size > 1:
            videos = {k: v for rank_videos in videos for k, v in rank_videos.items()}
        for name in sorted(videos, key=tasks.index):
            path = run_dir / "videos" / name / f"step_{step}.mp4"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(videos[name])
            if tb_video:  # read back: the MP4 is what every rank sent (N, T, C, H, W)
                import imageio

                clip = np.stack(imageio.mimread(str(path), format="FFMPEG", memtest=False))
                writer.add_video(f"videos/{name}", clip.transpose(0, 3, 1, 2)[None], step, fps=VIDEO_FPS)
            if args.track:
                wandb.log({f"videos/{name}": wandb.Video(str(path), format="mp4"), "global_step": step})

    def run_evaluation(step: int) -> float:
        """Every rank evaluates its own tasks; rank 0 writes the rows of all and returns their mean score.

        With --capture-video every rank records its own tasks' first episode of every `video_every`-th
        evaluation and sends their MP4 bytes (a few hundred kB a task) to rank 0, which writes all files."""
        evaluations = counters.get("evaluations", 0)
        counters["evaluations"] = evaluations + 1
        record = args.capture_video and evaluations % args.video_every == 0
        seed = args.seed + EVAL_SEED_OFFSET + step
        rows, videos = evaluate(agent, eval_env, args.eval_episodes, seed, eval_pixels, record)
        rows = gather_to_main(rows, dist)
        if record:
            videos = gather_to_main({name: mp4_bytes(frames) for name, frames in videos.items()}, dist)
            if main_rank:
                write_videos(step, videos)
        nonlocal probe, features
        if probe is None and buffer is not None and step >= learning_starts:
            probe = gather_probe(buffer.probe(args.probe_size, args.seed + dist.rank), dist)
        if not main_rank:
            return float("nan")
        if dist.world_size > 1:  # in the whole task list's order, as a single process writes them
            rows = sorted((r for rank_rows in rows for r in rank_rows), key=lambda r: tasks.index(r["task"]))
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
        if probe is not None and not args.eval_only:
            metrics, features = agent.probe_metrics(probe["obs"], probe["task"])
            train_log.write(dict(step=step, wallclock_s=wall, **metrics))
            for k, v in metrics.items():
                writer.add_scalar(f"repr/{k}", v, step)
        return score

    if args.eval_only:
        avg_score = run_evaluation(counters["global_step"])
        eval_env.close()
        if main_rank:
            writer.close()
            print(f"final: step={counters['global_step']} avg_score={avg_score:.3f}")
        return

    def save(step: int) -> None:
        """Rank 0 writes step_N.pt and latest.pt, the latter with every rank's buffer and RNG states."""
        counters.update(global_step=step, elapsed=elapsed0 + time.time() - start_time)
        state = checkpoint_state(config, agent, counters, probe, rng=gather_to_main(rng_state(), dist))
        buffer_state = gather_to_main(buffer.state_dict(), dist)
        if main_rank:
            save_checkpoint(run_dir / "checkpoints", state, buffer_state)

    task_t = torch.as_tensor(train_env.task_ids, device=device)
    masks = train_env.action_masks[train_env.task_ids]
    pixels = None if vision is None else PixelObservations(vision, local_envs, args.frame_stack, device)
    global_step = counters["global_step"]
    last_eval_step = None
    if global_step == 0 and eval_every > 0:  # as mrq_multitask.py: --eval-every 0 evaluates at the end only
        avg_score, last_eval_step = run_evaluation(0), 0
    sums, counts, train_scores = {}, {}, []
    log_time, log_step = time.time(), global_step

    from tqdm import tqdm

    bar = tqdm(
        total=args.total_timesteps,
        initial=min(global_step, args.total_timesteps),
        unit="step",
        dynamic_ncols=True,
        disable=not main_rank,
    )
    obs, info = train_env.reset(
        seed=env_seeds(args.seed + global_step, train_env.task_ids, args.envs_per_task)
    )
    to_device = HostToDevice(device)  # each step's observations go to the device once, for acting and replay
    obs = to_device(obs) if pixels is None else pixels.reset(obs, info)  # the networks' observation [s(, f)]
    while global_step < args.total_timesteps:
        if global_step < learning_starts:
            action = np.random.uniform(-1.0, 1.0, (local_envs, envs.MAX_ACTION_DIM)).astype(np.float32)
        else:
            action = agent.act(obs, task_t, explore=True).cpu().numpy()
        next_obs, reward, terminated, truncated, infos = train_env.step(action)
        if "final_info" in infos:
            info = infos["final_info"]
            train_scores += [float(info["score"][j]) for j in np.flatnonzero(info["_score"])]
        final_obs = infos.get("final_obs")
        if pixels is not None:
            next_obs, final_obs = pixels.step(next_obs, infos, terminated | truncated)
        else:
            next_obs = to_device(next_obs)
        buffer.add(obs, action * masks, reward, terminated, truncated, final_obs)
        obs = next_obs
        global_step += num_envs  # every rank counts the steps of all ranks' envs
        bar.update(num_envs)

        if global_step >= learning_starts:
            counters["update_tokens"] += num_envs * args.utd
            while counters["update_tokens"] >= 1.0:
                counters["update_tokens"] -= 1.0
                batch = buffer.sample(args.batch_size // dist.world_size)  # this rank's share of the batch
                for k, v in agent.update(batch).items():
                    # a copy first: under --cudagraphs v is the graph's output, rewritten by the next update
                    sums[k] = sums[k] + v if k in sums else v.clone()
                    counts[k] = counts.get(k, 0) + 1

        if global_step >= counters["next_log"]:
            counters["next_log"] = next_multiple(global_step, args.log_every)
            sps = (global_step - log_step) / max(time.time() - log_time, 1e-9)
            log_time, log_step = time.time(), global_step
            means = torch.stack([sums[k] / counts[k] for k in sums]) if sums else None
            if means is not None and dist.world_size > 1:  # the mean over ranks, in one collective
                tdist.all_reduce(means)
                means /= dist.world_size
            values = dict(zip(sums, means.tolist() if sums else [], strict=True))
            sums, counts = {}, {}
            if main_rank:
                train_score = float(np.mean(train_scores)) if train_scores else float("nan")
                row = dict(step=global_step, wallclock_s=round(elapsed0 + time.time() - start_time, 2), sps=round(sps, 1),
                           avg_score=train_score, updates=agent.num_updates, policy_scale=agent.q_scale.item())  # fmt: skip
                row.update({k: values.get(k, float("nan")) for k in LOG_COLUMNS if k not in row})
                train_log.write(row)
                for k in LOG_COLUMNS[2:]:
                    if not math.isnan(row[k]):
                        group = "losses" if k.endswith(("loss", "norm")) else "charts"
                        writer.add_scalar(f"{group}/{k}", row[k], global_step)
                bar.set_postfix(sps=f"{sps:.0f}", score=f"{avg_score:.3f}")
            train_scores = []

        if global_step >= counters["next_eval"]:
            counters["next_eval"] = next_multiple(global_step, eval_every)
            avg_score, last_eval_step = run_evaluation(global_step), global_step
            bar.set_postfix(score=f"{avg_score:.3f}")
        if global_step >= counters["next_save"] and global_step < args.total_timesteps:
            counters["next_save"] = next_multiple(global_step, save_every)
            save(global_step)
    bar.close()

    if last_eval_step != global_step:
        avg_score = run_evaluation(global_step)
    save(global_step)
    if not weights_identical(agent, dist):
        raise SystemExit(
            f"{Path(__file__).name}: error: the {dist.world_size} ranks' network weights diverged"
        )
    train_env.close()
    eval_env.close()
    if not main_rank:
        return
    if args.save_features:
        if features is None:
            print("--save-features: no probe set yet (the run ended in the seeding phase); nothing written")
        else:
            np.savez(run_dir / "features.npz", **{k: v.float().cpu().numpy() for k, v in features.items()},
                     task_ids=probe["task"].cpu().numpy().astype(np.int64), task_names=np.array(tasks, dtype=str))  # fmt: skip
    writer.close()
    if args.track:
        wandb.finish()
    if dist.world_size > 1:
        print(f"weights identical on all {dist.world_size} ranks")
    print(f"final: step={global_step} avg_score={avg_score:.3f}")


if __name__ == "__main__":
    main()
