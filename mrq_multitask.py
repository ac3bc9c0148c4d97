"""Multitask MR.Q: model-based representations for Q-learning, conditioned on language task embeddings.

MR.Q (Fujimoto et al., 2025, "Towards General-Purpose Model-Free Reinforcement Learning") learns a state
encoder zs = f(s) and a state-action encoder zsa = g(zs, za(a)) whose linear "model head" predicts the next
latent, the reward and termination. The value functions and the deterministic policy are ordinary TD3-style
networks that act on these frozen-for-RL embeddings, so the model is used only to shape the representation
(no planning). The multitask port (ScaleMRL, Obando-Ceron et al.; evaluated on MMBench mixtures against Newt,
Hansen et al., 2025) conditions f and the policy on a frozen task embedding e, trains on one env per task
with per-task discounts and action masks, and replaces the hard target copies by EMA targets.

Losses (B = batch, H_e = enc horizon, H_q = Q horizon, m_t = prod_{j<t} (1 - d_j) masks after terminations,
sg = no gradient, bar = target network):

    L_enc = sum_{t<H_e} m_t * [ w_dyn * ||zhat_{t+1} - sg(fbar(s_{t+1}, e))||^2
                                + w_r * CE(rhat_t, twohot(r_t)) + w_d * (dhat_t - d_t)^2 ],
            zhat_0 = f(s_0, e), (dhat_t, zhat_{t+1}, rhat_t) = head(g(zhat_t, a_t))
    y     = [ sum_{t<H_q} gamma_k^t m_t r_t + m_{H_q} gamma_k^{H_q} * sbar * min_{2 of num_q} Qbar(gbar(zbar, a')) ] / s,
            zbar = fbar(s_{H_q}, e), a' = mask_k * clip(pibar(zbar, e) + clip(N(0, 0.2^2), +-0.3), +-1)
    L_Q   = mean_i Huber(Q_i(sg zsa), y)  (twin scalar, original)   or   mean_i CE(Q_i(sg zsa), twohot(y))
    L_pi  = -mean(Q_avg(g(sg zs, a)) / S) + w_pre * mean_valid(pre^2),  a = mask_k * tanh(pre), pre = pi(sg zs, e)

s / sbar are MR.Q's reward scale (mean |r| of the buffer, refreshed every target period, target one period
behind); S is Newt's RunningScale (EMA of the P95-P5 range of the batch Q, at least 1).

Replay: one buffer on the training device for all envs (a ring per env, each step stored once, observations at
the mixture's widest native size; an episode's last observation gets a record of its own), windows of
consecutive steps inside an episode. `--sampling episodes` (mmbench) is the rule of torchrl's SliceSampler that
Newt and ScaleMRL use: a stored episode uniformly (the one still being collected counts once it has a complete
window), then a window start uniformly inside it, so at equal steps per env a task's share of a batch is
proportional to 1 / its episode length. `--sampling windows` (original) is MR.Q's: uniform over all valid window starts, or with
`--prioritized` LAP, p = max_i |Q_i - y| clipped below at min_priority, raised to alpha, new steps entering at
the running maximum. LAP goes with windows only (its priorities are per start; choosing the episode first would
overrule them). At start the run prints the buffer's bytes and device and refuses, before any env is built, a
buffer that does not fit in 90% of the device's free memory.

Task input: `--embedding` (mmbench by default: MMBench's own 512-d vectors, so runs compare with the paper's and
Newt's) is concatenated to the encoder's and the policy's inputs, and the networks take the padded 128-d
observation and 16-d action (finetuning on other tasks keeps the shapes). A single-task run under
`--preset original` builds MR.Q's own networks instead (`--native-shapes`: the task's own observation and action
sizes, no task input; same parameter count as facebookresearch/MRQ, 3,847,237 on cartpole-balance).

Pixels (`--obs rgb`, Newt's and MMBench's obs=rgb): every env renders a 224 x 224 frame at each reset and step
(`envs.make_multitask_env(render_size=224)`) and a frozen pretrained DINOv2 (`--vision-model`: facebook/dinov2-base
from the local Hugging Face cache by default, or a folder with config.json and the weights; never downloaded, and
missing weights stop the run before any env is built, in one line) turns the frames of the new observations and of
the finished episodes' last states into 768-d CLS features: one batch per env step on the training device, no
gradients, float32 as Newt (`--vision-bf16`: bf16 autocast, CUDA only). `--frame-stack k` concatenates each env's
last k feature vectors (Newt stacks features, not frames; default 1; a new episode starts from its first repeated).
What the networks see is what Newt's encoder sees (tdmpc2/common/world_model.py `encode`: the state, the task
embedding and the rgb features concatenated into the one state encoder): f takes [s, phi, e] (the padded 128-d
state, the 768k-d features, the task embedding) in its first layer, which grows by 768k x its width; zsa, the model
head, Q and the policy read zs and do not change, and the dynamics loss predicts f's latent of the next [s, phi].
The replay stores features, not pixels: a record's observation is the state at the mixture's widest native width
followed by the features (at the defaults 367 B per dmcontrol transition under state, 3,439 B under rgb; 567 / 3,639
B for the 200-task soup). `--native-shapes` refuses `--obs rgb` (MR.Q's own pixel networks are a CNN on raw stacked
frames, not an MLP on DINOv2 features), so a single task under `--preset original --obs rgb` keeps the padded
networks. The encoder is in no checkpoint (it is frozen); config.json's `vision` has its name, parameter count and
feature dimension. `--obs state` (the default) is unchanged: no rendering, the same numbers.

Videos (`--capture-video`, state or rgb runs): at every `--video-every`-th evaluation (evaluation n is the one at
step n x eval_every; the last of a run and --eval-only always record) the first evaluation episode of each task goes
to `videos/<task>/step_N.mp4` in the run dir: T frames of 224 x 224 for a T-step episode, the reset frame first and
each frame the state an action was taken in (the state after the last action is not shown). Under --obs rgb these
are the frames the encoder sees; a state run renders on demand only the recorded envs during that episode. The same
episodes go to TensorBoard (`videos/<task>`) when SummaryWriter.add_video can run (it needs moviepy 1.x, which is not
in requirements.txt; without it the run says so in one line at start) and, with --track, to W&B as the MP4 files.

GPU path (the update, not the simulator, sets the wall-clock: `--utd 2` on 21 envs is 42 updates per env step):
the replay and its sampling live on the training device, each env step's observations go up once (through a
pinned host buffer and a non-blocking copy on CUDA) and serve both acting and the replay, and neither the update
nor acting reads anything back. `--compile` compiles the whole update as two functions of tensors, `update` (the
EMA schedule's encoder step, the value step, the policy step, the target EMA, the policy scale) and
`encoder_update` (the hard-target bursts' steps), forward, backward, clip and optimiser step included (graph
breaks at backward, as LeanRL), and acting. `--cudagraphs` (CUDA, one process) replays each of them as a CUDA
graph per (arguments, shapes) after 3 eager warm-up calls: capturable optimisers, static input copies of the
sampled batch, every state updated in place, no host sync (checked in tests/test_mrq.py under
torch.cuda.set_sync_debug_mode("error") on CUDA); sampling stays eager on the device (the episode table grows).
What stays outside: the period start (reward-scale refresh, hard copy, the burst's choice of cached latents),
LAP's priority write, the counters. `--matmul-precision high` allows TF32; `--bf16` runs the forward passes under
bf16 autocast (weights, gradients and optimiser state stay float32; off by default, the references are float32).
`benchmarks/gpu_check.sh` measures these modes on one GPU.

Checkpoints: `checkpoints/step_N.pt` holds networks, optimisers, scales, counters and RNG states; `latest.pt`
holds the same plus the replay buffer, and only it can resume a run. `--finetune` and `--eval-only` read either.

Several GPUs (torchrun, data parallel):

    torchrun --nproc-per-node 4 mrq_multitask.py --suite dmcontrol --model-size large --utd 2
    torchrun --nnodes 2 --nproc-per-node 8 --rdzv-backend c10d --rdzv-endpoint HOST:29500 mrq_multitask.py --suite dmcontrol

One process per device (NCCL on CUDA, LOCAL_RANK picks the GPU; gloo on CPU); without torchrun nothing changes.
Rank r steps tasks r, r + W, ... (W processes; each env with its single-process seeds) into a replay of its own
(the single-process rings of those envs), seeds its RNGs with --seed + r and starts from rank 0's networks.
Every count and schedule (env steps, --utd, learning starts, evaluations, checkpoints) is over all ranks' envs,
so every rank takes the same updates at the same steps. --batch-size is the global batch: each rank samples
batch_size / W windows from its own buffer, so its tasks get 1/W of every batch (as Newt's multi-GPU trainer;
one process samples every task from one buffer instead). Gradients are averaged over the ranks (one flat
all-reduce per optimiser step, before the clip), and what an update reads from the whole batch or buffer is
reduced: the policy's running scale (P5/P95 of every rank's Q), MR.Q's reward scale (sum and count of |r| of
every buffer; the target scale is the previous one), the done-loss switch (a termination stored on any rank) and
LAP's running max priority; so a distributed update is the single-process update on the concatenated batch, and
the hard-target bursts take the same number of encoder steps on every rank (each rank's target-latent cache is
its own buffer's, from the same target encoder). Rank 0 alone prints and writes files; evaluation runs on every
rank for its tasks and rank 0 writes every task's row; train.csv's metrics are the means over the ranks; the
probe states of the representation metrics are drawn per rank and gathered. `step_N.pt` is rank 0's (networks,
optimisers, scales, counters) plus `world_size`; in `latest.pt` the replay and RNG entries are lists by rank. A
resume needs the same world size (rank 0 reads the file and sends each rank its share); `--finetune` and
`--eval-only` read a distributed checkpoint in one process (or under torchrun). At the end every rank checks
that its weights equal rank 0's bit for bit (`weights identical on all W ranks`). Under --obs rgb every rank
renders and encodes its own envs' frames with its own frozen copy of the vision encoder on its device. Videos: each
rank records its own tasks' episodes and sends them to rank 0 as MP4 bytes (a few hundred kB per task, encoded in a
scratch folder), which writes every task's file and logs them (raw frames would be ~75 MB per 500-step task).

Presets (`--preset`; every value is a flag of its own that overrides it; `config.json` has the resolved ones):

| value                        | mmbench (ScaleMRL, tdmpc2/config.py)   | original (facebookresearch/MRQ, MRQ.py) |
|------------------------------|----------------------------------------|-----------------------------------------|
| arch                         | newt: NormedLinear+Mish, SimNorm zs,   | mrq: affine-free LN + ELU (policy ReLU), |
|                              | trunc-normal(0.02) init                | zs = LN+ELU, Xavier (ReLU gain) init     |
| Q                            | num_q from size, 101 symlog bins, CE   | twin scalar, Huber                      |
| reward two-hot               | 101 bins, symlog space                 | 65 symexp bins, raw-space interpolation |
| targets                      | EMA, tau 0.01, every update            | hard copy every 250 updates, with a     |
|                              | (one encoder update per RL update,     | burst of 250 encoder updates on fresh   |
|                              | on the same batch)                     | samples at each copy                    |
| value normalisation          | newt (RunningScale in the policy loss) | mrq (lagged buffer mean |r|)            |
| batch / buffer (transitions) | 1024 / 10M                             | 256 / 1M                                |
| replay sampling              | episodes (torchrl SliceSampler)        | windows, LAP                            |
| enc / Q horizon              | 5 / 5                                  | 5 / 3                                   |
| lr / enc lr scale / wd       | 3e-4 / 0.3 / 1e-4                      | 3e-4 / 1/3 (enc 1e-4) / 1e-4            |
| grad clip enc / value        | 20 / 20                                | off / 20                                |
| utd                          | 0.075                                  | 1                                       |
| discount                     | per task (envs.py)                     | 0.99                                    |
| learning starts              | 5 x num_envs x longest episode         | 10,000                                  |
| LAP prioritisation           | off (ScaleMRL samples episodes; with   | on (alpha 0.4, min priority 1)          |
|                              | the unnormalised distributional Q the  |                                         |
|                              | min priority 1 would be arbitrary)     |                                         |
| networks                     | padded 128/16 in, task embedding input | one task: native sizes, no task input   |
| total timesteps              | 10M                                    | 500k (MR.Q's DMC budget)                |
| shared by both               | exploration 0.2, target noise 0.2 clipped at 0.3, dyn/reward/done weights 1/0.1/0.1, |
|                              | pre-activation weight 1e-5, za 256, two-hot range [-10, 10]                          |

Model sizes (Newt's table, tdmpc2/common/__init__.py). `newt` layout: encoder max(num_enc_layers-1, 1) hidden
layers of enc_dim, zsa/policy/Q 2 hidden of mlp_dim, zs = zsa = latent_dim. `mrq` layout (original MR.Q at
base = 512 everywhere): encoder 2 hidden of mlp_dim, Q 3 hidden of mlp_dim, zs = zsa = latent_dim, twin Q.

| size   | enc_dim | mlp_dim | latent_dim | num_enc_layers | num_q (newt) |
|--------|---------|---------|------------|----------------|--------------|
| small  | 128     | 256     | 384        | 2              | 3            |
| base   | 256     | 512     | 512        | 2              | 5            |
| large  | 1024    | 1024    | 512        | 3              | 5            |
| xlarge | 2048    | 2048    | 704        | 4              | 7            |

Deviations, on purpose: the multi-step return masks rewards after a termination by the product of earlier
not-done flags (the original multiplies each reward by its own flag); a truncated episode keeps its last
complete window sampleable; replay actions are stored multiplied by the task's action mask, so padded dims
never reach za; the policy uses the mean of 2 random Q members also when num_q = 2 (ScaleMRL: member 0);
LAP priorities use the TD error of the replayed action (MR.Q's code reuses the Q of the policy's action).
A resumed run restarts the environments (env states are not saved); the buffer closes the open episodes.
The buffer is capped at what the run can fill (min(total_timesteps, buffer_size) transitions) and keeps at
least one whole episode per env; a window that runs past a termination repeats the episode's final record
(the losses mask it; the original reads the records that follow it in the ring). Newt stores an episode only once
it has ended; here the open episode's complete windows are sampleable too.

Usage:
    python mrq_multitask.py --tasks cartpole-balance --preset original
    python mrq_multitask.py --suite dmcontrol --model-size large --utd 2
    python mrq_multitask.py --suite dmcontrol --obs rgb --capture-video --video-every 5
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import io
import json
import os
import random
import subprocess
import sys
import time
import typing
from dataclasses import dataclass
from datetime import timedelta
from typing import Literal, NamedTuple

import numpy as np
import torch
import torch.distributed as tdist
import torch.nn as nn
import torch.nn.functional as F
import tyro

import envs


@dataclass
class Args:
    exp_name: str = "mrq_multitask"
    """name of the experiment (first part of the default run dir)"""
    suite: str = "dmcontrol"
    """MMBench suite to train on (dmcontrol, dmcontrol-ext, mujoco, metaworld)"""
    tasks: list[str] | None = None
    """explicit task list; overrides --suite; one task = a single-task run"""
    preset: Literal["mmbench", "original"] = "mmbench"
    """hyperparameter preset: the multitask MR.Q of the paper, or MR.Q's own single-task values"""
    model_size: Literal["small", "base", "large", "xlarge"] = "base"
    """network widths/depths (table in the module docstring)"""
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
    wandb_project: str = "mmbench"
    """W&B project"""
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
    discount: float | None = None
    """discount for every task (None: each task's own, from envs.py)"""
    enc_horizon: int = 5
    """steps of the latent-model unroll in the encoder loss"""
    q_horizon: int = 5
    """steps of the multi-step TD target"""
    lr: float = 3e-4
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


# fmt: off
PRESETS = {
    "mmbench": {},  # the Args defaults are the mmbench column
    "original": dict(arch="mrq", num_q=2, q_bins=0, reward_bins=65, twohot_symlog=False, value_norm="mrq",
                     target_update="hard", batch_size=256, discount=0.99, q_horizon=3, enc_lr_scale=1 / 3,
                     enc_grad_clip=0.0, utd=1.0, learning_starts=10_000, prioritized=True, sampling="windows",
                     buffer_size=1_000_000, total_timesteps=500_000),
}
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
METRICS = ("encoder_loss", "dyn_loss", "reward_loss", "done_loss", "value_loss", "policy_loss", "q_mean",
           "reward_scale", "policy_scale")
CHOICES = {"--preset": tuple(PRESETS), "--model-size": tuple(MODEL_SIZES), "--device": ("auto", "cpu", "cuda"),
           "--embedding": ("mmbench", "minilm", "clip", "onehot"), "--sampling": ("episodes", "windows"),
           "--obs": ("state", "rgb")}
# fmt: on


def network_dims(args: Args) -> dict:
    s = MODEL_SIZES[args.model_size]
    if args.arch == "mrq":
        return dict(enc_hidden=[s["mlp_dim"]] * 2, value_layers=3, mlp_dim=s["mlp_dim"], zs_dim=s["latent_dim"],
                    num_q=args.num_q or 2)  # fmt: skip
    return dict(enc_hidden=[s["enc_dim"]] * max(s["num_enc_layers"] - 1, 1), value_layers=2, mlp_dim=s["mlp_dim"],
                zs_dim=s["latent_dim"], num_q=args.num_q or s["num_q"])  # fmt: skip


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
    """tyro with the preset's values as defaults; choice errors are one line (tyro prints a box)."""
    argv = sys.argv[1:] if argv is None else argv
    pre = argparse.ArgumentParser(add_help=False)
    for flag in CHOICES:
        pre.add_argument(flag)
    known, _ = pre.parse_known_args(argv)
    for flag, choices in CHOICES.items():
        value = getattr(known, flag[2:].replace("-", "_"))
        if value is not None and value not in choices:
            fail(f"invalid {flag} '{value}'; valid: {', '.join(choices)}")
    preset = known.preset or "mmbench"
    return tyro_cli(argv, default=Args(preset=preset, **PRESETS[preset]))


def fail(msg: str):
    print(f"error: {msg}", file=sys.stderr)
    sys.exit(2)


# ==============================================================================================================
# Several processes (torchrun): the few collectives of data-parallel training
# ==============================================================================================================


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
    if dist.world_size == 1:
        return
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    _all_reduce_mean([p.grad for p in params], dist)


@torch.compiler.disable  # a collective: the compiled update breaks its graph here (torchrun only)
def _all_reduce_mean(grads: list[torch.Tensor], dist: Dist) -> None:
    flat = torch._utils._flatten_dense_tensors(grads)
    tdist.all_reduce(flat)
    flat /= dist.world_size
    torch._foreach_copy_(grads, torch._utils._unflatten_dense_tensors(flat, grads))


@torch.compiler.disable
def _all_gather(x: torch.Tensor, dist: Dist) -> torch.Tensor:
    out = x.new_empty((dist.world_size * x.shape[0], *x.shape[1:]))
    tdist.all_gather_single(out, x.contiguous())
    return out


def all_ranks(x: torch.Tensor, dist: Dist) -> torch.Tensor:
    """Every rank's x (same shape on all) concatenated along dim 0 in rank order; x itself in one process."""
    return x if dist.world_size == 1 else _all_gather(x, dist)


def all_reduce(x: torch.Tensor, dist: Dist, op: str = "sum") -> torch.Tensor:
    """x summed (or its maximum, op="max") over the ranks, on the device (no host sync); x in one process."""
    if dist.world_size == 1:
        return x
    x = x.clone()
    tdist.all_reduce(x, op=tdist.ReduceOp.SUM if op == "sum" else tdist.ReduceOp.MAX)
    return x


def broadcast_state(tensors: list[torch.Tensor], dist: Dist) -> None:
    """Rank 0's values of `tensors` (parameters, buffers, scales) on every rank, one broadcast each; at start."""
    if dist.world_size == 1:
        return
    with torch.no_grad():
        for tensor in tensors:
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
    """objs[r] (a list on rank 0) on rank r; `objs` itself in a single process."""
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


def weights_identical(tensors: list[torch.Tensor], dist: Dist) -> bool:
    """Whether every rank's `tensors` equal rank 0's bit for bit (True in a single process)."""
    if dist.world_size == 1:
        return True
    mine = torch._utils._flatten_dense_tensors([t.detach() for t in tensors])
    main = mine.clone()
    tdist.broadcast(main, src=0)
    same = torch.tensor([int(torch.equal(mine, main))], device=mine.device)
    tdist.all_reduce(same, op=tdist.ReduceOp.MIN)
    return bool(same.item())


def env_seeds(seed: int, task_ids: np.ndarray, envs_per_task: int) -> list[int]:
    """reset() seeds of a vector env that may hold only this rank's share of the envs: each env gets the seed
    it has in the single-process env (gymnasium's reset(seed=s) seeds sub-env j with s + j)."""
    index = np.asarray(task_ids) * envs_per_task + np.arange(len(task_ids)) % envs_per_task
    return (seed + index).tolist()


# ==============================================================================================================
# Building blocks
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
    than in_dim (the zero padding of the observations cut off): the missing columns would multiply zeros.
    With `feature_dim` (--obs rgb) the last feature_dim of the in_dim columns take x's last feature_dim entries
    (the image features) whatever the width of the state before them: x = [state, features].
    """

    def __init__(
        self, in_dim, hidden, out_dim, act, ln_affine, init, out_act=None, task_dim=0, feature_dim=0
    ):
        super().__init__()
        dims = [in_dim + task_dim, *hidden, out_dim]
        self.in_dim, self.task_dim, self.feature_dim = in_dim, task_dim, feature_dim
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))
        n_norms = len(hidden) + (out_act is not None)
        self.norms = nn.ModuleList(
            nn.LayerNorm(d, elementwise_affine=ln_affine) for d in dims[1 : 1 + n_norms]
        )
        self.act, self.out_act = ACTIVATIONS[act](), ACTIVATIONS[out_act]() if out_act else None
        for lin in self.linears:
            init_weight(lin.weight, init)
            nn.init.zeros_(lin.bias)

    def _features_linear(self, x):
        """W_x x for x = [state, features]: the state's columns from the left, the features' at in_dim's end."""
        w, k = self.linears[0].weight, self.feature_dim
        state, features = x[..., :-k], x[..., -k:]
        return F.linear(state, w[:, : state.shape[-1]]) + F.linear(
            features, w[:, self.in_dim - k : self.in_dim]
        )

    def forward(self, x, task=None, emb=None):
        first = self.linears[0]
        if self.task_dim:
            w = first.weight
            # an embedding lookup, not table[task]: the backward of advanced indexing is a serial
            # index_put (about 1.4 ms for 256 rows on 2 cores), the embedding backward ~0.06 ms
            h = (
                self._features_linear(x) if self.feature_dim else F.linear(x, w[:, : x.shape[-1]])
            ) + F.embedding(task, F.linear(emb, w[:, self.in_dim :], first.bias))
        elif self.feature_dim:
            h = self._features_linear(x) + first.bias
        else:
            h = first(x)
        for norm, lin in zip(self.norms, self.linears[1:], strict=False):
            h = lin(self.act(norm(h)))
        return self.out_act(self.norms[-1](h)) if self.out_act else h


class QEnsemble(nn.Module):
    """num_q MLPs on zsa evaluated together: stacked weights (E, in, out) and one batched matmul per layer."""

    def __init__(self, num_q, in_dim, hidden, layers, out_dim, act, ln_affine, init):
        super().__init__()
        dims = [in_dim] + [hidden] * layers + [out_dim]
        self.weights = nn.ParameterList(
            nn.Parameter(torch.empty(num_q, a, b)) for a, b in zip(dims[:-1], dims[1:], strict=True)
        )
        self.biases = nn.ParameterList(nn.Parameter(torch.zeros(num_q, 1, b)) for b in dims[1:])
        self.ln_w = nn.ParameterList(
            nn.Parameter(torch.ones(num_q, 1, hidden)) for _ in range(layers * ln_affine)
        )
        self.ln_b = nn.ParameterList(
            nn.Parameter(torch.zeros(num_q, 1, hidden)) for _ in range(layers * ln_affine)
        )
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


# ==============================================================================================================
# Networks
# ==============================================================================================================


def network_io(native_shapes: bool, obs_dim: int, action_dim: int, task_dim: int, rgb_dim: int = 0) -> dict:
    """Input/output widths of the networks. Padded (multitask): every MMBench task fits (obs 128, action 16) and
    the task embedding is an input, so a finetune on other tasks keeps the shapes; the run's narrower data skip
    the padded columns (MLP.forward, Encoder.zsa, Policy.forward). Native: MR.Q's own networks for one task.
    Under --obs rgb, `rgb` is the width of the stacked image features the state encoder also takes."""
    io = (dict(obs=obs_dim, action=action_dim, task=0) if native_shapes else
          dict(obs=envs.MAX_OBS_DIM, action=envs.MAX_ACTION_DIM, task=task_dim))  # fmt: skip
    return dict(io, rgb=rgb_dim) if rgb_dim else io


class Encoder(nn.Module):
    """zs = f(s, e), za = ELU(W a), zsa = g(zs, za), and the linear model head on zsa -> (done, next zs, reward)."""

    def __init__(self, dims: dict, arch: dict, io: dict, za_dim: int, reward_bins: int):
        super().__init__()
        zs, mlp, common = dims["zs_dim"], dims["mlp_dim"], (arch["act"], arch["ln_affine"], arch["init"])
        rgb = io.get("rgb", 0)  # --obs rgb: f(s, e) reads [state, image features] (Newt's encoder input)
        self.f = MLP(io["obs"] + rgb, dims["enc_hidden"], zs, *common, out_act=arch["zs_act"], task_dim=io["task"],
                     feature_dim=rgb)  # fmt: skip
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
        mlp = dims["mlp_dim"]
        self.net = MLP(dims["zs_dim"], [mlp, mlp], io["action"], arch["policy_act"], arch["ln_affine"],
                       arch["init"], task_dim=io["task"])  # fmt: skip

    def forward(self, zs, task, emb, mask):
        pre = self.net(zs, task, emb)[..., : mask.shape[-1]]  # outputs past the widest task act on nothing
        return pre.tanh() * mask, pre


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
    start: torch.Tensor  # (B,) flat buffer index of the window start (for priorities)
    idx: torch.Tensor  # (B, L+1) flat buffer indices of the window's records


class ReplayBuffer:
    """All envs in one device buffer: a ring of `capacity` records per env, flat index = env * capacity + slot.

    A record holds (obs_t, a_t, r_t, not_done_t) of one step; the last observation of an episode gets a record
    of its own, so no observation is stored twice. Observations are stored at the run's widest native size and
    actions at its widest action size (the networks skip the padding), flags as bools. `valid[i]` marks window
    starts whose `horizon` steps and following observation belong to one episode; the windows of a terminated
    episode's last steps stay valid (the losses mask what follows the termination) and `gather` repeats the
    episode's final record past it, so a window never reads another episode or an unwritten slot.

    Episode table: the valid starts of an episode are contiguous, so each stored episode with at least one of them
    is an entry (first remaining valid start, number of valid starts), kept per env in age order (a ring of
    entries, doubled when full). The host updates it on add (it knows every count: no device read) and writes the
    changed entries to the device copy that sampling reads; a ring overwriting an episode's first start moves it
    one slot on with one window less, so a partly overwritten episode keeps its remaining windows. Sampling an
    entry uniformly (episodes) or in proportion to its windows (uniform windows) is a cumulative sum over the
    entries, not over the records; LAP's per-start priorities need the cumulative sum over the records.
    """

    TABLE_START = 64  # entries per env to begin with

    def __init__(
        self, num_envs, capacity, horizon, env_tasks, obs_dim, action_dim, prioritized, sampling, device
    ):
        if capacity < horizon + 2:
            raise ValueError(f"a ring of {capacity} records cannot hold a window of {horizon} steps")
        n = num_envs * capacity
        self.num_envs, self.capacity, self.horizon, self.prioritized, self.sampling, self.device = (
            num_envs, capacity, horizon, prioritized, sampling, device)  # fmt: skip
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
        self._changed: list[tuple[np.ndarray, np.ndarray]] = []
        self._upload_table()

    @staticmethod
    def record_bytes(obs_dim: int, action_dim: int, prioritized: bool) -> int:
        """Bytes of one record: obs, action and reward (4 B per entry), 3 bool flags, a LAP priority."""
        return 4 * (obs_dim + action_dim + 1) + 3 + 4 * prioritized

    @staticmethod
    def sampling_bytes(prioritized: bool) -> int:
        """Scratch bytes per record while sampling: LAP's float weights and their cumulative sum (the episode
        table's scratch is per episode)."""
        return 8 if prioritized else 0

    TENSORS = ("obs", "action", "reward", "not_done", "is_step", "valid")
    HOST = ("pos", "ep_len", "count", "ep_start", "ep_windows", "oldest", "entries", "open_entry")

    def _tensors(self) -> dict[str, torch.Tensor]:
        names = self.TENSORS + (("priority",) if self.prioritized else ())
        return {k: getattr(self, k) for k in names}

    @property
    def nbytes(self) -> int:
        """Bytes of the records (the episode table on top is 12 B per entry)."""
        return sum(t.nbytes for t in self._tensors().values())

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

    def _touch(self, env: np.ndarray, entry: np.ndarray):
        self._changed.append((env, entry))

    def _write_table(self):
        if self.table_start.shape != self.ep_start.shape:  # the table grew: a new device copy
            self._upload_table()
            return
        if self._changed:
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
        self._touch(env, newest)

    def _overwrite(self, env: np.ndarray):
        """The slots at pos[env] are about to be overwritten (the rings wrapped): they stop being window starts,
        and an episode that started its windows there keeps the rest of them."""
        slot = self.pos[env]
        self.valid[self._t(self.base[env] + slot, torch.long)] = False
        env = env[self.entries[env] > 0]
        env = env[self.ep_start[env, self.oldest[env]] == self.pos[env]]
        if not len(env):
            return
        entry = self.oldest[env]
        self.ep_start[env, entry] = (self.ep_start[env, entry] + 1) % self.capacity
        self.ep_windows[env, entry] -= 1
        self._touch(env, entry)
        gone = env[self.ep_windows[env, entry] == 0]
        self.oldest[gone] = (self.oldest[gone] + 1) % self.ep_start.shape[1]
        self.entries[gone] -= 1
        self.open_entry[gone[self.entries[gone] == 0]] = (
            False  # it was the open episode (a ring < an episode)
        )

    # --- adding and sampling ---------------------------------------------------------------------------------
    def add(self, obs, action, reward, terminated, truncated, final_obs):
        """One vector-env step: obs[j] is the observation a_j was taken in; final_obs[j] ends an episode."""
        terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
        h = self.horizon
        every = np.arange(self.num_envs)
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

    def close_episodes(self):
        """After a resume the envs start new episodes; the open ones just stop (their tails stay unsampled)."""
        self.ep_len[:] = 0
        self.open_entry[:] = False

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

    def gather(self, start: torch.Tensor, length: int) -> Batch:
        env, slot = start // self.capacity, start % self.capacity
        offset = torch.arange(length + 1, device=self.device).expand(len(start), -1)
        ring = env.unsqueeze(1) * self.capacity
        final = ~take(self.is_step, ring + (slot.unsqueeze(1) + offset) % self.capacity)
        # past the episode's final record (a window after a termination) repeat that record: what follows it
        # in the ring belongs to another episode or was not written yet
        offset = torch.minimum(offset, (final.cumsum(1) == 0).sum(1, keepdim=True))
        idx = ring + (slot.unsqueeze(1) + offset) % self.capacity
        steps = idx[:, :length]
        return Batch(take(self.obs, idx), take(self.action, steps), take(self.reward, steps),
                     take(self.not_done, steps).float(), self.env_tasks[env], start, idx)  # fmt: skip

    def filled_records(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(obs, task) of every written record, env-major: record (env, slot) is row env * filled + slot."""
        rows = self.obs.view(self.num_envs, self.capacity, -1)[:, : self.filled].reshape(
            -1, self.obs.shape[1]
        )
        return rows, self.env_tasks.repeat_interleave(self.filled)

    def filled_row(self, idx: torch.Tensor) -> torch.Tensor:
        return idx // self.capacity * self.filled + idx % self.capacity

    def update_priority(self, start: torch.Tensor, priority: torch.Tensor, dist: Dist = Dist()):
        """LAP priorities of the sampled starts; the running maximum new steps enter at is over every rank's batch
        (one all_reduce MAX under torchrun), as one buffer's over the global batch."""
        self.priority[start] = priority
        self.max_priority = torch.maximum(self.max_priority, all_reduce(priority.max(), dist, "max"))

    def reward_scale(self, dist: Dist = Dist()) -> torch.Tensor:
        """MR.Q's mean |r| over the stored steps; under torchrun over every rank's buffer (one all_reduce of the
        sum and the count)."""
        total, count = (self.reward.abs() * self.is_step).sum(), self.is_step.sum()
        if dist.world_size > 1:  # float64: the counts of a 10M-transition buffer are not exact in float32
            total, count = all_reduce(torch.stack([total.double(), count.double()]), dist)
        return (total / count.clamp_min(1)).float().clamp_min(1e-8)

    @property
    def filled(self) -> int:
        return int(self.count.max())

    def state_dict(self) -> dict:
        """The filled part of every env's ring (a view of the live storage where no copy is needed: serialise it
        before the next add)."""

        def rows(t):
            part = t.view(self.num_envs, self.capacity, *t.shape[1:])[:, : self.filled]
            return part.cpu() if part.is_cuda else part.contiguous()

        return dict({k: rows(t) for k, t in self._tensors().items()}, capacity=self.capacity,
                    max_priority=self.max_priority.cpu(), terminates=self.terminates.cpu(),
                    **{k: getattr(self, k).copy() for k in self.HOST})  # fmt: skip

    def load_state_dict(self, sd: dict):
        shape = (sd["obs"].shape[0], sd["capacity"], sd["obs"].shape[2], sd["action"].shape[2])
        if shape != (self.num_envs, self.capacity, self.obs.shape[1], self.action.shape[1]):
            raise ValueError(f"checkpoint buffer has {shape[0]} envs x {shape[1]} records of obs {shape[2]} / action "
                             f"{shape[3]}, this one {self.num_envs} x {self.capacity} of {self.obs.shape[1]} / "
                             f"{self.action.shape[1]}")  # fmt: skip
        for k, t in self._tensors().items():
            if k in sd:  # a run that turns --prioritized on starts its priorities at 1
                t.view(self.num_envs, self.capacity, *t.shape[1:])[:, : sd[k].shape[1]] = sd[k].to(
                    self.device
                )
        for k in self.HOST:
            setattr(self, k, sd[k].copy())
        self._upload_table()
        self.max_priority.copy_(sd["max_priority"])
        self.terminates.copy_(sd["terminates"])


# ==============================================================================================================
# Agent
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


def two_members(num_q: int, device, generator: torch.Generator | None = None) -> torch.Tensor | None:
    """Two distinct random ensemble members (Newt's Q reduction); None (= all) for a twin Q.

    From the global RNG in a single process; under torchrun from `generator`, seeded alike on every rank, so all
    ranks evaluate the same two members without a collective (their global RNGs differ)."""
    if num_q == 2:
        return None
    if generator is None:
        return torch.randperm(num_q, device=device)[:2]
    return _members_from(num_q, generator)


@torch.compiler.disable  # a generator argument is outside what the compiled losses trace
def _members_from(num_q: int, generator: torch.Generator) -> torch.Tensor:
    return torch.randperm(num_q, generator=generator, device=generator.device)[:2]


def make_adamw(params, lr, wd, device, capturable: bool = False):
    """Fused AdamW; `capturable` (CUDA graphs) keeps its step counts on the device."""
    return torch.optim.AdamW(
        params, lr=lr, weight_decay=wd, fused=device.type in ("cuda", "cpu"), capturable=capturable
    )


def quantiles(x: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """torch.quantile(x, q) of a 1-D x without NaNs (linear rule, the same float32 arithmetic), all on the device:
    torch.quantile validates q on the host, which a CUDA graph cannot hold."""
    ranks = q * (x.shape[0] - 1)
    below = ranks.long()
    ordered = x.sort().values
    return ordered[below].lerp(ordered[ranks.ceil().long()], ranks - below)


class CudaGraphed:
    """`fn(*args)` replayed as one CUDA graph per key: the non-tensor arguments and the tensors' shapes and dtypes.

    The first `warmup` calls of a key run eagerly on a side stream (they create the optimisers' lazy state and the
    cuBLAS workspaces, and compile under --compile); the next call captures fn on static copies of its tensor
    arguments (a Batch's fields included) and replays the graph, so it updates as any call; later calls copy their
    tensors into those static inputs and replay. The outputs are the graph's own tensors, overwritten by the next
    call of the same key: read them before. fn must update its state in place (a rebound attribute would stay
    frozen in the graph) and must not sync with the host. Each graph has a memory pool of its own: graphs that
    share one could hand one graph's buffers (a gradient another capture dropped) to another's outputs.
    """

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
        with torch.cuda.graph(graph):
            out = self.fn(*static_args)
        self.graphs[key] = (graph, self._leaves(static_args), out)
        graph.replay()  # capturing ran nothing: this call's work
        return out


class HostToDevice:
    """One vector step's observations to the device in one copy: on CUDA through a pinned host buffer and a
    non-blocking copy (the buffer is rewritten only once the previous copy has read it), else as_tensor."""

    def __init__(self, device: torch.device):
        self.device, self.pinned, self.copied = device, None, None

    def __call__(self, x: np.ndarray) -> torch.Tensor:
        x = np.asarray(x, dtype=np.float32)
        if self.device.type != "cuda":
            return torch.tensor(x, device=self.device)  # a copy: the tensor outlives the env's next step
        if self.pinned is None or self.pinned.shape != x.shape:
            self.pinned, self.copied = torch.empty(x.shape, pin_memory=True), torch.cuda.Event()
        else:
            self.copied.synchronize()  # long done in the loop (an action was read back since)
        self.pinned.numpy()[...] = x
        out = self.pinned.to(self.device, non_blocking=True)
        self.copied.record()
        return out


class MRQAgent:
    """Online networks, their targets and optimizers, and the three update phases.

    Under torchrun (`dist`) each rank updates on its equal share of the global batch (batch_share rows): the
    gradients are averaged over the ranks before clipping and stepping, and every batch or buffer statistic an
    update reads (the policy's running scale, MR.Q's reward scale, the termination flag, LAP's max priority) is
    reduced over the ranks, so every rank takes the single-process step on the whole batch.
    """

    def __init__(
        self,
        args: Args,
        emb: np.ndarray,
        masks: np.ndarray,
        discounts: np.ndarray,
        obs_dim: int,
        device,
        dist: Dist | None = None,
        rgb_dim: int = 0,
    ):
        self.args, self.device, self.dist = args, device, dist or Dist()
        self.rgb_dim = (
            rgb_dim  # --obs rgb: observations are [state (obs_dim), stacked image features (rgb_dim)]
        )
        self.batch_share = args.batch_size // self.dist.world_size
        # under torchrun the ensemble members come from a generator seeded alike on every rank (two_members)
        self.member_gen = (
            torch.Generator(device=device).manual_seed(args.seed) if self.dist.world_size > 1 else None
        )
        self.dims, arch = network_dims(args), ARCHS[args.arch]
        self.set_tasks(emb, masks, discounts, obs_dim)
        self.nets = self._build(arch)
        self.targets = self._build(arch)
        for t, n in zip(self.targets, self.nets, strict=True):
            t.load_state_dict(n.state_dict())
            t.requires_grad_(False)
        self.encoder, self.value, self.policy = self.nets
        self.encoder_target, self.value_target, self.policy_target = self.targets
        self.online_params = [p for n in self.nets for p in n.parameters()]
        self.target_params = [p for n in self.targets for p in n.parameters()]
        self.encoder_params, self.value_params, self.policy_params = (list(n.parameters()) for n in self.nets)
        graphs = bool(args.cudagraphs)
        self.encoder_opt = make_adamw(
            self.encoder_params, args.lr * args.enc_lr_scale, args.weight_decay, device, graphs
        )
        self.value_opt = make_adamw(self.value_params, args.lr, args.weight_decay, device, graphs)
        self.policy_opt = make_adamw(self.policy_params, args.lr, args.weight_decay, device, graphs)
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
        # the update as functions of tensors only: `update` (one RL update with the EMA schedule's encoder step)
        # and `encoder_update` (the hard-target bursts' encoder steps); --compile compiles them whole, backward
        # and optimiser steps included, --cudagraphs replays them (and acting) as CUDA graphs
        self.update_fn, self.encoder_update_fn, self.act_fn = self._update, self._encoder_update, self._act
        if args.compile:
            self.update_fn, self.encoder_update_fn, self.act_fn = (
                torch.compile(f) for f in (self.update_fn, self.encoder_update_fn, self.act_fn))  # fmt: skip
        if args.cudagraphs:
            self.update_fn, self.encoder_update_fn, self.act_fn = (
                CudaGraphed(f) for f in (self.update_fn, self.encoder_update_fn, self.act_fn))  # fmt: skip

    def autocast(self):
        """--bf16: bf16 autocast of the forward passes (off: a no-op context, float32 as the references)."""
        # no cast-weight cache: a CUDA graph cannot hold autocast's cache across replays
        return torch.autocast(
            self.device.type, torch.bfloat16, enabled=bool(self.args.bf16), cache_enabled=False
        )

    def _build(self, arch: dict) -> tuple[Encoder, QEnsemble, Policy]:
        a, d = self.args, self.dims
        encoder = Encoder(d, arch, self.io, a.za_dim, a.reward_bins)
        value = QEnsemble(d["num_q"], d["zs_dim"], d["mlp_dim"], d["value_layers"], max(a.q_bins, 1), arch["act"],
                          arch["ln_affine"], arch["init"])  # fmt: skip
        return tuple(n.to(self.device) for n in (encoder, value, Policy(d, arch, self.io)))

    def set_tasks(self, emb, masks, discounts, obs_dim):
        """Task tables of the run; data widths are the widest task's (obs_dim, action_dim)."""
        self.obs_dim, self.action_dim = obs_dim, int(np.asarray(masks).sum(1).max())
        self.obs_width = obs_dim + self.rgb_dim  # what a record and the encoder's input hold
        self.io = network_io(
            bool(self.args.native_shapes), obs_dim, self.action_dim, np.shape(emb)[1], self.rgb_dim
        )
        self.emb = torch.as_tensor(emb, dtype=torch.float32, device=self.device)
        self.masks = torch.as_tensor(masks, dtype=torch.float32, device=self.device)[:, : self.action_dim]
        d = np.full(len(masks), self.args.discount) if self.args.discount is not None else discounts
        self.discounts = torch.as_tensor(d, dtype=torch.float32, device=self.device)

    def state_tensors(self) -> list[torch.Tensor]:
        """Every tensor an update reads besides the optimiser states: parameters and buffers of the networks and
        their targets, and the scales (what broadcast_state sends and weights_identical compares)."""
        modules = [t for n in self.nets + self.targets for t in (*n.parameters(), *n.buffers())]
        return modules + [self.reward_scale, self.target_reward_scale, self.policy_scale]

    def param_counts(self) -> dict:
        return {
            name: sum(p.numel() for p in n.parameters())
            for name, n in zip(("encoder", "value", "policy"), self.nets, strict=True)
        }

    # --- acting --------------------------------------------------------------------------------------------
    def _act(self, obs, task, explore: bool):
        mask = self.masks[task]
        with self.autocast():
            action, _ = self.policy(
                self.encoder.zs(obs[:, : self.obs_width], task, self.emb), task, self.emb, mask
            )
        action = action.float()
        if explore:
            action = (action + torch.randn_like(action) * self.args.exploration_noise).clamp(-1, 1) * mask
        return action

    @torch.no_grad()
    def act(self, obs: torch.Tensor, task: torch.Tensor, explore: bool) -> torch.Tensor:
        return self.act_fn(obs, task, explore)

    # --- losses (pure functions of the batch and the current weights) --------------------------------------
    def _encoder_loss(self, b: Batch, terminates, target_zs=None):
        a, h = self.args, self.args.enc_horizon
        task = b.task.unsqueeze(1).expand(-1, h)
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

    def _decode_q(self, q):
        return q.squeeze(-1) if self.args.q_bins == 0 else self.q_twohot.decode(q)

    def _value_loss(self, b: Batch, target_zs_h, reward_scale, target_reward_scale):
        a, h = self.args, self.args.q_horizon
        with torch.no_grad():
            gamma = self.discounts[b.task]
            mask = self.masks[b.task]
            if target_zs_h is None:
                target_zs_h = self.encoder_target.zs(b.obs[:, h], b.task, self.emb)
            noise = (torch.randn_like(b.action[:, 0]) * a.target_policy_noise).clamp(
                -a.noise_clip, a.noise_clip
            )
            next_a, _ = self.policy_target(target_zs_h, b.task, self.emb, mask)
            next_a = (next_a + noise).clamp(-1, 1) * mask
            pair = two_members(self.value.num_q, self.device, self.member_gen)
            next_q = (
                self._decode_q(self.value_target(self.encoder_target.zsa(target_zs_h, next_a), pair))
                .min(0)
                .values
            )
            ret, boot = multi_step_return(b.reward[:, :h], b.not_done[:, :h], gamma)
            y = (ret + boot * next_q * target_reward_scale) / reward_scale
            zs = self.encoder.zs(b.obs[:, 0], b.task, self.emb)
            zsa = self.encoder.zsa(zs, b.action[:, 0])
        q = self.value(zsa)
        if a.q_bins == 0:
            loss = F.smooth_l1_loss(q.squeeze(-1), y.expand(q.shape[0], -1))
        else:
            loss = self.q_twohot.cross_entropy(q, y.expand(q.shape[0], -1)).mean()
        td = (self._decode_q(q.detach()) - y).abs().max(0).values
        return loss, zs, td, y

    def _policy_loss(self, zs, task, policy_scale):
        mask = self.masks[task]
        action, pre = self.policy(zs, task, self.emb, mask)
        q = self._decode_q(
            self.value(
                self.encoder.zsa(zs, action), two_members(self.value.num_q, self.device, self.member_gen)
            )
        )
        q = q.mean(0)
        if self.args.value_norm == "newt":  # RunningScale: updated with this batch first, then applied
            # P5 / P95 of the global batch: every rank's share of Q, gathered (all_ranks) under torchrun
            lo, hi = quantiles(all_ranks(q.detach().float(), self.dist), self.quantiles)
            policy_scale = torch.lerp(policy_scale, (hi - lo).clamp_min(1.0), self.args.tau)
        pre_pen = (pre**2 * mask).sum() / mask.sum()
        return (
            -(q / policy_scale).mean() + self.args.pre_activ_weight * pre_pen,
            policy_scale,
            q.detach().mean(),
        )

    # --- update phases (functions of tensors; every state they change is changed in place) ---------------
    def _step(self, opt, loss, params, clip: float, inputs=None):
        opt.zero_grad(set_to_none=True)
        loss.backward(inputs=inputs)
        average_gradients(params, self.dist)  # before the clip: the global batch's gradient is clipped
        if clip > 0:
            torch.nn.utils.clip_grad_norm_(params, clip)
        opt.step()

    def _encoder_update(self, b: Batch, terminates: torch.Tensor, target_zs=None):
        with self.autocast():
            loss, (dyn, rew, done), target_zs = self._encoder_loss(b, terminates, target_zs)
        self._step(self.encoder_opt, loss, self.encoder_params, self.args.enc_grad_clip)
        m = self.metrics
        for k, v in zip(
            ("encoder_loss", "dyn_loss", "reward_loss", "done_loss"), (loss, dyn, rew, done), strict=True
        ):
            m[k].copy_(v.detach())
        return target_zs

    def update_rl(self, b: Batch, target_zs_h=None):
        """Value step, then policy step on the updated value (encoder and value frozen for the policy)."""
        with self.autocast():
            loss, zs, td, y = self._value_loss(b, target_zs_h, self.reward_scale, self.target_reward_scale)
        self._step(self.value_opt, loss, self.value_params, self.args.value_grad_clip)
        with self.autocast():
            p_loss, policy_scale, q_mean = self._policy_loss(zs, b.task, self.policy_scale)
        # only the policy's gradients: none are accumulated into g and Q
        self._step(self.policy_opt, p_loss, self.policy_params, 0.0, inputs=self.policy_params)
        self.policy_scale.copy_(policy_scale.detach())
        m = self.metrics
        for k, v in (("value_loss", loss), ("policy_loss", p_loss), ("q_mean", q_mean),
                     ("reward_scale", self.reward_scale), ("policy_scale", self.policy_scale)):  # fmt: skip
            m[k].copy_(v.detach())
        return td.float()

    def _update(self, b: Batch, terminates: torch.Tensor) -> torch.Tensor:
        a = self.args
        target_zs_h = None
        if a.target_update == "ema":
            # the value step bootstraps from the same target encoder: reuse its latents
            target_zs = self._encoder_update(b, terminates)
            target_zs_h = target_zs[:, a.q_horizon - 1] if a.q_horizon <= a.enc_horizon else None
        td = self.update_rl(b, target_zs_h)
        if a.target_update == "ema":
            with (
                torch.no_grad()
            ):  # else autograd records it: the targets would grow a history, one node per update
                torch._foreach_lerp_(self.target_params, self.online_params, a.tau)
        return td

    def update_encoder(self, b: Batch, terminates: torch.Tensor, target_zs=None):
        """One encoder step (the hard-target bursts'; the EMA schedule's is part of `update`)."""
        return self.encoder_update_fn(b._replace(start=None, idx=None), terminates, target_zs)

    @torch.no_grad()
    def _target_latents(self, buffer: ReplayBuffer) -> torch.Tensor | None:
        """The burst's target encoder is fixed and no records arrive during it: when the buffer holds fewer
        records than the burst would encode, encode each record once instead (the same numbers, less work).
        Under torchrun each rank decides for its own buffer and batch share: the latents are the same either way
        (the target encoder is the same on every rank), so the choice changes only this rank's work."""
        a = self.args
        if buffer.num_envs * buffer.filled > a.target_update_freq * self.batch_share * a.enc_horizon:
            return None
        obs, task = buffer.filled_records()
        return torch.cat(
            [
                self.encoder_target.zs(o, t, self.emb)
                for o, t in zip(obs.split(16384), task.split(16384), strict=True)
            ]
        )

    def train_step(self, buffer: ReplayBuffer):
        """One RL update (plus the encoder work of its schedule) on this rank's batch share; no host syncs.

        Every rank calls it equally often (the update counts come from global counters), so the collectives of
        the period start (reward scale, the burst's batch_share-row encoder steps) line up across the ranks."""
        a = self.args
        horizon = max(a.enc_horizon, a.q_horizon)
        terminates = all_reduce(buffer.terminates, self.dist, "max")  # a termination stored by any rank
        if self.updates % a.target_update_freq == 0:
            if a.value_norm == "mrq":
                self.refresh_reward_scale(buffer.reward_scale(self.dist))
            if a.target_update == "hard":
                with torch.no_grad():
                    torch._foreach_copy_(self.target_params, self.online_params)
                cache = self._target_latents(buffer)
                for start in buffer.sample_starts(self.batch_share, a.target_update_freq):
                    b = buffer.gather(start, horizon)
                    rows = buffer.filled_row(b.idx[:, 1 : a.enc_horizon + 1])
                    target_zs = take(cache, rows) if cache is not None else None
                    self.update_encoder(b, terminates, target_zs)
        self.updates += 1
        b = buffer.gather(buffer.sample_starts(self.batch_share)[0], horizon)
        td = self.update(b, terminates)
        if a.prioritized:
            buffer.update_priority(b.start, lap_priority(td, a.min_priority, a.alpha), self.dist)

    def refresh_reward_scale(self, scale: torch.Tensor):
        """MR.Q's period start: the target scale takes the last period's, the scale the buffer's mean |r| now."""
        self.target_reward_scale.copy_(self.reward_scale)
        self.reward_scale.copy_(scale)

    def update(self, b: Batch, terminates: torch.Tensor) -> torch.Tensor:
        """The update on one batch (this rank's share under torchrun): the EMA schedule's encoder step, the value
        and policy steps, the EMA of the targets. Returns the TD errors of the batch (LAP's priorities)."""
        return self.update_fn(b._replace(start=None, idx=None), terminates)

    # --- checkpoints ---------------------------------------------------------------------------------------
    NETS = ("encoder", "value", "policy", "encoder_target", "value_target", "policy_target")

    def state_dict(self) -> dict:
        sd = {
            k: getattr(self, k).state_dict() for k in self.NETS + ("encoder_opt", "value_opt", "policy_opt")
        }
        sd.update(reward_scale=self.reward_scale, target_reward_scale=self.target_reward_scale,
                  policy_scale=self.policy_scale, updates=self.updates, metrics=self.metrics)  # fmt: skip
        return sd

    def load_state_dict(self, sd: dict, weights_only: bool = False):
        for k in self.NETS if not weights_only else self.NETS[:3]:
            getattr(self, k).load_state_dict(sd[k])
        if weights_only:  # fresh targets, optimizers and statistics on the new tasks
            for t, n in zip(self.targets, self.nets, strict=True):
                t.load_state_dict(n.state_dict())
            return
        for k in ("encoder_opt", "value_opt", "policy_opt"):
            opt = getattr(self, k)
            opt.load_state_dict(sd[k])
            for group in opt.param_groups:  # loading adopts the saved flag: this run's --cudagraphs decides
                group["capturable"] = bool(self.args.cudagraphs)
        for k in ("reward_scale", "target_reward_scale", "policy_scale"):
            getattr(self, k).copy_(sd[k])
        self.updates = sd["updates"]
        for k, v in sd["metrics"].items():
            self.metrics[k].copy_(v)


# ==============================================================================================================
# Representation and training-dynamics metrics (read at each evaluation on a fixed probe set of replay states)
# ==============================================================================================================

NET_NAMES = ("actor", "critic", "encoder")
DORMANT_TAUS = (0.0, 0.025)
REPR_METRICS = ("srank_zs", "pca95_zs") + tuple(
    f"dormant_tau{t:g}_{n}" for n in NET_NAMES for t in DORMANT_TAUS
)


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
    """Up to `size` stored states per task of the buffer's envs (under torchrun: this rank's tasks), uniformly over
    the task's written records (None until every task has some).

    Drawn with a generator of its own, so the training's random streams are the same with or without a probe.
    """
    gen = torch.Generator().manual_seed(seed)
    count = torch.as_tensor(buffer.count)
    slot = torch.arange(buffer.capacity)
    written = (slot < count.unsqueeze(1)).flatten()  # (envs * capacity,), flat index = env * capacity + slot
    env_task = torch.as_tensor(buffer.env_tasks.cpu()).repeat_interleave(buffer.capacity)
    picks = []
    for k in torch.unique(env_task).tolist():
        idx = torch.nonzero(written & (env_task == k)).squeeze(1)
        if len(idx) == 0:
            return None
        picks.append(idx[torch.randperm(len(idx), generator=gen)[:size]])
    idx = torch.cat(picks).to(buffer.device)
    return dict(obs=buffer.obs[idx].clone(), task=buffer.env_tasks[idx // buffer.capacity].clone())


def gather_probe(probe: dict | None, dist: Dist, device) -> dict | None:
    """Every rank's probe (its own tasks) on every rank, in task order: the metrics are over every task. None
    until every rank has drawn one; the probe itself in a single process."""
    if dist.world_size == 1:
        return probe
    parts = [None] * dist.world_size
    mine = None if probe is None else {k: v.cpu() for k, v in probe.items()}
    tdist.all_gather_object(parts, mine, group=dist.group)
    if any(part is None for part in parts):
        return None
    task = torch.cat([part["task"] for part in parts])
    order = torch.sort(task, stable=True).indices
    obs = torch.cat([part["obs"] for part in parts])
    return dict(obs=obs[order].to(device), task=task[order].to(device))


@torch.no_grad()
def probe_metrics(agent: MRQAgent, probe: dict) -> tuple[dict, torch.Tensor]:
    """srank / 95%-d of zs and the dormant fractions of actor, critic and encoder on the probe; also returns zs."""
    obs, task = probe["obs"][:, : agent.obs_width], probe["task"]
    enc, pol, val = agent.encoder, agent.policy, agent.value
    modes = [n.training for n in agent.nets]
    for n in agent.nets:
        n.eval()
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
    for n, m in zip(agent.nets, modes, strict=True):
        n.train(m)
    return out, zs


# ==============================================================================================================
# Pixels (--obs rgb) and videos (--capture-video)
# ==============================================================================================================

VIDEO_FPS = 15


class PixelObservations:
    """--obs rgb: the networks' observation [state, stacked image features] of a vector env made with render_size.

    Every reset and step encodes, in one batch on the training device (no gradients), the frames of the new
    observations (`infos["rgb"]`) and with `final` those of the finished episodes' last states (the rows of
    `infos["final_rgb"]` of the envs that finished), pushes them into the per-env FeatureStack and returns device
    tensors: the observations and, when an episode finished, the final observations the replay stores."""

    def __init__(self, encoder, num_envs: int, frame_stack: int, obs_dim: int, device: torch.device):
        self.encoder, self.obs_dim, self.device = encoder, obs_dim, device
        self.stack = envs.FeatureStack(num_envs, frame_stack, encoder.feature_dim, device)

    def _cat(self, state, features: torch.Tensor) -> torch.Tensor:
        state = torch.as_tensor(np.asarray(state)[:, : self.obs_dim], dtype=torch.float32, device=self.device)
        return torch.cat([state, features], 1)

    def reset(self, obs, infos) -> torch.Tensor:
        return self._cat(obs, self.stack.reset(self.encoder.encode(infos["rgb"])))

    def step(self, obs, infos, done: np.ndarray, final: bool = True):
        """(observations, final observations or None) after a vector-env step whose episodes `done` ended."""
        n, ended = len(obs), np.flatnonzero(done) if final else np.zeros(0, np.int64)
        frames = infos["rgb"] if not len(ended) else np.concatenate([infos["rgb"], infos["final_rgb"][ended]])
        features = self.encoder.encode(frames)
        last = None
        if len(ended):
            last = torch.zeros_like(features[:n])
            last[torch.as_tensor(ended, device=self.device)] = features[n:]
        stacked, last_stacked = self.stack.step(features[:n], torch.as_tensor(np.asarray(done)), last)
        return self._cat(obs, stacked), None if last_stacked is None else self._cat(
            infos["final_obs"], last_stacked
        )


def load_vision(args: Args, device: torch.device):
    """The frozen DINOv2 of --obs rgb on the training device (NotAvailableError: the weights are not here)."""
    return envs.VisionEncoder(
        args.vision_model, device=device, dtype=torch.bfloat16 if args.vision_bf16 else None
    )


def tensorboard_video_ok() -> bool:
    """SummaryWriter.add_video needs moviepy 1.x (it imports moviepy.editor, which moviepy 2 removed)."""
    try:
        import moviepy.editor  # noqa: F401
    except Exception:  # not installed, or a moviepy without the editor module
        return False
    return True


def mp4_bytes(frames: np.ndarray) -> bytes:
    """An episode's (T, H, W, 3) frames as MP4 bytes (encoded in a scratch folder: rank 0 writes the run's files)."""
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        return envs.write_video(os.path.join(folder, "episode.mp4"), frames, VIDEO_FPS).read_bytes()


# ==============================================================================================================
# Evaluation
# ==============================================================================================================


def pad_actions(action: np.ndarray) -> np.ndarray:
    """The run's action width -> the multitask env's MAX_ACTION_DIM (the envs drop the padding again)."""
    out = np.zeros((len(action), envs.MAX_ACTION_DIM), dtype=np.float32)
    out[:, : action.shape[1]] = action
    return out


def evaluate(agent: MRQAgent, vec, episodes: int, seed: int, pixels: PixelObservations | None = None,
             video: bool = False) -> tuple[list[dict], dict[str, np.ndarray]]:  # fmt: skip
    """Deterministic actions until every sub-env finished `episodes` episodes; one row per task of the env (under
    torchrun the env holds this rank's tasks only), each env reset with its single-process seed.

    With `video`, also each task's first episode (of its first env) as (T, 224, 224, 3) uint8 frames, T = the
    episode's length: the state each action was taken in, the reset frame first (the state after the last action
    is not shown). Frames come from `infos["rgb"]` under --obs rgb, else are rendered on demand for those envs
    during that episode only."""
    obs, infos = vec.reset(seed=env_seeds(seed, vec.task_ids, 1))
    if pixels is not None:
        obs = pixels.reset(obs, infos)
    task = torch.as_tensor(vec.task_ids, device=agent.device)
    count = np.zeros(vec.num_envs, dtype=np.int64)
    results = {k: [] for k in np.unique(vec.task_ids)}
    recorded: dict[int, int] = {}  # task -> the env whose first episode is recorded (the task's first env)
    for j, k in enumerate(vec.task_ids.tolist() if video else []):
        recorded.setdefault(k, j)
    recording = np.zeros(vec.num_envs, dtype=bool)
    recording[list(recorded.values())] = True
    frames: list[list[np.ndarray]] = [[] for _ in range(vec.num_envs)]
    while (count < episodes).any():
        if recording.any():
            ids = np.flatnonzero(recording)
            shot = infos["rgb"][ids] if pixels is not None else vec.render_rgb(envs.RENDER_SIZE, ids)
            for j, frame in zip(ids, shot, strict=True):
                frames[j].append(frame)
        action = agent.act(torch.as_tensor(obs, device=agent.device), task, explore=False)
        obs, _, term, trunc, infos = vec.step(pad_actions(action.cpu().numpy()))
        if pixels is not None:
            obs, _ = pixels.step(obs, infos, term | trunc, final=False)
        recording &= ~(term | trunc)
        if "final_info" in infos:
            fi = infos["final_info"]
            for j in np.flatnonzero(fi["_score"]):
                if count[j] < episodes:
                    results[vec.task_ids[j]].append(
                        (fi["episode_return"][j], fi["score"][j], fi["success"][j])
                    )
                    count[j] += 1
    rows = []
    for k, res in results.items():
        name = vec.task_names[k]
        ret, score, success = np.mean(np.asarray(res, dtype=np.float64), axis=0)
        rows.append(
            dict(task=name, suite=envs.TASKS[name].suite, episode_return=ret, score=score, success=success)
        )
    videos = {vec.task_names[k]: np.stack(frames[j]) for k, j in recorded.items()}
    return rows, videos


# ==============================================================================================================
# Outputs
# ==============================================================================================================


class CSVLog:
    """Append-only CSV (a resumed run continues the same file), flushed after every write."""

    def __init__(self, path: str, fields: list[str]):
        new = not os.path.exists(path) or os.path.getsize(path) == 0
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=fields)
        if new:
            self.writer.writeheader()

    def write(self, rows: list[dict]):
        self.writer.writerows(rows)
        self.file.flush()


def atomic_save(obj, path: str):
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def rng_states(agent: MRQAgent) -> dict:
    """This process's RNG states (under torchrun also the ensemble-member generator, the same on every rank)."""
    states = dict(python=random.getstate(), numpy=np.random.get_state(), torch=torch.get_rng_state(),
                  cuda=torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None)  # fmt: skip
    if agent.member_gen is not None:
        states["members"] = agent.member_gen.get_state()
    return states


def set_rng_states(s: dict, agent: MRQAgent):
    random.setstate(s["python"])
    np.random.set_state(s["numpy"])
    torch.set_rng_state(s["torch"])
    if s["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])
    if agent.member_gen is not None and "members" in s:
        agent.member_gen.set_state(s["members"])


def run_config(args: Args, device, dims, tasks, **extra) -> dict:
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                                cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        commit = None
    import gymnasium
    import mujoco

    versions = dict(python=sys.version.split()[0], torch=torch.__version__, numpy=np.__version__,
                    gymnasium=gymnasium.__version__, mujoco=mujoco.__version__, tyro=tyro.__version__)  # fmt: skip
    return dict(args=dataclasses.asdict(args), resolved_tasks=tasks, network=dims, device=str(device),
                versions=versions, git_commit=commit or None, **extra)  # fmt: skip


# 2: the replay buffer in latest.pt only, bool flags and episode heads in it, `network_io` (native shapes);
# `world_size` (the processes that wrote it; absent: 1) was added within format 2, which still reads older files
CHECKPOINT_FORMAT = 2


def checkpoint_states(agent: MRQAgent, buffer_state: dict | list, **state) -> tuple[dict, dict]:
    """Contents of (step_N.pt, latest.pt): networks, optimisers, scales, counters, the world size and `state` in
    both; the replay buffer (GBs at the references' 10M transitions; `buffer.state_dict()`, or under torchrun the
    list of every rank's in rank order) only in latest.pt, what a resume needs."""
    step = dict(format=CHECKPOINT_FORMAT, agent=agent.state_dict(), network_io=agent.io,
                world_size=agent.dist.world_size, **state)  # fmt: skip
    return step, dict(step, buffer=buffer_state)


# Flags that fix the networks (and, for a resume, the task list): a checkpoint must agree on them.
SHAPE_FLAGS = ("arch", "model_size", "num_q", "q_bins", "reward_bins", "za_dim", "native_shapes", "embedding", "obs",
               "frame_stack")  # fmt: skip
SHAPE_DEFAULTS = dict(obs="state", frame_stack=1)  # what checkpoints from before --obs rgb were made with


def load_checkpoint(path: str) -> dict:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # any unpickling failure is a bad input, not a crash
        raise ValueError(f"cannot read checkpoint '{path}': {type(e).__name__}") from None
    if not isinstance(ckpt, dict) or not {"args", "tasks"} <= ckpt.keys():
        raise ValueError(f"'{path}' is not a mrq_multitask.py checkpoint")
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"'{path}' was written by an older mrq_multitask.py (checkpoint format "
                         f"{ckpt.get('format', 1)}, this one reads {CHECKPOINT_FORMAT}); start a new run")  # fmt: skip
    return ckpt


def check_checkpoint(ckpt: dict, path: str, args: Args, tasks: list[str], resume: bool, world_size: int = 1):
    saved_world = ckpt.get("world_size", 1)  # checkpoints from before torchrun support: one process
    if resume and saved_world != world_size:
        raise ValueError(
            f"checkpoint '{path}' was written by {saved_world} process(es) and this run has {world_size}: "
            f"a resume needs the same world size (torchrun --nproc-per-node {saved_world} mrq_multitask.py ..."
            f"{' or no torchrun' if saved_world == 1 else ''}), or use --finetune / --eval-only"
        )
    old = ckpt["args"]
    for k in SHAPE_FLAGS:
        if k == "embedding" and args.native_shapes:
            continue  # MR.Q's own networks take no task input
        saved = old[k] if k in old else SHAPE_DEFAULTS[k]
        if saved != getattr(args, k):
            raise ValueError(f"checkpoint was made with --{k.replace('_', '-')} {saved}, this run has "
                             f"{getattr(args, k)}; pass --{k.replace('_', '-')} {saved}")  # fmt: skip
    if resume and ckpt["tasks"] != tasks:
        raise ValueError(f"checkpoint was made for tasks {' '.join(ckpt['tasks'])}; resume with the same --tasks "
                         "or use --finetune")  # fmt: skip
    if resume and old["envs_per_task"] != args.envs_per_task:
        raise ValueError(
            f"checkpoint was made with --envs-per-task {old['envs_per_task']}; resume with the same"
        )
    if resume and "buffer" not in ckpt:
        latest = os.path.join(os.path.dirname(os.path.abspath(path)), "latest.pt")
        raise ValueError(f"'{path}' holds no replay buffer (only latest.pt does): resume from {latest}, or load "
                         "these weights with --finetune or --eval-only")  # fmt: skip


# ==============================================================================================================
# Main
# ==============================================================================================================


def validate(args: Args, dist: Dist = Dist()) -> list[str]:
    for k in ("total_timesteps", "eval_episodes", "batch_size", "buffer_size", "envs_per_task", "log_every",
              "target_update_freq", "enc_horizon", "q_horizon", "probe_size", "frame_stack", "video_every"):  # fmt: skip
        if getattr(args, k) < (0 if k == "total_timesteps" else 1):
            raise ValueError(
                f"--{k.replace('_', '-')} must be {'>= 0' if k == 'total_timesteps' else '>= 1'}, got {getattr(args, k)}"
            )
    for k in ("utd", "learning_starts", "eval_every", "save_every"):
        if (getattr(args, k) or 0) < 0:
            raise ValueError(f"--{k.replace('_', '-')} must be >= 0, got {getattr(args, k)}")
    if (args.finetune or args.eval_only) and not args.checkpoint:
        raise ValueError("--finetune and --eval-only need --checkpoint PATH")
    if args.dist_timeout <= 0:
        raise ValueError(f"--dist-timeout must be > 0, got {args.dist_timeout}")
    if args.batch_size % dist.world_size:
        raise ValueError(f"--batch-size must be divisible by the {dist.world_size} processes (each samples an equal "
                         f"share), got {args.batch_size}")  # fmt: skip
    # only rank 0 reads the checkpoint: the other machines need not have the file
    if args.checkpoint and dist.is_main and not os.path.isfile(args.checkpoint):
        raise ValueError(f"checkpoint '{args.checkpoint}' does not exist")
    if args.q_bins == 1 or args.reward_bins < 2:
        raise ValueError("--q-bins must be 0 (scalar) or >= 2 and --reward-bins >= 2")
    if args.prioritized and args.sampling != "windows":
        # LAP's priorities are per window start; picking the episode first would overrule them
        raise ValueError("--prioritized (LAP) needs --sampling windows; valid: --sampling windows with or without "
                         "--prioritized, --sampling episodes with --no-prioritized")  # fmt: skip
    if args.cudagraphs and dist.world_size > 1:
        raise ValueError("--cudagraphs runs in one process; under torchrun use --compile")
    args.num_q = network_dims(args)["num_q"]
    if args.num_q < 2:
        raise ValueError("--num-q must be >= 2 (targets take the min of two members)")
    return envs.resolve_tasks(None if args.tasks else args.suite, args.tasks)


def resolve_shapes(args: Args, tasks: list[str]):
    """Resolves --native-shapes for the run's final task list (a resume defaults to the checkpoint's tasks)."""
    if args.native_shapes is None:
        args.native_shapes = args.preset == "original" and len(tasks) == 1 and args.obs == "state"
    if args.native_shapes and len(tasks) > 1:
        raise ValueError(f"--native-shapes (MR.Q's own networks) takes one task, this run has {len(tasks)}; "
                         "pass --native-shapes False")  # fmt: skip
    if args.native_shapes and args.obs == "rgb":
        # MR.Q's own pixel networks are a CNN on raw stacked frames, not an MLP on DINOv2 features
        raise ValueError("--native-shapes (MR.Q's own state networks) does not take --obs rgb: the DINOv2 features "
                         "go to the padded multitask networks; pass --native-shapes False")  # fmt: skip


def replay_capacity(args: Args, num_envs: int, min_len: int, max_len: int, horizon: int) -> int:
    """Records per env ring: --buffer-size transitions shared by the envs plus their episodes' last observations,
    capped at what the run can fill, and at least one whole episode (an episode never overwrites itself)."""
    per_env = args.buffer_size // num_envs
    if per_env < max_len:
        raise ValueError(f"--buffer-size {args.buffer_size:,} leaves {per_env:,} transitions per env, less than one "
                         f"episode ({max_len} steps); use at least {num_envs * max_len:,}")  # fmt: skip

    def records(steps: int) -> int:
        return steps + steps // min_len + 2

    steps_per_env = -(-args.total_timesteps // num_envs)
    return max(min(records(per_env), records(steps_per_env)), max_len + 2, horizon + 2)


def free_memory(device: torch.device) -> int | None:
    """Bytes the device can still allocate: CUDA's free memory, or the kernel's MemAvailable (None: unknown)."""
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
    except (ValueError, OSError):
        return None


def human_bytes(n: int) -> str:
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def check_buffer_fits(args: Args, num_envs: int, capacity: int, record: int, device: torch.device):
    """The buffer plus its sampling scratch must fit in 90% of the device's free memory (the rest is for the
    networks and the batches); checked before anything is allocated or any env is built."""
    need = num_envs * capacity * (record + ReplayBuffer.sampling_bytes(args.prioritized))
    free = free_memory(device)
    if free is not None and need > 0.9 * free:
        raise ValueError(f"the replay buffer needs {human_bytes(need)} ({num_envs} envs x {capacity:,} records of {record} B "
                         f"+ sampling scratch) but {device} has {human_bytes(free)} free; lower --buffer-size (now "
                         f"{args.buffer_size:,} transitions)")  # fmt: skip


def saved_capacity(ckpt: dict) -> int | None:
    """Records per env ring of a checkpoint's replay (rank 0's under torchrun: every rank has the same rings)."""
    buffer = ckpt.get("buffer")
    if buffer is None:
        return None
    return (buffer[0] if isinstance(buffer, list) else buffer)["capacity"]


def main(argv: list[str] | None = None):
    args = parse_args(argv)
    dist = init_distributed(args)
    try:
        run(args, dist)
    finally:
        if dist.world_size > 1:
            tdist.destroy_process_group()


def run(args: Args, dist: Dist):
    """The whole run of one process; under torchrun one rank of the job (rank 0 alone reads the checkpoint and
    writes files and progress)."""
    error, ckpt, tasks = None, None, None
    resume = bool(args.checkpoint) and not (args.finetune or args.eval_only)
    try:
        tasks = validate(args, dist)
        if args.checkpoint and dist.is_main:
            ckpt = load_checkpoint(args.checkpoint)
        if ckpt is not None and (resume or args.eval_only) and not args.tasks:
            tasks = ckpt["tasks"]  # a resume / evaluation defaults to the checkpoint's own tasks
    except ValueError as e:
        error = str(e)
    fail_on_any_rank(error, dist)
    # what only rank 0 could read from the checkpoint: its tasks and its replay's ring size
    tasks, resume_capacity = broadcast_object(
        (tasks, saved_capacity(ckpt) if resume and ckpt is not None else None), dist
    )
    try:
        resolve_shapes(args, tasks)
        # more processes than tasks is a ValueError with its line
        own_tasks = envs.shard_tasks(len(tasks), dist.rank, dist.world_size)
        if ckpt is not None:
            check_checkpoint(ckpt, args.checkpoint, args, tasks, resume, dist.world_size)
        if args.device == "cuda" and not torch.cuda.is_available():
            build = "" if torch.version.cuda else ", a build without CUDA"
            raise ValueError(f"--device cuda: no CUDA device is available (torch {torch.__version__}{build}); "
                             "valid here: auto, cpu")  # fmt: skip
        if args.cudagraphs and not (
            args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())
        ):
            raise ValueError("--cudagraphs needs CUDA (this run's device is cpu); on CPU use --compile")
        if args.track and dist.is_main:
            try:
                import wandb
            except ImportError:
                raise ValueError("--track needs wandb: pip install wandb") from None
    except ValueError as e:
        error = str(e)
    fail_on_any_rank(error, dist)

    cuda = args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())
    device = torch.device(("cuda" if dist.world_size == 1 else f"cuda:{dist.local_rank}") if cuda else "cpu")
    if device.type == "cpu":
        torch.set_num_threads(
            args.torch_threads or int(os.environ.get("OMP_NUM_THREADS", 0)) or os.cpu_count() or 1
        )
    torch.set_float32_matmul_precision(args.matmul_precision)
    seed = args.seed + dist.rank  # rank 0 draws what a single process draws; the networks come from rank 0
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)

    # everything that can fail is checked before any env is built: buffer size, embeddings, checkpoint shapes
    specs = [envs.TASKS[t] for t in tasks]
    # n_global envs over all ranks (what a single process steps; every count and schedule uses it), n_local here
    n_global, n_local = len(tasks) * args.envs_per_task, len(own_tasks) * args.envs_per_task
    lengths = [s.episode_length for s in specs]
    obs_dim, action_dim = max(s.obs_dim for s in specs), max(s.action_dim for s in specs)
    horizon = max(args.enc_horizon, args.q_horizon)
    embedding = "none" if args.native_shapes else args.embedding
    emb, net_io, capacity, vision, rgb_dim, record = None, None, 0, None, 0, 0
    try:
        if args.obs == "rgb":  # every rank its own frozen copy on its device; missing weights: one line
            vision = load_vision(args, device)
            rgb_dim = vision.feature_dim * args.frame_stack
        # a record: the state at the run's widest native width, then (--obs rgb) the stacked image features
        record = ReplayBuffer.record_bytes(obs_dim + rgb_dim, action_dim, args.prioritized)
        # rings of the single-process size per env: each rank's buffer is its n_local / n_global share
        capacity = (resume_capacity if resume else
                    replay_capacity(args, n_global, min(lengths), max(lengths), horizon))  # fmt: skip
        check_buffer_fits(args, n_local, capacity, record, device)
        emb = (
            np.zeros((len(tasks), 0), np.float32)
            if args.native_shapes
            else envs.task_embeddings(tasks, embedding)
        )
        net_io = network_io(args.native_shapes, obs_dim, action_dim, emb.shape[1], rgb_dim)
        if ckpt is not None and ckpt["network_io"] != net_io:
            raise ValueError(f"checkpoint networks take obs/action/task-embedding widths {ckpt['network_io']}, this "
                             f"run's {net_io}; finetune on tasks of the same sizes")  # fmt: skip
    except ValueError as e:  # envs.NotAvailableError included (a missing model or weights)
        error = str(e)
    fail_on_any_rank(error, dist)
    if dist.is_main:
        print(f"task embedding: {embedding} ({emb.shape[1]}-d)" + (" -- MR.Q's own networks take no task input"
                                                                  if args.native_shapes else ""))  # fmt: skip

    try:  # the embeddings are computed above, once; the envs' own copy is never read (onehot is free)
        # this rank's tasks only; --obs rgb: every reset and step also renders each env (infos["rgb"])
        shard = dict(
            rank=dist.rank, world_size=dist.world_size, render_size=envs.RENDER_SIZE if vision else None
        )
        vec = envs.make_multitask_env(
            tasks, seed=args.seed, envs_per_task=args.envs_per_task, encoder="onehot", **shard
        )
        eval_vec = envs.make_multitask_env(tasks, seed=args.seed + 10_000, encoder="onehot", **shard)
        if vision is not None:  # a domain that cannot render fails here, in one line (the runs reset again)
            vec.reset(seed=env_seeds(args.seed, vec.task_ids, args.envs_per_task))
            eval_vec.reset(seed=env_seeds(args.seed + 10_000, eval_vec.task_ids, 1))
    except (
        ValueError
    ) as e:  # a task whose backend package is missing (or, --obs rgb, whose domain cannot render)
        error = str(e)
    fail_on_any_rank(error, dist)
    pixels = eval_pixels = None
    if vision is not None:
        pixels = PixelObservations(vision, n_local, args.frame_stack, obs_dim, device)
        eval_pixels = PixelObservations(vision, eval_vec.num_envs, args.frame_stack, obs_dim, device)
    max_len = max(lengths)
    if args.learning_starts is None:
        args.learning_starts = 5 * n_global * max_len
    # every ring needs a full window
    args.learning_starts = max(args.learning_starts, n_global * (horizon + 2))
    if args.eval_every is None:
        args.eval_every = 10_000 * n_global
    if args.save_every is None:
        args.save_every = 5 * args.eval_every or args.total_timesteps
    dims = network_dims(args)

    agent = MRQAgent(args, emb, vec.action_masks, vec.discounts, obs_dim, device, dist, rgb_dim)
    buffer = ReplayBuffer(n_local, capacity, horizon, vec.task_ids, obs_dim + rgb_dim, action_dim, args.prioritized,
                          args.sampling, device)  # fmt: skip
    if dist.is_main:
        counts = agent.param_counts()
        print(f"parameters: encoder {counts['encoder']:,}  value ({dims['num_q']} Q) {counts['value']:,}  "
              f"policy {counts['policy']:,}  total {sum(counts.values()):,}")  # fmt: skip
        where = "" if dist.world_size == 1 else f" (rank 0 of {dist.world_size}, each with its tasks' envs)"
        if vision is not None:
            print(f"vision: {vision.name} frozen ({vision.num_parameters:,} parameters, "
                  f"{'bf16' if args.vision_bf16 else 'float32'} on {device}), {vision.feature_dim}-d CLS features x "
                  f"{args.frame_stack} frame(s) beside the {obs_dim}-d state")  # fmt: skip
        parts = (
            ""
            if vision is None
            else f" ({4 * (obs_dim + rgb_dim)} B of them the observation: {4 * rgb_dim} B image features)"
        )
        print(f"{'replay buffer' if dist.world_size == 1 else 'replay per rank'}: {n_local} envs x {capacity:,} "
              f"records of {record} B{parts} = {buffer.nbytes:,} bytes ({human_bytes(buffer.nbytes)}) on {device}"
              f"{where}, sampling {args.sampling}{' + LAP' if args.prioritized else ''}")  # fmt: skip

    global_step, tokens, wall_offset = 0, 0.0, 0.0
    probe: dict | None = (
        None  # fixed probe states of the representation metrics (drawn after the seeding phase)
    )
    if ckpt is not None:  # rank 0 only under torchrun
        agent.load_state_dict(ckpt["agent"], weights_only=not resume)
    if resume:
        # rank 0 read the file: the others get the counters, optimiser states and probe from it, and each its own
        # replay and RNG states (the weights follow with broadcast_state below)
        shared = broadcast_object(
            dict(agent=ckpt["agent"], global_step=ckpt["global_step"], tokens=ckpt["tokens"],
                 wallclock=ckpt["wallclock"], probe=ckpt.get("probe")) if dist.is_main else None, dist,
        )  # fmt: skip
        if not dist.is_main:
            agent.load_state_dict(shared["agent"])
        if dist.world_size == 1:
            buffer_state, rng = ckpt["buffer"], ckpt["rng"]
        else:
            per_rank = list(zip(ckpt["buffer"], ckpt["rng"], strict=True)) if dist.is_main else None
            buffer_state, rng = scatter_from_main(per_rank, dist)
        buffer.load_state_dict(buffer_state)
        buffer.close_episodes()
        global_step, tokens, wall_offset = shared["global_step"], shared["tokens"], shared["wallclock"]
        set_rng_states(rng, agent)
        if shared["probe"] is not None:
            probe = {k: v.to(device) for k, v in shared["probe"].items()}
    broadcast_state(agent.state_tensors(), dist)  # every rank starts from rank 0's networks and scales

    writer = eval_log = train_log = None  # rank 0 writes every file
    tb_video = args.capture_video and dist.is_main and tensorboard_video_ok()
    if dist.is_main:
        if args.run_dir is None:
            if resume:
                args.run_dir = os.path.dirname(os.path.dirname(os.path.abspath(args.checkpoint)))
            else:
                label = tasks[0] if len(tasks) == 1 else (f"{len(tasks)}tasks" if args.tasks else args.suite)
                args.run_dir = os.path.join(
                    "runs", f"{args.exp_name}__{label}__{args.seed}__{int(time.time())}"
                )
        os.makedirs(os.path.join(args.run_dir, "checkpoints"), exist_ok=True)
        replay = dict(envs=n_local, records_per_env=capacity, record_bytes=record, bytes=buffer.nbytes,
                      device=str(device), sampling=args.sampling, obs_width=obs_dim + rgb_dim)  # fmt: skip
        vision_info = None if vision is None else dict(
            model=vision.name, parameters=vision.num_parameters, feature_dim=vision.feature_dim,
            frame_stack=args.frame_stack, input_dim=rgb_dim, dtype="bfloat16" if args.vision_bf16 else "float32",
        )  # fmt: skip
        with open(os.path.join(args.run_dir, "config.json"), "w") as f:
            json.dump(run_config(args, device, dims, tasks, task_embedding=dict(encoder=embedding, dim=emb.shape[1]),
                                 network_io=net_io, replay=replay, world_size=dist.world_size, vision=vision_info),
                      f, indent=2)  # fmt: skip
        from torch.utils.tensorboard import SummaryWriter

        if args.track:
            wandb.init(project=args.wandb_project, config=dataclasses.asdict(args),
                       name=os.path.basename(args.run_dir), sync_tensorboard=True, resume="allow")  # fmt: skip
        writer = SummaryWriter(args.run_dir)
        if args.capture_video and not tb_video:
            print("--capture-video: TensorBoard's add_video needs moviepy 1.x (pip install moviepy==1.0.3); the "
                  f"videos go to {os.path.join(args.run_dir, 'videos')}{' and W&B' if args.track else ''} only")  # fmt: skip
        eval_log = CSVLog(os.path.join(args.run_dir, "eval.csv"),
                          ["step", "wallclock_s", "task", "suite", "episode_return", "score", "success"])  # fmt: skip
    from tqdm import tqdm

    start_time = time.time() - wall_offset
    last_score = float("nan")

    def write_videos(step: int, clips: dict[str, bytes]):
        """Rank 0: runs/<run>/videos/<task>/step_N.mp4 per task, and the same episodes to TensorBoard / W&B."""
        for name in (t for t in tasks if t in clips):
            path = os.path.join(args.run_dir, "videos", name, f"step_{step}.mp4")
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "wb") as f:
                f.write(clips[name])
            if tb_video:  # (N, T, C, H, W) uint8, read back from the file (other ranks' tasks arrive as MP4)
                import imageio

                frames = np.stack(imageio.v2.mimread(path, format="FFMPEG", memtest=False))
                writer.add_video(f"videos/{name}", frames.transpose(0, 3, 1, 2)[None], step, fps=VIDEO_FPS)
            if args.track:
                wandb.log({f"videos/{name}": wandb.Video(path, format="mp4"), "global_step": step})

    def run_eval(step: int) -> float:
        """Every rank evaluates its own tasks; rank 0 writes every task's row and returns the average (nan on the
        other ranks). With --capture-video each rank records its own tasks' episodes and sends them to rank 0 as
        MP4 bytes (one small file per task), which writes them."""
        nonlocal probe
        video = args.capture_video and (args.eval_only or args.eval_every == 0 or step >= args.total_timesteps
                                        or step // args.eval_every % args.video_every == 0)  # fmt: skip
        rows, videos = evaluate(
            agent, eval_vec, args.eval_episodes, args.seed + 10_000 + step, eval_pixels, video
        )
        gathered = gather_to_main((rows, {name: mp4_bytes(frames) for name, frames in videos.items()}), dist)
        if probe is None and not args.eval_only and step >= args.learning_starts:
            probe = gather_probe(draw_probe(buffer, args.probe_size, args.seed + 20_000), dist, device)
        if not dist.is_main:
            return float("nan")
        if dist.world_size == 1:
            rows, clips = gathered
        else:  # the whole task list's order, as one process writes it
            rows = sorted((r for part, _ in gathered for r in part), key=lambda r: tasks.index(r["task"]))
            clips = {name: clip for _, part in gathered for name, clip in part.items()}
        write_videos(step, clips)
        wall = time.time() - start_time
        eval_log.write([dict(r, step=step, wallclock_s=round(wall, 2),
                             success=r["success"] if envs.TASKS[r["task"]].has_success else "")
                        for r in rows])  # fmt: skip
        for r in rows:
            writer.add_scalar(f"eval/score/{r['task']}", r["score"], step)
            writer.add_scalar(f"eval/return/{r['task']}", r["episode_return"], step)
        for suite in sorted({r["suite"] for r in rows}):
            writer.add_scalar(
                f"eval/suite/{suite}", np.mean([r["score"] for r in rows if r["suite"] == suite]), step
            )
        avg = float(np.mean([r["score"] for r in rows]))
        writer.add_scalar("eval/avg_score", avg, step)
        if probe is not None and not args.eval_only:
            metrics, _ = probe_metrics(agent, probe)
            train_log.write([dict(metrics, step=step, wallclock_s=round(wall, 2))])
            for k, v in metrics.items():
                writer.add_scalar(f"repr/{k}", v, step)
        return avg

    if args.eval_only:
        last_score = run_eval(global_step)
        if dist.is_main:
            print(f"final: step={global_step} avg_score={last_score:.3f}")
        return

    if dist.is_main:
        train_log = CSVLog(os.path.join(args.run_dir, "train.csv"),
                           ["step", "wallclock_s", "sps", "avg_score", "updates", *METRICS, *REPR_METRICS])  # fmt: skip

    def save(step: int):
        """Rank 0 writes; under torchrun latest.pt's replay and RNG entries are every rank's, in rank order."""
        gathered = gather_to_main((buffer.state_dict(), rng_states(agent)), dist)
        if not dist.is_main:
            return
        buffer_state, rng = (
            gathered if dist.world_size == 1 else (list(x) for x in zip(*gathered, strict=True))
        )
        step_state, latest_state = checkpoint_states(
            agent, buffer_state, global_step=step, tokens=tokens, wallclock=time.time() - start_time, rng=rng,
            tasks=tasks, args=dataclasses.asdict(args),
            probe=None if probe is None else {k: v.cpu() for k, v in probe.items()},
        )  # fmt: skip
        atomic_save(step_state, os.path.join(args.run_dir, "checkpoints", f"step_{step}.pt"))
        atomic_save(latest_state, os.path.join(args.run_dir, "checkpoints", "latest.pt"))

    evaluated_at = -1
    if args.eval_every > 0 and global_step == 0:
        last_score, evaluated_at = run_eval(0), 0
    obs, infos = vec.reset(seed=env_seeds(args.seed + global_step, vec.task_ids, args.envs_per_task))
    # obs is a device tensor from here on, uploaded once per step for acting and the replay: the state (through
    # a pinned buffer on CUDA), or under --obs rgb [state, stacked image features]
    to_device = HostToDevice(device)
    obs = pixels.reset(obs, infos) if pixels is not None else to_device(obs)
    task_ids = torch.as_tensor(vec.task_ids, device=device)
    masks = vec.action_masks[vec.task_ids][:, :action_dim]
    train_scores: list[float] = []  # rank 0's own episodes under torchrun
    bar = tqdm(total=args.total_timesteps, initial=global_step, unit="step", dynamic_ncols=True,
               disable=not dist.is_main)  # fmt: skip
    last_log_step, last_log_time = global_step, time.time()
    while global_step < args.total_timesteps:
        if global_step < args.learning_starts:
            action = np.random.uniform(-1, 1, (n_local, action_dim)).astype(np.float32)
        else:
            action = agent.act(obs, task_ids, explore=True).cpu().numpy()
        next_obs, reward, term, trunc, infos = vec.step(pad_actions(action))
        final_obs = infos.get("final_obs")
        if pixels is not None:  # this step's frames (and the finished episodes' last ones), encoded once
            next_obs, final_obs = pixels.step(next_obs, infos, term | trunc)
        else:
            next_obs = to_device(next_obs)
        buffer.add(obs, action * masks, reward, term, trunc, final_obs)
        if "final_info" in infos:
            fi = infos["final_info"]
            train_scores += list(fi["score"][fi["_score"]])
        obs = next_obs
        prev_step, global_step = global_step, global_step + n_global  # every rank counts every rank's envs
        bar.update(n_global)

        if global_step >= args.learning_starts:
            tokens += n_global * args.utd
            for _ in range(int(tokens)):
                agent.train_step(buffer)
            tokens -= int(tokens)

        if args.eval_every > 0 and global_step // args.eval_every > prev_step // args.eval_every:
            last_score, evaluated_at = run_eval(global_step), global_step
        if global_step // args.log_every > prev_step // args.log_every or global_step >= args.total_timesteps:
            # the only device reads of training; under torchrun the mean over the ranks (one all_reduce)
            means = all_reduce(torch.stack([agent.metrics[k] for k in METRICS]), dist) / dist.world_size
            row = dict(zip(METRICS, means.tolist(), strict=True))
            if dist.is_main:
                now = time.time()
                sps = (global_step - last_log_step) / max(now - last_log_time, 1e-9)
                last_log_step, last_log_time = global_step, now
                train_avg = float(np.mean(train_scores)) if train_scores else float("nan")
                train_scores = []
                train_log.write([dict(row, step=global_step, wallclock_s=round(now - start_time, 2),
                                      sps=round(sps, 1), avg_score=train_avg, updates=agent.updates)])  # fmt: skip
                writer.add_scalar("charts/sps", sps, global_step)
                writer.add_scalar("charts/avg_score", train_avg, global_step)
                writer.add_scalar("charts/q_mean", row["q_mean"], global_step)
                for k in METRICS:
                    if k != "q_mean":
                        writer.add_scalar(
                            f"losses/{k}" if k.endswith("loss") else f"charts/{k}", row[k], global_step
                        )
                bar.set_postfix(sps=f"{sps:.0f}", score=f"{last_score:.3f}")
        if (
            global_step // args.save_every > prev_step // args.save_every
            and global_step < args.total_timesteps
        ):
            save(global_step)

    bar.close()
    if evaluated_at != global_step:
        last_score = run_eval(global_step)
    save(global_step)
    if args.save_features and dist.is_main:
        if probe is None:
            print("--save-features: no probe set (the run ended before the seeding phase)", file=sys.stderr)
        else:
            zs = probe_metrics(agent, probe)[1]
            np.savez(os.path.join(args.run_dir, "features.npz"), zs=zs.cpu().numpy().astype(np.float32),
                     task_ids=probe["task"].cpu().numpy().astype(np.int64), task_names=np.array(tasks, dtype=str))  # fmt: skip
    if not weights_identical(agent.state_tensors(), dist):
        if dist.is_main:
            fail(
                f"the {dist.world_size} ranks' network weights diverged: they differ from rank 0's at the end"
            )
        sys.exit(2)
    if dist.is_main:
        if dist.world_size > 1:
            print(f"weights identical on all {dist.world_size} ranks")
        writer.close()
    vec.close()
    eval_vec.close()
    if dist.is_main:
        print(f"final: step={global_step} avg_score={last_score:.3f}")


if __name__ == "__main__":
    main()
