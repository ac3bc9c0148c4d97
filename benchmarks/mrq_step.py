"""Milliseconds per MR.Q training step (one RL update + its share of encoder updates), not a test.

Builds the agent of `mrq_multitask.py` for one task's shapes (default cartpole-balance: 5-d obs, 1-d action,
padded to 128/16), fills the replay buffer with random 500-step episodes and times whole target periods:
under `--preset original` a period is 250 encoder updates (the burst) + 250 RL updates, so ms per step =
period time / 250, the quantity MR.Q's wall-clock claims are about. Prints the medians of wall time and of
process CPU time, the load average, the arithmetic of one step (GFLOP, counted once by FlopCounterMode) and,
next to every period, the throughput of a plain 256x512x512 fp32 matmul measured just before it: on a
shared VM that throughput drifts by +-30%, and step time / (GFLOP / matmul rate) says how close the step is
to its matmul floor.

    OMP_NUM_THREADS=2 python benchmarks/mrq_step.py --preset original --batch-size 256
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import envs  # noqa: E402
import mrq_multitask as mrq  # noqa: E402


def matmul_rate(device, reps: int = 50) -> float:
    """GFLOP/s of a 256x512 @ 512x512 fp32 matmul, the shape most of MR.Q's work has."""
    x, w = torch.randn(256, 512, device=device), torch.randn(512, 512, device=device)
    for _ in range(5):
        x @ w
    t0 = time.perf_counter()
    for _ in range(reps):
        y = x @ w
    float(y[0, 0])
    return 2 * 256 * 512 * 512 * reps / (time.perf_counter() - t0) / 1e9


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="cartpole-balance")
    p.add_argument("--periods", type=int, default=3, help="timed target periods (after one warm-up period)")
    p.add_argument("--transitions", type=int, default=20_000, help="random transitions in the buffer")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: $OMP_NUM_THREADS or all cores)")
    args, rest = p.parse_known_args()
    # the rest are mrq_multitask flags (--preset, --batch-size, --model-size, --compile, ...)
    margs = mrq.parse_args(["--tasks", args.task, *rest])
    mrq.resolve_defaults(margs, [args.task])  # --preset original on one task: MR.Q's own network shapes
    torch.set_num_threads(args.threads or int(os.environ.get("OMP_NUM_THREADS", 0)) or os.cpu_count() or 1)
    torch.set_float32_matmul_precision(margs.matmul_precision)
    device = torch.device(args.device)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)

    spec = envs.TASKS[args.task]
    mask = np.zeros((1, envs.MAX_ACTION_DIM), np.float32)
    mask[0, : spec.action_dim] = 1.0
    emb = (
        np.zeros((1, 0), np.float32)
        if margs.native_shapes
        else envs.task_embeddings([args.task], margs.embedding)
    )
    agent = mrq.MRQAgent(margs, emb, mask, np.array([spec.discount], np.float32), spec.obs_dim, device)
    horizon = max(margs.enc_horizon, margs.q_horizon)
    buffer = mrq.ReplayBuffer(1, args.transitions + args.transitions // spec.episode_length + 2, horizon,
                              np.zeros(1, np.int64), spec.obs_dim, spec.action_dim, margs.prioritized,
                              margs.sampling, device)  # fmt: skip

    for t in range(args.transitions):
        obs = np.zeros((1, envs.MAX_OBS_DIM), np.float32)
        obs[0, : spec.obs_dim] = rng.standard_normal(spec.obs_dim)
        act = rng.uniform(-1, 1, (1, envs.MAX_ACTION_DIM)).astype(np.float32) * mask
        end = (t + 1) % spec.episode_length == 0
        buffer.add(obs, act, rng.random(1), np.zeros(1, bool), np.array([end]), obs)

    counts = agent.param_counts()
    period = margs.target_update_freq
    print(f"preset={margs.preset} batch={margs.batch_size} model={margs.model_size} threads={torch.get_num_threads()} "
          f"device={device} compile={margs.compile} matmul={margs.matmul_precision} params={counts}")  # fmt: skip
    if device.type == "cpu":  # counted on a copy of the run's work: one period, untimed
        from torch.utils.flop_counter import FlopCounterMode

        with FlopCounterMode(display=False) as counter:
            for _ in range(period):
                agent.update(buffer)
        gflop = counter.get_total_flops() / period / 1e9
        print(f"arithmetic: {gflop:.2f} GFLOP per step")
    wall, cpu = [], []
    for i in range(args.periods + 1):
        if device.type == "cuda":
            torch.cuda.synchronize()
        rate = matmul_rate(device)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(period):
            agent.update(buffer)
        float(agent.metrics["value_loss"])  # waits for the device
        dt, dc = ((time.perf_counter() - t0) / period * 1000, (time.process_time() - c0) / period * 1000)
        if i > 0:
            wall.append(dt)
            cpu.append(dc)
        print(f"period {i}{' (warm-up)' if i == 0 else ''}: {dt:.1f} ms/step wall, {dc:.1f} ms/step process CPU "
              f"(load avg {os.getloadavg()[0]:.2f}, matmul {rate:.0f} GFLOP/s)")  # fmt: skip
    # process CPU time / threads approximates the wall time on an otherwise idle machine
    print(f"median: {statistics.median(wall):.1f} ms/step wall, {statistics.median(cpu):.1f} ms/step process CPU "
          f"over {args.periods} periods of {period} steps (load avg {' '.join(f'{x:.2f}' for x in os.getloadavg())})")  # fmt: skip


if __name__ == "__main__":
    main()
