"""A killed or preempted run, resumed, leaves the records of one that never stopped (MR.Q, Newt, TD3).

Each script runs the same tiny two-task job three ways: uninterrupted; killed with SIGKILL after an evaluation
that came after its last checkpoint, then resumed; that resume stopped by SIGTERM (a scheduler's notice), then
resumed to the end. The interrupted chain logs to a stand-in `wandb` module and keeps one step checkpoint.
"""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TASKS = ["cartpole-balance", "walker-walk"]  # 2 envs: every count below is of env steps over both
TOTAL, EVAL_EVERY, SAVE_EVERY = 3000, 600, 1200
COMMON = ["--tasks", *TASKS, "--model-size", "small", "--batch-size", "32", "--eval-episodes", "1", "--seed", "3",
          "--utd", "0.05", "--log-every", "300", "--eval-every", str(EVAL_EVERY), "--save-every", str(SAVE_EVERY),
          "--total-timesteps", str(TOTAL)]  # fmt: skip
SCRIPTS = {  # Newt acts from its policy prior here: planning is not what this tests, and it is slow on a CPU
    "mrq_multitask.py": ["--learning-starts", "600"],
    "newt_multitask.py": ["--learning-starts", "1000", "--no-mpc"],
    "td3_multitask.py": ["--learning-starts", "600"],
}
FAKE_WANDB = """import json, os, uuid
class util:
    generate_id = staticmethod(lambda: uuid.uuid4().hex[:8])
def init(**kwargs):
    with open(os.environ["FAKE_WANDB_LOG"], "a") as f:
        f.write(json.dumps({k: kwargs.get(k) for k in ("id", "resume", "name")}) + "\\n")
def log(*args, **kwargs): pass
def finish(*args, **kwargs): pass
class Video:
    def __init__(self, *args, **kwargs): pass
"""


def start(script: str, *flags: str, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, script, *flags], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as f:  # a killed writer may leave half a line: only whole rows count here
        return [r for r in csv.DictReader(f) if None not in r.values()]


def last_step(rows_: list[dict]) -> int:
    return max((int(r["step"]) for r in rows_), default=-1)


def step_files(run: Path) -> list[int]:
    return sorted(int(p.stem[5:]) for p in (run / "checkpoints").glob("step_*.pt"))


def wait_until(proc: subprocess.Popen, condition, timeout: float = 300):
    deadline = time.time() + timeout
    while not condition():
        assert proc.poll() is None, (
            f"the run ended first (exit {proc.returncode}): {proc.stderr.read()[-2000:]}"
        )
        assert time.time() < deadline, "the run took too long"
        time.sleep(0.05)


def without_clock(rows_: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("wallclock_s", "sps")} for r in rows_]


def tensorboard_steps(run: Path, tag: str) -> list[int]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run), size_guidance={"scalars": 0})
    acc.Reload()
    return [e.step for e in acc.Scalars(tag)]


@pytest.mark.parametrize("script", list(SCRIPTS))
def test_killed_and_preempted_runs_resume_to_the_uninterrupted_records(script, tmp_path):
    fake = tmp_path / "fake"
    (fake / "wandb").mkdir(parents=True)
    (fake / "wandb" / "__init__.py").write_text(FAKE_WANDB)
    wandb_log = tmp_path / "wandb.jsonl"
    env = dict(
        os.environ, MUJOCO_GL="egl", OMP_NUM_THREADS="1", PYTHONPATH=str(fake), FAKE_WANDB_LOG=str(wandb_log)
    )
    flags = [*COMMON, *SCRIPTS[script]]
    full, run = tmp_path / "full", tmp_path / "run"
    p = subprocess.run([sys.executable, script, *flags, "--run-dir", str(full)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    full_eval = rows(full / "eval.csv")
    assert rows(full / "repr.csv")  # the probe is drawn before the kill: its rows are checked too
    latest = str(run / "checkpoints" / "latest.pt")
    chain = [*flags, "--run-dir", str(run), "--track", "--keep-checkpoints", "1"]

    # 1. SIGKILL as soon as an evaluation is logged past the last checkpoint
    proc = start(script, *chain, env=env)
    wait_until(proc, lambda: step_files(run) and last_step(rows(run / "eval.csv")) > step_files(run)[-1])
    proc.kill()
    proc.communicate()
    killed_at = step_files(run)[-1]
    assert last_step(rows(run / "eval.csv")) > killed_at  # rows the resume must drop and write again
    assert killed_at < TOTAL

    # 2. resume; SIGTERM once it has logged an evaluation of its own: it saves latest.pt at that step and exits
    proc = start(script, "--checkpoint", latest, *chain, env=env)
    wait_until(
        proc, lambda: last_step(rows(run / "eval.csv")) <= killed_at
    )  # the killed run's last rows dropped
    wait_until(proc, lambda: last_step(rows(run / "eval.csv")) > killed_at)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
    line = out.strip().splitlines()[-1]
    assert line.startswith(f"SIGTERM: saved {latest} at step ") and line.endswith(
        f"resume: --checkpoint {latest}"
    )
    stopped_at = int(line.split(" at step ")[1].split(";")[0])
    assert killed_at < stopped_at < TOTAL
    before_stop = [r for r in rows(run / "eval.csv") if int(r["step"]) <= stopped_at]

    # 3. resume to the end
    p = subprocess.run([sys.executable, script, "--checkpoint", latest, *chain], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    final_eval = rows(run / "eval.csv")
    keys = Counter((r["step"], r["task"]) for r in final_eval)
    assert keys == Counter((r["step"], r["task"]) for r in full_eval) and max(keys.values()) == 1
    for name in ("train.csv", "repr.csv"):  # the log rows and the representation metrics' rows
        assert Counter(r["step"] for r in rows(run / name)) == Counter(
            r["step"] for r in rows(full / name)
        ), name
    # up to the first checkpoint the same run; past the kill, what each segment wrote before its checkpoint
    assert without_clock([r for r in final_eval if int(r["step"]) <= killed_at]) == without_clock(
        [r for r in full_eval if int(r["step"]) <= killed_at]
    )
    assert [r for r in final_eval if int(r["step"]) <= stopped_at] == before_stop
    assert tensorboard_steps(run, "eval/avg_score") == sorted({int(r["step"]) for r in full_eval})
    assert step_files(run) == [TOTAL]  # --keep-checkpoints 1
    counters = torch.load(latest, weights_only=False)["counters"]
    if "evaluations" in counters:  # Newt's and TD3's --video-every count (MR.Q's is a function of the step)
        assert counters["evaluations"] == len({r["step"] for r in full_eval})
    inits = [json.loads(line) for line in wandb_log.read_text().splitlines()]
    assert (
        len(inits) == 3 and len({i["id"] for i in inits}) == 1 and all(i["resume"] == "allow" for i in inits)
    )
