"""benchmarks/learning_curves.py: one setting for every agent, and a run past --time-limit keeps its curve."""

import csv
import json
import os
import subprocess
import sys

from conftest import ROOT


def test_every_agent_gets_the_same_flags_and_newt_starts_first(capsys):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import learning_curves

    assert learning_curves.main(["--dry-run", "--total-timesteps", "3000"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    names = [line.split(":")[0] for line in lines]
    assert names == ["newt__seed1", "mrq__seed1", "mrq__seed2", "td3__seed1", "td3__seed2"]
    shared = {line.split(": ", 1)[1].split(" ", 1)[1].split(" --seed ")[0] for line in lines}
    assert len(shared) == 1 and "--total-timesteps 3000" in shared.pop()


def test_a_run_stopped_at_the_time_limit_keeps_its_evaluations(tmp_path):
    cmd = [sys.executable, "benchmarks/learning_curves.py", "--seeds", "1", "0", "0", "--tasks", "cartpole-balance",
           "--total-timesteps", "1000000", "--learning-starts", "300", "--eval-every", "300", "--eval-episodes", "1",
           "--time-limit", "0.75", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]  # fmt: skip
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=os.environ | {"OMP_NUM_THREADS": "1"},
                       timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    line = next(line for line in p.stdout.splitlines() if line.startswith("mrq__seed1:"))
    assert line.endswith("(stopped at --time-limit)"), p.stdout
    with open(tmp_path / "out" / "mrq__seed1" / "eval.csv", newline="") as f:
        steps = sorted({int(r["step"]) for r in csv.DictReader(f)})
    assert steps[0] == 0 and len(steps) >= 2 and f"step={steps[-1]} " in line
    config = json.loads((tmp_path / "out" / "mrq__seed1" / "config.json").read_text())
    assert config["args"]["total_timesteps"] == 1_000_000
    assert (tmp_path / "runs" / "mrq__seed1" / "checkpoints" / "latest.pt").exists()
