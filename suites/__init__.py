"""Backends of the MMBench domains, one module per domain; `envs.py` is the one interface the agents import.

A domain module `suites/<name>.py` holds:
    SUITE                      the suite key (`atari`, ...); `HELDOUT` too where the domain has held-out tasks
    specs() -> list[TaskSpec]  its task table in MMBench order (plain Python: importing the module never
                               imports the simulator, so `envs.py list` works without the optional package)
    Backend(spec, seed)        one task: `reset(seed | None) -> obs` (float32, native size) and
                               `step(action) -> (obs, reward, success)`, action float64 in [-1, 1]^action_dim,
                               reward summed over the action repeat, success 0/1 (0 where the task has none)
The simulator package is imported inside `Backend` through `require`, so a missing package fails with one line
naming it and the pip command, for that domain only.
"""

from __future__ import annotations

import importlib
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np


class NotAvailableError(ValueError):
    """A registered task or encoder that cannot be built on this installation."""


def require(module: str, pip_name: str):
    """Imports an optional package or fails with one line naming the pip command."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise NotAvailableError(
            f"this task needs the '{module}' package: pip install {pip_name} ({exc})"
        ) from None


@contextmanager
def global_rng_from(rng: np.random.RandomState):
    """Makes numpy's global legacy RNG draw from `rng` inside the block, then puts the caller's state back.

    MMBench draws some tasks' randomness from numpy's global RNG; a backend keeps its own `RandomState(seed)` and
    runs the drawing calls inside this block, so that `np.random.seed(s)` plus seed s gives MMBench's numbers,
    while every env of a vector env has its own reproducible stream and the caller's global RNG is untouched.
    """
    outside = np.random.get_state()
    np.random.set_state(rng.get_state())
    try:
        yield
    finally:
        rng.set_state(np.random.get_state())
        np.random.set_state(outside)


def heuristic_discount(episode_length: int) -> float:
    """MMBench's default discount: (f - 1) / f with f = episode_length / 5, clipped to [0.95, 0.995]."""
    frames = episode_length / 5
    return float(np.clip((frames - 1) / frames, 0.95, 0.995))


@dataclass(frozen=True)
class TaskSpec:
    name: str
    suite: str
    body: str  # what is being controlled (shared by the tasks of one body)
    goal: str  # what the task asks for
    obs_dim: int  # native flat observation size before padding
    action_dim: int
    episode_length: int  # agent steps
    action_repeat: int
    discount: float
    # score = clip((return - lo) / (hi - lo), 0, 1); None means "success flag at the final step"
    score_range: tuple[float, float] | None
    native_id: str  # how the backend finds the task (dm_control "domain/task", gymnasium id, ...)
    has_success: bool = False  # whether the task defines success (eval.csv leaves the column empty otherwise)

    @property
    def instruction(self) -> str:
        return f"{self.body} {self.goal}"

    @property
    def score_rule(self) -> str:
        if self.score_range is None:
            return "success at final step"
        lo, hi = self.score_range
        shifted = "R" if lo == 0 else f"(R + {-lo:g})"
        return f"clip({shifted} / {hi - lo:g}, 0, 1)"

    def score(self, episode_return: float, success: float) -> float:
        if self.score_range is None:
            return float(success)
        lo, hi = self.score_range
        return float(np.clip((episode_return - lo) / (hi - lo), 0.0, 1.0))
