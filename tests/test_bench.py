"""benchmarks/bench.py runs a script at a tiny scale and writes a valid JSON report."""

import json
import os
import subprocess
import sys

from conftest import ROOT


def run_bench(out, algo: str, learning_starts: int, total: int):
    """One small-size bench of `algo` on cartpole-balance at UTD 0.25; returns (stdout, JSON report)."""
    cmd = [sys.executable, "benchmarks/bench.py", "--algos", algo, "--sizes", "small", "--tasks", "cartpole-balance",
           "--learning-starts", str(learning_starts), "--total-timesteps", str(total), "--utd", "0.25",
           "--out", str(out)]  # fmt: skip
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout, json.loads(out.read_text())


def test_bench_tiny_run_writes_json(tmp_path):
    stdout, report = run_bench(tmp_path / "bench.json", "td3", 300, 420)
    assert report["meta"]["device"] == "cpu" and report["meta"]["tasks"] == ["cartpole-balance"]
    (row,) = report["results"]
    assert row["algo"] == "td3" and row["size"] == "small"
    assert row["params"] > 100_000 and row["update_calls"] >= 20 and row["act_calls"] >= 100
    assert 0 < row["update_ms"] < 60_000 and 0 < row["act_ms"] < 10_000
    assert row["env_steps_per_s"] > 0 and row["peak_rss_mb"] > 50
    assert "| td3_multitask.py | small |" in stdout


def test_bench_newt_times_planned_and_prior_acting(tmp_path):
    """Newt's row has both acting times, and the closing evaluation (from the prior) keeps a CPU run short.

    Newt samples finished episodes only: the 500 seeding steps are one whole cartpole episode.
    """
    stdout, report = run_bench(tmp_path / "bench.json", "newt", 500, 530)
    (row,) = report["results"]
    assert row["algo"] == "newt" and row["act_plan_calls"] >= 25 and row["act_policy_calls"] >= 100
    assert row["act_plan_ms"] > row["act_policy_ms"] > 0 and row["update_calls"] >= 5
    assert "| newt_multitask.py | small |" in stdout


def test_modes_and_suite_reach_the_scripts_flags_and_the_deadline_stops_runs(tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import argparse

    import bench

    import mrq_multitask

    args = argparse.Namespace(total_timesteps=10, size="large", suite="dmcontrol", tasks=["x"], utd=2.0,
                              device="cuda", mode="compile+cudagraphs", matmul_precision="high", learning_starts=5)  # fmt: skip
    flags = bench._flags("mrq", mrq_multitask, args, str(tmp_path))
    assert flags[:2] == ["--suite", "dmcontrol"] and "--tasks" not in flags
    assert {"--compile", "--cudagraphs"} <= set(flags) and flags[
        flags.index("--matmul-precision") + 1
    ] == "high"
    assert "--compile" not in bench._flags("mrq", mrq_multitask, argparse.Namespace(**vars(args) | {"mode": "eager"}),
                                           str(tmp_path))  # fmt: skip
    # a spent deadline starts no worker: every (size, script, mode) is a row saying so, size by size
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "benchmarks/bench.py", "--algos", "mrq", "ppo", "--sizes", "large", "small", "--modes",
           "eager", "compile", "--deadline-s", "0", "--out", str(out)]  # fmt: skip
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    rows = json.loads(out.read_text())["results"]
    assert [(r["size"], r["algo"], r["mode"]) for r in rows] == [
        ("large", "mrq", "eager"), ("large", "mrq", "compile"), ("large", "ppo", "eager"),
        ("small", "mrq", "eager"), ("small", "mrq", "compile"), ("small", "ppo", "eager"),
    ]  # fmt: skip
    assert (
        all("deadline" in r["error"] for r in rows) and "| mrq | large | compile | not run" in result.stdout
    )
