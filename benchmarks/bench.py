"""Speed and memory of every algorithm script at several model sizes: prints a Markdown table, writes JSON.

    python benchmarks/bench.py                                  # all four scripts at small and base, CPU
    python benchmarks/bench.py --algos mrq newt --sizes base large --device cuda --utd 1
    python benchmarks/bench.py --algos mrq newt td3 --suite dmcontrol --sizes large --utd 2 --device cuda \
        --modes eager compile compile+cudagraphs                 # what benchmarks/gpu_check.sh runs

For each (script, size) a fresh worker process runs the script's own `main()` on a fixed task set with a small
budget (random seeding, then training at `--utd`), with timers wrapped around the agent's gradient update and
acting calls. It reports:

| column | meaning |
|---|---|
| params | trainable parameters of the agent's online networks (targets and frozen task embeddings excluded) |
| update ms | median wall time of one gradient update call (MR.Q: one training step, encoder and RL update; PPO: one whole update phase over the rollout) |
| act ms | median wall time of one batched acting call over all envs (Newt: with planning, and from the policy prior without) |
| env steps/s | environment steps per second of the full training loop after the seeding phase (acting, env stepping, storing, updating) |
| peak MB | peak resident memory of the worker (CUDA: also the peak allocated GPU memory) |
| h / 10M | hours for 10M env steps at that loop speed (the design card's budget) |

`--modes` runs each (script, size) as eager, `--compile`, `--cudagraphs` or `--compile --cudagraphs` (PPO: eager
only). The timers synchronise CUDA around every timed call, so on a GPU `update ms` is exact and the loop loses
the overlap of env stepping with queued updates that an untimed run has (`env steps/s` is a lower bound). MR.Q's
update column is its `update` (sampling included); Newt's and TD3's is the update on a sampled batch.
Runs go size by size (`--sizes large base`: every large run first) and `--deadline-s` stops starting new ones.

The first 3 timed calls of each kind are warm-up and dropped. The run's evaluations act through the same timed
calls; for Newt they act from the policy prior instead of planning (a planned evaluation plans every step of
every episode and would dominate a CPU run), so Newt's policy column comes from them and its planning column
from the training loop. Numbers depend on the machine: the README table says which one produced it.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PPO_SIZE = {
    "small": "small",
    "base": "medium",
    "large": "large",
    "xlarge": "xlarge",
}  # PPO names its sizes apart
# module, agent class, update method (or module function for PPO), act method
ALGOS = {
    "mrq": ("mrq_multitask", "MRQAgent", "update", "act"),
    "td3": ("td3_multitask", "TD3Agent", "update", "act"),
    "newt": ("newt_multitask", "Agent", "update", "act"),
    "ppo": ("ppo_mbrep", "Agent", "update", "get_action_and_value"),
}
WARMUP_CALLS = 3


def _sync(device: str) -> None:
    if device == "cuda":
        import torch

        torch.cuda.synchronize()


def _timed(fn, times: dict, key, device: str):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        _sync(device)
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        _sync(device)
        name = key(args, kwargs) if callable(key) else key
        if name is not None:
            times.setdefault(name, []).append((time.perf_counter() - start) * 1000)
        return out

    return wrapper


def _trainable_params(agent) -> int:
    import torch.nn as nn

    modules = (
        [agent]
        if isinstance(agent, nn.Module)
        else [v for v in vars(agent).values() if isinstance(v, nn.Module)]
    )
    seen = {id(p): p for m in modules for p in m.parameters() if p.requires_grad}
    return sum(p.numel() for p in seen.values())


def _newt_act_kind(args, kwargs):
    use_plan = kwargs.get("use_plan", args[-1] if args and isinstance(args[-1], bool) else None)
    return "act_plan" if use_plan else "act_policy"


def _ppo_act_kind(args, kwargs):
    acting = kwargs.get("action", args[2] if len(args) > 2 else None) is None
    return "act" if acting else None  # calls with given actions belong to the update


MODES = {"eager": [], "compile": ["--compile"], "cudagraphs": ["--cudagraphs"],
         "compile+cudagraphs": ["--compile", "--cudagraphs"]}  # fmt: skip


def _flags(algo: str, module, args, run_dir: str) -> list[str]:
    fields = {f.name for f in dataclasses.fields(module.Args)}
    budget = ["--total-timesteps", str(args.total_timesteps), "--seed", "0", "--run-dir", run_dir]
    if algo == "ppo":
        flags = ["--env-id", args.ppo_env, "--model-size", PPO_SIZE[args.size], "--eval-every", "0"]
        return flags + ["--eval-episodes", "1", "--num-steps", str(args.ppo_num_steps)] + budget
    tasks = ["--suite", args.suite] if args.suite else ["--tasks", *args.tasks]
    flags = [*tasks, "--model-size", args.size, "--utd", str(args.utd), "--device", args.device]
    flags += MODES[args.mode]
    if args.matmul_precision:
        flags += ["--matmul-precision", args.matmul_precision]
    flags += ["--learning-starts", str(args.learning_starts), "--eval-every", "0", "--eval-episodes", "1"]
    if "log_every" in fields:
        flags += ["--log-every", str(max(1, (args.total_timesteps - args.learning_starts) // 8))]
    if "save_every" in fields:
        flags += ["--save-every", str(args.total_timesteps)]
    return flags + budget


def _loop_steps_per_s(run_dir: str, after: int) -> float | None:
    import csv

    path = Path(run_dir) / "train.csv"
    if not path.exists():
        return None
    with open(path, newline="") as f:
        rows = [
            (int(float(r["step"])), float(r["wallclock_s"]))
            for r in csv.DictReader(f)
            if r.get("wallclock_s")
        ]
    rows = [r for r in rows if r[0] > after]
    if len(rows) < 2 or rows[-1][1] <= rows[0][1]:
        return None
    return (rows[-1][0] - rows[0][0]) / (rows[-1][1] - rows[0][1])


def worker(args) -> dict:
    """Runs one (script, size) in this process and returns its measurements."""
    sys.path.insert(0, str(ROOT))
    os.chdir(ROOT)
    module_name, cls_name, update_name, act_name = ALGOS[args.algo]
    module = importlib.import_module(module_name)
    import torch

    times: dict[str, list[float]] = {}
    agents: list[int] = []
    cls = getattr(module, cls_name)
    original_init = cls.__init__

    def init(self, *a, **kw):
        original_init(self, *a, **kw)
        agents.append(_trainable_params(self))  # counted as built, before anything else touches the agent

    cls.__init__ = init
    act_key = {"newt": _newt_act_kind, "ppo": _ppo_act_kind}.get(args.algo, "act")
    setattr(cls, act_name, _timed(getattr(cls, act_name), times, act_key, args.device))
    if args.algo == "ppo":  # PPO's update is a module function that main() looks up at call time
        module.update = _timed(module.update, times, "update", args.device)
    else:
        setattr(cls, update_name, _timed(getattr(cls, update_name), times, "update", args.device))

    if args.algo == "newt":  # main() looks evaluate up at call time
        evaluate = module.evaluate
        module.evaluate = lambda agent, vec, episodes, seed, step, use_plan, *more: evaluate(
            agent, vec, episodes, seed, step, False, *more
        )

    with tempfile.TemporaryDirectory() as run_dir:
        flags = _flags(args.algo, module, args, run_dir)
        sys.argv = [f"{module_name}.py", *flags]
        start = time.perf_counter()
        module.main(flags)
        wall = time.perf_counter() - start
        after = 0 if args.algo == "ppo" else args.learning_starts
        loop_sps = _loop_steps_per_s(run_dir, after)
    result = {
        "algo": args.algo,
        "size": PPO_SIZE[args.size] if args.algo == "ppo" else args.size,
        "mode": args.mode,
        "device": args.device,
        "params": agents[0] if agents else None,
        "env_steps_per_s": loop_sps,
        "total_wall_s": wall,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "cuda_max_allocated_mb": torch.cuda.max_memory_allocated() / 2**20 if args.device == "cuda" else None,
    }
    for name, samples in times.items():
        kept = samples[WARMUP_CALLS:] or samples
        result[f"{name}_ms"] = statistics.median(kept)
        result[f"{name}_calls"] = len(samples)
    return result


def _fmt(x, digits=1) -> str:
    if x is None:
        return "–"
    if isinstance(x, int):
        return f"{x:,}"
    return f"{x:,.{digits}f}"


def table(results: list[dict]) -> str:
    lines = [
        "| script | size | mode | params | update ms | act ms (policy) | act ms (planning) | env steps/s | h / 10M "
        "| peak MB |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if "error" in r:
            lines.append(f"| {r['algo']} | {r['size']} | {r.get('mode', '')} | {r['error']} | | | | | | |")
            continue
        act = r.get("act_ms", r.get("act_policy_ms"))
        peak = _fmt(r["peak_rss_mb"], 0) + (
            f" (GPU {_fmt(r['cuda_max_allocated_mb'], 0)})" if r["cuda_max_allocated_mb"] else ""
        )
        sps = r["env_steps_per_s"]
        hours = 1e7 / sps / 3600 if sps else None
        lines.append(
            f"| {ALGOS[r['algo']][0]}.py | {r['size']} | {r.get('mode', 'eager')} | {_fmt(r['params'])} | "
            f"{_fmt(r.get('update_ms'), 2)} | {_fmt(act, 2)} | {_fmt(r.get('act_plan_ms'), 2)} | {_fmt(sps, 0)} | "
            f"{_fmt(hours, 1)} | {peak} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    p.add_argument("--sizes", nargs="+", default=["small", "base"], choices=list(PPO_SIZE))
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument(
        "--tasks", nargs="+", default=["walker-walk", "cartpole-balance"], help="multitask task set"
    )
    p.add_argument(
        "--suite", default=None, help="an MMBench suite instead of --tasks (e.g. dmcontrol: 21 tasks)"
    )
    p.add_argument(
        "--modes", nargs="+", default=["eager"], choices=list(MODES), help="compile / CUDA-graph modes"
    )
    p.add_argument("--matmul-precision", default=None, choices=["highest", "high", "medium"])
    p.add_argument("--deadline-s", type=float, default=None, help="start no run after this many seconds")
    p.add_argument("--utd", type=float, default=0.5, help="updates per env step (over all envs) in the loop")
    p.add_argument("--learning-starts", type=int, default=1000, help="random env steps before updates")
    p.add_argument("--total-timesteps", type=int, default=1400, help="env steps of each multitask run")
    p.add_argument("--ppo-env", default="HalfCheetah-v4")
    p.add_argument("--ppo-num-steps", type=int, default=1024, help="PPO rollout length")
    p.add_argument("--ppo-total-timesteps", type=int, default=4096)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results.json"))
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--size", default=None, help=argparse.SUPPRESS)
    p.add_argument("--mode", default="eager", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        args.algo = args.worker
        if args.algo == "ppo":
            args.total_timesteps = args.ppo_total_timesteps
        print("BENCH " + json.dumps(worker(args)), flush=True)
        return 0
    card = None
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            print("error: --device cuda but CUDA is not available; valid here: cpu", file=sys.stderr)
            return 2
        card = torch.cuda.get_device_name()
    results = []
    env = os.environ | {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    worker_argv = _strip_lists(sys.argv[1:] if argv is None else argv)
    began = time.perf_counter()
    for size in args.sizes:  # size-major: with --sizes large base and a deadline every large run comes first
        for algo in args.algos:
            for mode in args.modes if algo != "ppo" else ["eager"]:
                row = {"algo": algo, "size": size, "mode": mode}
                left = None if args.deadline_s is None else args.deadline_s - (time.perf_counter() - began)
                if left is not None and left <= 0:
                    results.append(row | {"error": "not run: --deadline-s reached"})
                    continue
                cmd = [
                    sys.executable,
                    __file__,
                    "--worker",
                    algo,
                    "--size",
                    size,
                    "--mode",
                    mode,
                    *worker_argv,
                ]
                try:
                    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=left)
                except subprocess.TimeoutExpired:
                    results.append(row | {"error": f"stopped at the deadline after {left:.0f} s"})
                    continue
                lines = [ln for ln in out.stdout.splitlines() if ln.startswith("BENCH ")]
                if out.returncode != 0 or not lines:
                    err = (out.stderr.strip().splitlines() or ["no output"])[-1]
                    results.append(row | {"error": "failed: " + err[:200]})
                else:
                    results.append(json.loads(lines[-1][len("BENCH ") :]))
                print(
                    f"{algo} {size} {mode}: done ({time.perf_counter() - began:.0f} s)",
                    file=sys.stderr,
                    flush=True,
                )
    meta = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {platform.system()}",
        "device": args.device,
        "card": card,
        "tasks": [args.suite] if args.suite else args.tasks,
        "utd": args.utd,
        "ppo_env": args.ppo_env,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    print(
        f"{meta['date']}, {meta['machine']}, device {args.device}{f' ({card})' if card else ''}, "
        f"tasks {' '.join(meta['tasks'])}, utd {args.utd}, torch {_torch_version()}"
    )
    print(table(results))
    return 1 if any("error" in r for r in results) else 0


def _torch_version() -> str:
    import torch

    return torch.__version__ + (f", CUDA {torch.version.cuda}" if torch.version.cuda else "")


def _strip_lists(argv: list[str]) -> list[str]:
    """argv without the --algos/--sizes/--modes lists, which the parent iterates over itself."""
    out, skip = [], False
    for a in argv:
        if a.startswith("--"):
            skip = a in ("--algos", "--sizes", "--modes")
        if not skip:
            out.append(a)
    return out


if __name__ == "__main__":
    sys.exit(main())
