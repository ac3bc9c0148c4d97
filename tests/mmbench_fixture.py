"""Replays MMBench's reference rollouts (`tests/data/mmbench_<domain>_reference_rollouts.npz` + `.json`, recorded
from MMBench's own code; the .json gives the protocol and per-task facts) through `envs.make_env` and compares
them step by step.

The protocol, as MMBench's trainer seeds a run plus one reset seed: `random.seed(s); np.random.seed(s);
torch.manual_seed(s)`, build the env, the same three calls again, one `reset(seed=s)`, then the fixture's actions
(uniform in the env's action box, float32) until the recorded rollout ends. A domain whose tasks draw from the
global numpy RNG must draw the same numbers in the same order for this to match.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from functools import cache
from pathlib import Path

import numpy as np

import envs

DATA_DIR = Path(__file__).resolve().parent / "data"
RESET_ATOL, STEP_ATOL, STEPS_COMPARED = 1e-6, 1e-4, 50


@cache
def load(domain: str) -> tuple[dict[str, np.ndarray], dict]:
    arrays = np.load(DATA_DIR / f"mmbench_{domain}_reference_rollouts.npz")
    facts = json.loads((DATA_DIR / f"mmbench_{domain}_reference_rollouts.json").read_text())
    return {k: arrays[k] for k in arrays.files}, facts


def cases(domain: str) -> list[tuple[str, int]]:
    """(task, seed) pairs recorded for a domain, in the fixture's task order."""
    arrays, facts = load(domain)
    return [
        (task, seed)
        for task in facts["tasks"]
        for seed in facts["seeds"]
        if f"{task}|{seed}|actions" in arrays
    ]


def _seed_everything(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def replay(task: str, seed: int, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Our env under the fixture's seeding protocol and actions: observations (T+1, D), rewards, success, score."""
    _seed_everything(seed)
    env = envs.make_env(task, seed=seed)
    _seed_everything(seed)
    obs, info = env.reset(seed=seed)
    out = {"observations": [obs], "rewards": [], "success": [], "score": [], "truncated": []}
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action.copy())
        assert not terminated
        out["observations"].append(obs)
        out["rewards"].append(reward)
        out["success"].append(info["success"])
        out["score"].append(info["score"])
        out["truncated"].append(truncated)
    env.close()
    return {k: np.asarray(v, dtype=np.float64) for k, v in out.items()}


def assert_matches_reference(domain: str, task: str, seed: int) -> None:
    """Reset observation within 1e-6, the first 50 steps' observations within 1e-4, every reward, success flag,
    score and truncation of the recorded rollout."""
    arrays, _ = load(domain)
    ref = {k.rsplit("|", 1)[1]: v for k, v in arrays.items() if k.startswith(f"{task}|{seed}|")}
    ours = replay(task, seed, ref["actions"])
    where = f"{task} seed {seed}"
    assert ours["observations"].shape == ref["observations"].shape, where
    np.testing.assert_allclose(
        ours["observations"][0], ref["observations"][0], rtol=0, atol=RESET_ATOL, err_msg=where
    )
    steps = slice(1, STEPS_COMPARED + 1)
    np.testing.assert_allclose(
        ours["observations"][steps], ref["observations"][steps], rtol=0, atol=STEP_ATOL, err_msg=where
    )
    np.testing.assert_allclose(ours["rewards"], ref["rewards"], rtol=1e-6, atol=STEP_ATOL, err_msg=where)
    np.testing.assert_array_equal(ours["success"], ref["success"], err_msg=where)
    np.testing.assert_allclose(ours["score"], ref["score"], rtol=1e-6, atol=STEP_ATOL, err_msg=where)
    np.testing.assert_array_equal(ours["truncated"], ref["truncated"].astype(np.float64), err_msg=where)


# replays the given cases of a domain through envs.make_env under the fixture's protocol and saves what it saw
_REPLAY_SCRIPT = """
import sys
import numpy as np
sys.path[:0] = [{root!r}, {tests!r}]
import mmbench_fixture
arrays, _ = mmbench_fixture.load({domain!r})
out = {{}}
for task, seed in {cases!r}:
    ours = mmbench_fixture.replay(task, seed, arrays[f"{{task}}|{{seed}}|actions"])
    out.update({{f"{{task}}|{{seed}}|{{key}}": value for key, value in ours.items()}})
np.savez({path!r}, **out)
"""


def replay_in_subprocess(
    domain: str, cases: list[tuple[str, int]], env_vars: dict[str, str], path: Path
) -> dict[tuple[str, int], dict[str, np.ndarray]]:
    """`replay` of every case in a fresh interpreter whose environment adds `env_vars` (numeric libraries read
    their kernel choice once, at load: OPENBLAS_CORETYPE, MKL_ENABLE_INSTRUCTIONS)."""
    root = DATA_DIR.parents[1]
    script = _REPLAY_SCRIPT.format(
        root=str(root), tests=str(DATA_DIR.parent), domain=domain, cases=list(cases), path=str(path)
    )
    env = {**os.environ, **env_vars}
    done = subprocess.run([sys.executable, "-c", script], cwd=root, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    keys = ("observations", "rewards", "success", "score", "truncated")
    with np.load(path) as saved:
        return {(task, seed): {key: saved[f"{task}|{seed}|{key}"] for key in keys} for task, seed in cases}
