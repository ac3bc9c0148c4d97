"""Data-parallel scaling: env steps/s and updates/s of MR.Q, Newt and TD3 under `torchrun` with 1, 2, ... processes.

    python benchmarks/bench_ddp.py                                   # CPU, 1 and 2 processes, small models
    python benchmarks/bench_ddp.py --nproc 1 2 4 8 --device cuda --model-size base --suite dmcontrol

Each (script, process count) runs the script itself under `python -m torch.distributed.run --standalone
--nproc-per-node N` on the same tasks and budget (the envs split across the processes, task i on rank i mod N;
the batch is the global batch), with evaluation only at the start and the end. The numbers come from the run's
own train.csv: env steps/s is the mean of its `sps` column (env steps of all ranks per second of wall time) over
the rows after the seeding phase, and updates/s is that times `--utd` (every script performs exactly utd
updates per env step of all ranks). On a CPU the processes share its cores (each gets cores / N threads), so
more processes mostly buy parallel env stepping; on GPUs each process has a device of its own.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {"mrq": "mrq_multitask.py", "newt": "newt_multitask.py", "td3": "td3_multitask.py"}
DEFAULT_TASKS = ["cartpole-balance", "pendulum-swingup", "cartpole-swingup", "reacher-easy"]
# flags that keep each script's run comparable and short: small planning for Newt, no extra evaluations
EXTRA = {
    "mrq": [],
    "td3": [],
    "newt": ["--num-samples", "64", "--num-elites", "8", "--num-pi-trajs", "4", "--iterations", "2"],
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algos", nargs="+", choices=sorted(SCRIPTS), default=sorted(SCRIPTS))
    p.add_argument("--nproc", nargs="+", type=int, default=[1, 2], help="process counts to compare")
    p.add_argument(
        "--tasks", nargs="+", default=None, help=f"task names (default: {' '.join(DEFAULT_TASKS)})"
    )
    p.add_argument("--suite", default=None, help="a suite instead of --tasks (e.g. dmcontrol)")
    p.add_argument("--model-size", default="small")
    p.add_argument(
        "--steps", type=int, default=None, help="env steps of all ranks (default: 6 episodes per env)"
    )
    p.add_argument("--utd", type=float, default=0.25)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds per run before it counts as failed")
    args = p.parse_args(argv)
    if any(n < 1 for n in args.nproc):
        p.error(f"--nproc takes process counts >= 1, got {args.nproc}")
    if args.tasks and args.suite:
        p.error("give --tasks or --suite, not both")
    return args


def task_list(args: argparse.Namespace) -> list[str]:
    sys.path.insert(0, str(ROOT))
    import envs

    try:
        return envs.resolve_tasks(args.suite, None if args.suite else (args.tasks or DEFAULT_TASKS))
    except ValueError as e:
        raise SystemExit(f"bench_ddp.py: {e}") from None


def run_one(algo: str, nproc: int, args: argparse.Namespace, tasks: list[str], work: Path) -> dict:
    """One torchrun job; its train.csv's steady-state rows give the numbers."""
    import envs

    longest = max(envs.TASKS[t].episode_length for t in tasks)
    seeding = 2 * len(tasks) * longest  # two episodes per env of random actions, then training
    steps = args.steps or 6 * len(tasks) * longest
    run_dir = work / f"{algo}_{nproc}"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc),
        SCRIPTS[algo], "--tasks", *tasks, "--device", args.device, "--model-size", args.model_size,
        "--total-timesteps", str(steps), "--learning-starts", str(seeding), "--utd", str(args.utd),
        "--batch-size", str(args.batch_size), "--eval-every", "0", "--eval-episodes", "1",
        "--log-every", str(len(tasks) * longest // 2), "--run-dir", str(run_dir), *EXTRA[algo],
    ]  # fmt: skip
    threads = max(1, (os.cpu_count() or 1) // nproc) if args.device == "cpu" else 1
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    start = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=args.timeout)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
        return {"algo": algo, "nproc": nproc, "error": " | ".join(tail)}
    with open(run_dir / "train.csv") as f:
        rows = [r for r in csv.DictReader(f) if r.get("sps") and int(r["step"]) > seeding]
    if not rows:
        return {"algo": algo, "nproc": nproc, "error": "no train.csv rows after the seeding phase"}
    sps = sum(float(r["sps"]) for r in rows) / len(rows)
    return {"algo": algo, "nproc": nproc, "sps": sps, "ups": sps * args.utd, "wall": wall, "rows": len(rows)}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    tasks = task_list(args)
    cores = os.cpu_count()
    print(f"{len(tasks)} tasks, model {args.model_size}, utd {args.utd}, batch {args.batch_size} (global), "
          f"device {args.device}, {cores} CPU cores", flush=True)  # fmt: skip
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for algo in args.algos:
            for nproc in args.nproc:
                result = run_one(algo, nproc, args, tasks, Path(tmp))
                results.append(result)
                print(result, flush=True)
    print("\n| script | processes | env steps/s | updates/s | run wall s |\n|---|---|---|---|---|")
    for r in results:
        if "error" in r:
            print(f"| {r['algo']} | {r['nproc']} | failed: {r['error']} | | |")
        else:
            print(f"| {r['algo']} | {r['nproc']} | {r['sps']:.0f} | {r['ups']:.1f} | {r['wall']:.0f} |")
    return 1 if any("error" in r for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
