"""Every agent trains end to end on a mixture of one task from each MMBench domain beside a DMControl task: the
padded multitask env, the task vectors, masks and replay of the scripts work across all domains at once.

RoboDesk steps at a few agent steps per second on a CPU and an evaluation steps every env until the longest
episode ends (1000 Atari steps), so the mixture with RoboDesk is a `slow` test; the default one has the other
domains (RoboDesk's backend is covered by its reference-rollout and env-checker tests)."""

import csv
import os
import subprocess
import sys

import pytest

import envs
from conftest import ROOT

# one task per domain: dmcontrol, atari, ogbench, box2d, pygame, maniskill (an offline one); + robodesk
FAST = [
    "cartpole-balance",
    "atari-pong",
    "og-point-maze",
    "bipedal-walker-flat",
    "pygame-pong",
    "ms-push-cube",
]
EVERY_DOMAIN = FAST + ["rd-open-slide"]
# Newt acts from its policy prior here: planning is exercised by its own smoke tests, and planned evaluation
# steps of every env until the 1000-step Atari episode ends would dominate this test
SCRIPTS = {"mrq_multitask.py": [], "newt_multitask.py": ["--no-mpc"], "td3_multitask.py": []}
RUNS = [pytest.param(script, FAST, id=f"{script}-fast") for script in SCRIPTS] + [
    pytest.param(script, EVERY_DOMAIN, id=f"{script}-every-domain", marks=pytest.mark.slow)
    for script in SCRIPTS
]


@pytest.mark.parametrize(("script", "tasks"), RUNS)
def test_agent_trains_on_every_domain_at_once(script, tasks, tmp_path):
    extra = SCRIPTS[script]
    missing = [t for t in tasks if t not in envs.TASKS]
    assert not missing, f"tasks not registered: {missing}"
    steps = 60 * len(tasks)  # 60 vector steps, the first 40 of them random
    run_dir = tmp_path / "run"
    flags = ["--tasks", *tasks, "--model-size", "small", "--batch-size", "32", "--eval-episodes", "1",
             "--eval-every", "0", "--total-timesteps", str(steps), "--learning-starts", str(40 * len(tasks)),
             "--utd", "0.05", "--run-dir", str(run_dir), *extra]  # fmt: skip
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, script, *flags], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=900)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().splitlines()[-1].startswith(f"final: step={steps} avg_score=")
    with open(run_dir / "eval.csv") as f:
        final = list(csv.DictReader(f))
    assert {r["step"] for r in final} == {
        str(steps)
    }  # --eval-every 0: one evaluation, at the end, in every script
    assert [r["task"] for r in final] == tasks
    assert [r["suite"] for r in final] == [envs.TASKS[t].suite for t in tasks]
    for r in final:
        assert 0.0 <= float(r["score"]) <= 1.0
        assert (r["success"] == "") == (not envs.TASKS[r["task"]].has_success), r
