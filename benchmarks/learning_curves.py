"""The paper's comparison in miniature, on a CPU: MR.Q, Newt (planning) and TD3 on one small DMControl mixture.

    python benchmarks/learning_curves.py                        # the README's "Results" runs (hours on 2 cores)
    python benchmarks/learning_curves.py --total-timesteps 3000 --out /tmp/lc --dry-run   # print the commands

Every run shares one setting (tasks, model size, UTD, batch, seeding steps, evaluation cadence), differs only in
its script and seed, and runs at `--threads` torch threads with `--parallel` runs side by side. A run still going
after `--time-limit` minutes gets SIGTERM: it saves latest.pt and exits, and its curve ends at its last evaluation
(resume it with `--checkpoint <run>/checkpoints/latest.pt` to go on). Each run writes
its full folder under `--runs` (checkpoints, TensorBoard, train.csv); its `config.json` and `eval.csv` (a few KB)
are copied to `--out/<run>/`, which is what the repository keeps. At the end it prints one line per run (final
mixture score, each task's final score, wall-clock hours) and draws the figures with plot_results.py into
`--out/figures/`. Wall-clock hours are only comparable between runs that ran side by side on the same machine
under the same `--parallel` and `--threads`: the README says which.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = {"mrq": "mrq_multitask.py", "newt": "newt_multitask.py", "td3": "td3_multitask.py"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=["cartpole-balance", "cup-catch", "reacher-easy"])
    p.add_argument("--total-timesteps", type=int, default=12_000, help="env steps per run, over all tasks")
    p.add_argument("--seeds", nargs=3, type=int, default=[2, 1, 2], metavar=("MRQ", "NEWT", "TD3"),
                   help="seeds per agent (seeds 1..n)")  # fmt: skip
    p.add_argument("--model-size", default="small")
    p.add_argument(
        "--utd", type=float, default=0.5, help="updates per env step, the same for all three agents"
    )
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--learning-starts", type=int, default=1_500, help="random env steps before training")
    p.add_argument("--eval-every", type=int, default=3_000)
    p.add_argument("--eval-episodes", type=int, default=2)
    p.add_argument("--parallel", type=int, default=2, help="runs side by side")
    p.add_argument("--threads", type=int, default=1, help="torch threads per run")
    p.add_argument(
        "--time-limit", type=float, default=60, help="minutes per run: then SIGTERM (it saves, exits)"
    )
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "cpu-dmc-mini", help="full run folders")
    p.add_argument(
        "--out", type=Path, default=ROOT / "results" / "cpu-dmc-mini", help="kept eval.csv/config.json"
    )
    p.add_argument("--dry-run", action="store_true", help="print the commands and stop")
    return p.parse_args(argv)


def commands(args: argparse.Namespace) -> dict[str, list[str]]:
    """run name -> command line; the same flags for every agent, Newt planning as in the paper."""
    shared = ["--tasks", *args.tasks, "--model-size", args.model_size, "--utd", str(args.utd),
              "--batch-size", str(args.batch_size), "--learning-starts", str(args.learning_starts),
              "--total-timesteps", str(args.total_timesteps), "--eval-every", str(args.eval_every),
              "--eval-episodes", str(args.eval_episodes), "--device", "cpu"]  # fmt: skip
    runs = {}  # Newt first: the longest run starts at once, the others share the second slot meanwhile
    for agent, seeds in sorted(zip(SCRIPTS, args.seeds, strict=True), key=lambda a: a[0] != "newt"):
        script = SCRIPTS[agent]
        for seed in range(1, seeds + 1):
            name = f"{agent}__seed{seed}"
            run_dir = str(args.runs / name)
            runs[name] = [sys.executable, script, *shared, "--seed", str(seed), "--run-dir", run_dir]
    return runs


def run_one(name: str, command: list[str], args: argparse.Namespace) -> tuple[str, int, float]:
    (args.runs / name).mkdir(parents=True, exist_ok=True)
    # torch takes its thread count from OMP_NUM_THREADS in all three scripts
    env = os.environ | {"OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    start = time.time()
    with open(args.runs / name / "stdout.log", "w") as log:
        proc = subprocess.Popen(command, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            code = proc.wait(timeout=args.time_limit * 60)
        except (
            subprocess.TimeoutExpired
        ):  # the run saves latest.pt at this step and exits 143: its curve so far
            proc.send_signal(signal.SIGTERM)
            code = proc.wait()
    if code in (0, 128 + signal.SIGTERM):
        (args.out / name).mkdir(parents=True, exist_ok=True)
        for file in ("config.json", "eval.csv"):
            shutil.copy(args.runs / name / file, args.out / name / file)
    return name, code, time.time() - start


def final_scores(eval_csv: Path) -> tuple[int, dict[str, float], float]:
    """(last step, task -> mean final score over its episodes, wall-clock hours at that evaluation)."""
    with open(eval_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    last = max(int(r["step"]) for r in rows)
    final = [r for r in rows if int(r["step"]) == last]
    tasks = {r["task"] for r in final}
    scores = {t: sum(float(r["score"]) for r in final if r["task"] == t) / sum(r["task"] == t for r in final)
              for t in sorted(tasks)}  # fmt: skip
    return last, scores, max(float(r["wallclock_s"]) for r in final) / 3600


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    runs = commands(args)
    if args.dry_run:
        for name, command in runs.items():
            print(f"{name}: {' '.join(command[1:])}")
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(args.parallel) as pool:
        results = list(pool.map(lambda item: run_one(*item, args), runs.items()))
    failed = [name for name, code, _ in results if code not in (0, 128 + signal.SIGTERM)]
    for name, code, seconds in results:
        if name in failed:
            print(f"{name}: FAILED (exit {code}), see {args.runs / name / 'stdout.log'}")
            continue
        step, scores, hours = final_scores(args.out / name / "eval.csv")
        per_task = " ".join(f"{t}={s:.3f}" for t, s in scores.items())
        mean = sum(scores.values()) / len(scores)
        limit = " (stopped at --time-limit)" if code else ""
        print(
            f"{name}: step={step} mixture={mean:.3f} {per_task} hours={hours:.2f} (process {seconds / 3600:.2f})"
            + limit
        )
    plot = [sys.executable, "plot_results.py", str(args.out), "--out", str(args.out / "figures")]
    subprocess.run(plot, cwd=ROOT, check=False)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
