"""Tests of suites/box2d.py: every recorded (task, seed) of MMBench's own Box2D code replays identically
through `envs.make_env` (tests/mmbench_fixture.py), sizes and episode lengths equal MMBench's tasks.json,
episodes never terminate, gymnasium's own module is left as it was, the per-env stand-in for MMBench's
global-RNG draws is reproducible, and a missing Box2D is one clear error."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import envs
import mmbench_fixture

ROOT = Path(__file__).resolve().parents[1]
SHARED_TABLE = ROOT / "assets" / "mmbench_clip_text_embeddings.npz"
MMBENCH_ORDER = [
    "bipedal-walker-flat", "bipedal-walker-uneven", "bipedal-walker-rugged", "bipedal-walker-hills",
    "bipedal-walker-obstacles", "lunarlander-land", "lunarlander-hover", "lunarlander-takeoff",
]  # fmt: skip


def test_suite_is_mmbench_task_set_in_order():
    assert envs.resolve_tasks("box2d") == MMBENCH_ORDER
    _, facts = mmbench_fixture.load("box2d")
    assert list(facts["tasks"]) == MMBENCH_ORDER


def test_dims_lengths_and_scores_equal_mmbench():
    table = np.load(SHARED_TABLE)
    action_dim = dict(zip(table["names"].tolist(), table["action_dim"].tolist(), strict=True))
    length = dict(zip(table["names"].tolist(), table["max_episode_steps"].tolist(), strict=True))
    _, facts = mmbench_fixture.load("box2d")
    for task in MMBENCH_ORDER:
        spec, fact = envs.get_spec(task), facts["tasks"][task]
        assert (spec.action_dim, spec.episode_length) == (action_dim[task], length[task]), task
        assert (spec.obs_dim, spec.action_dim, spec.episode_length) == (
            fact["obs_dim"], fact["action_dim"], fact["episode_length"]
        ), task  # fmt: skip
        assert spec.action_repeat == fact["action_repeat"] == 2 and spec.discount == 0.99, task
        assert not spec.has_success, task  # MMBench's Box2D tasks define no success
        divisor = 500.0 if task.startswith("lunarlander") else 250.0
        assert spec.score_range == (0.0, divisor), task
        assert spec.score(divisor / 2, 0.0) == 0.5 and spec.score(-10.0, 0.0) == 0.0, task


@pytest.mark.parametrize(("task", "seed"), mmbench_fixture.cases("box2d"))
def test_rollout_matches_mmbench(task, seed):
    """Observations, shaped rewards, scores and truncation of MMBench's Box2DWrapper over 200 actions."""
    mmbench_fixture.assert_matches_reference("box2d", task, seed)


def test_fallen_walker_keeps_stepping_to_the_time_limit():
    """MMBench drops `terminated`: a fallen walker steps on, each sub-step's -100 clipped to -1."""
    env = envs.make_env("bipedal-walker-flat", seed=0)
    env.reset(seed=0)
    rewards, truncated = [], False
    while not truncated:
        _, reward, terminated, truncated, info = env.step(
            np.array([1.0, 1.0, -1.0, -1.0])
        )  # topples the hull
        assert not terminated
        rewards.append(reward)
    assert len(rewards) == 250 and env.backend.env.game_over
    assert rewards[-1] == -2.0 and min(rewards) == -2.0 and info["score"] == 0.0


def test_gymnasium_module_globals_are_untouched():
    """Our walker sees MMBench's SCALE 15 and 224-pixel viewport; gymnasium's module (and walker) do not."""
    from gymnasium.envs.box2d import bipedal_walker, lunar_lander

    env = envs.make_env("bipedal-walker-hills", seed=3)
    env.reset(seed=3)
    env.step(np.zeros(4))
    assert (bipedal_walker.SCALE, bipedal_walker.VIEWPORT_W, bipedal_walker.VIEWPORT_H) == (30.0, 600, 400)
    assert (lunar_lander.VIEWPORT_W, lunar_lander.INITIAL_RANDOM) == (600, 1000.0)
    walker = env.backend.env
    assert walker.step.__globals__["SCALE"] == 15.0 and walker.step.__globals__["VIEWPORT_W"] == 224
    assert isinstance(walker, bipedal_walker.BipedalWalker)  # a subclass of gymnasium's, not a copy


def test_global_rng_draws_are_per_env_and_reproducible():
    """The hills (drawn from the global RNG in MMBench) follow the env's seed, continue on `reset()`, and
    never move the caller's global numpy state."""
    np.random.seed(123)
    outside = np.random.get_state()[1].copy()
    env = envs.make_env("bipedal-walker-hills", seed=5)
    first = env.reset(seed=5)[0]
    env.step(np.zeros(4))
    terrain = list(env.backend.env.terrain_y)
    assert np.array_equal(env.reset(seed=5)[0], first) and env.backend.env.terrain_y == terrain
    assert env.reset()[0].tolist() != first.tolist() and env.backend.env.terrain_y != terrain
    other = envs.make_env("bipedal-walker-hills", seed=6)
    other.reset()
    assert other.backend.env.terrain_y != terrain
    assert np.array_equal(np.random.get_state()[1], outside)


def test_importing_the_suite_does_not_import_box2d():
    code = (
        "import sys, envs; envs.get_spec('lunarlander-land'); "
        "print('Box2D' in sys.modules, 'pygame' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_missing_box2d_names_the_pip_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "Box2D", None)  # makes `import Box2D` fail
    with pytest.raises(envs.NotAvailableError, match=r"pip install gymnasium\[box2d\]==1\.4\.0"):
        envs.make_env("lunarlander-land", 0)
