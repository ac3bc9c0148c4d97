"""Tests of suites/pygame/: every recorded (task, seed) of MMBench's own pygame games replays identically through
`envs.make_env` (tests/mmbench_fixture.py; games not built yet are skipped), sizes and episode lengths equal
MMBench's tasks.json, the held-out games (no fixture) are deterministic per seed with the right shapes, frames
render headless, and a missing pygame or game module is one clear error."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

import envs
import mmbench_fixture
from suites import pygame as pygame_suite

SHARED_TABLE = Path(__file__).resolve().parents[1] / "assets" / "mmbench_clip_text_embeddings.npz"
MMBENCH_ORDER = (
    "cowboy coinrun spaceship pong bird-attack highway landing air-hockey rocket-collect chase-evade coconut-dodge "
    "cartpole-balance cartpole-swingup cartpole-balance-sparse cartpole-swingup-sparse cartpole-tremor "
    "point-maze-var1 point-maze-var2 point-maze-var3"
).split()
HELDOUT_ORDER = (
    "point-maze-var4 point-maze-var5 point-maze-var6 point-maze-var7 point-maze-var8 reacher-easy reacher-hard "
    "reacher-var1 reacher-var2"
).split()


def game_built(task: str) -> bool:
    module = envs.get_spec(task).native_id.split(".")[0]
    return importlib.util.find_spec(f"suites.pygame.{module}") is not None


def test_suites_are_mmbench_task_sets_in_order():
    assert envs.resolve_tasks("pygame") == [f"pygame-{name}" for name in MMBENCH_ORDER]
    assert envs.resolve_tasks("pygame-heldout") == [f"pygame-{name}" for name in HELDOUT_ORDER]
    _, facts = mmbench_fixture.load("pygame")
    assert list(facts["tasks"]) == envs.resolve_tasks("pygame")
    assert "pygame-heldout" in envs.HELDOUT_DOMAINS and "pygame-heldout" not in envs.SOUP_DOMAINS


def test_dims_lengths_and_scores_equal_mmbench():
    table = np.load(SHARED_TABLE)
    action_dim = dict(zip(table["names"].tolist(), table["action_dim"].tolist(), strict=True))
    length = dict(zip(table["names"].tolist(), table["max_episode_steps"].tolist(), strict=True))
    _, facts = mmbench_fixture.load("pygame")
    for task in envs.resolve_tasks("pygame") + envs.resolve_tasks("pygame-heldout"):
        spec = envs.get_spec(task)
        assert (spec.action_dim, spec.episode_length, spec.action_repeat) == (
            action_dim[task],
            length[task],
            1,
        ), task
        assert spec.discount == envs.heuristic_discount(spec.episode_length), task
        assert spec.has_success == ("point-maze" in task) == (spec.score_range is None), task
        if task in facts["tasks"]:
            fact = facts["tasks"][task]
            assert (spec.obs_dim, spec.episode_length) == (fact["obs_dim"], fact["episode_length"]), task
            assert (
                fact["action_low"] == [-1.0] * spec.action_dim
                and fact["action_high"] == [1.0] * spec.action_dim
            )
    pong, dodge = envs.get_spec("pygame-pong"), envs.get_spec("pygame-coconut-dodge")
    assert pong.score(0.0, 0.0) == 0.5 and pong.score(-4.0, 0.0) == 0.0 and dodge.score(-3.0, 0.0) == 0.8


@pytest.mark.parametrize(("task", "seed"), mmbench_fixture.cases("pygame"))
def test_rollout_matches_mmbench(task, seed):
    """Reset observation, the first 50 steps, every reward, success flag, score and truncation of MMBench's
    PygameWrapper over the fixture's 200 actions."""
    if not game_built(task):
        pytest.skip("game not built yet")
    mmbench_fixture.assert_matches_reference("pygame", task, seed)


# games whose whole recorded rollout (not only its first 50 steps) is checked: the tremor's first shake, for one,
# comes after step 50; add a game here once its full rollout matches
FULL_HORIZON_GAMES = (
    "pong", "cartpole", "point_maze", "cowboy", "coinrun", "spaceship", "bird_attack", "highway", "landing",
    "air_hockey", "rocket_collect", "chase_evade", "coconut_dodge",
)  # fmt: skip


@pytest.mark.parametrize(
    ("task", "seed"),
    [
        (t, s)
        for t, s in mmbench_fixture.cases("pygame")
        if envs.get_spec(t).native_id.split(".")[0] in FULL_HORIZON_GAMES
    ],
)
def test_whole_rollout_matches_mmbench(task, seed):
    arrays, _ = mmbench_fixture.load("pygame")
    reference = arrays[f"{task}|{seed}|observations"]
    ours = mmbench_fixture.replay(task, seed, arrays[f"{task}|{seed}|actions"])["observations"]
    np.testing.assert_allclose(
        ours, reference, rtol=0, atol=mmbench_fixture.STEP_ATOL, err_msg=f"{task} seed {seed}"
    )


@pytest.mark.parametrize("task", [f"pygame-{name}" for name in HELDOUT_ORDER])
def test_heldout_games_are_deterministic_per_seed(task):
    """No MMBench fixture exists for the held-out tasks: shapes, lengths, finite values, same seed -> same
    rollout, another seed -> another start."""
    spec = envs.get_spec(task)
    actions = np.random.default_rng(0).uniform(-1, 1, (spec.episode_length, spec.action_dim))

    def rollout(seed):
        env = envs.make_env(task, seed=seed)
        obs, _ = env.reset()
        observations, rewards, truncated = [obs], [], False
        for action in actions:
            assert not truncated
            obs, reward, terminated, truncated, info = env.step(action)
            assert not terminated and obs.shape == (spec.obs_dim,) and obs.dtype == np.float32
            observations.append(obs)
            rewards.append(reward)
        assert truncated and 0.0 <= info["score"] <= 1.0
        return np.array(observations), np.array(rewards)

    first, again, other = rollout(3), rollout(3), rollout(4)
    assert np.isfinite(first[0]).all() and first[0].shape == (spec.episode_length + 1, spec.obs_dim)
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    assert not np.array_equal(first[0][0], other[0][0])


def test_missing_pygame_names_the_pip_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)  # makes `import pygame` fail
    with pytest.raises(envs.NotAvailableError, match=r"pip install pygame-ce==2\.5\.8"):
        envs.make_env("pygame-cartpole-balance", 0)


def test_missing_game_module_fails_for_its_tasks_only(monkeypatch):
    real_import = pygame_suite.importlib.import_module

    def without_pong(name, *args):
        if name == "suites.pygame.pong":
            raise ModuleNotFoundError(f"No module named '{name}'", name=name)
        return real_import(name, *args)

    monkeypatch.setattr(pygame_suite.importlib, "import_module", without_pong)
    with pytest.raises(envs.NotAvailableError, match=r"pygame-pong: game not built yet .*pong\.py"):
        envs.make_env("pygame-pong", 0)
    envs.make_env("pygame-cartpole-balance", 0).reset()


def test_frames_render_headless():
    for task in ("pygame-cartpole-tremor", "pygame-point-maze-var1", "pygame-reacher-hard", "pygame-pong"):
        env = envs.make_env(task, seed=0)
        env.reset()
        for _ in range(60):  # far enough for the tremor to shake the frame
            env.step(np.zeros(env.spec_.action_dim))
        state = env.backend.game.np_random.bit_generator.state
        frame = env.backend.render()
        assert frame.shape == (224, 224, 3) and frame.dtype == np.uint8 and frame.std() > 5, task
        assert env.backend.game.np_random.bit_generator.state == state, (
            f"{task}: drawing moved the state's RNG"
        )


def test_project_defined_mazes_are_new_layouts():
    """var5-var8 (not built by MMBench's code): var5, var7, var8 are fixed layouts unlike var1-var4 and each other,
    var6 draws a template per episode."""
    grids = {}
    for k in range(1, 9):
        env = envs.make_env(f"pygame-point-maze-var{k}", seed=0)
        env.reset()
        grids[k] = env.backend.game.grid.copy()
        env.reset()
        assert (k == 6) or np.array_equal(grids[k], env.backend.game.grid), k
    for a in (5, 7, 8):
        assert all(not np.array_equal(grids[a], grids[b]) for b in range(1, 9) if b != a), a
    env = envs.make_env("pygame-point-maze-var6", seed=0)
    layouts = set()
    for _ in range(12):
        env.reset()
        layouts.add(env.backend.game.grid.tobytes())
    assert len(layouts) >= 3


@pytest.mark.parametrize("task", ["pygame-coinrun", "pygame-spaceship"])
def test_global_rng_draws_come_from_the_game(task):
    """MMBench draws coinrun's and spaceship's trails from numpy's global RNG; here each game draws them from its
    own seeded RandomState: the caller's global state is untouched, a seeded reset is reproducible on its own,
    and `reset()` goes on to new trails."""
    np.random.seed(123)
    outside = np.random.get_state()[1].copy()
    env = envs.make_env(task, seed=5)
    first = env.reset(seed=5)[0]
    for _ in range(100):
        env.step(np.zeros(env.spec_.action_dim))
    assert np.array_equal(env.reset(seed=5)[0], first)
    np.random.seed(999)  # whatever the caller does to the global RNG
    assert np.array_equal(envs.make_env(task, seed=5).reset()[0], first)
    assert not np.array_equal(env.reset()[0], first)
    assert np.array_equal(np.random.get_state()[1][:10], np.random.RandomState(999).get_state()[1][:10])
    np.random.seed(123)
    envs.make_env(task, seed=5).reset(seed=5)
    assert np.array_equal(np.random.get_state()[1], outside)


def test_spaceship_asteroid_outlives_the_episode():
    """MMBench's reset never clears the asteroid: one on screen at the end of an episode flies on into the next
    (`reset()`), while `reset(seed)` starts over as a new game."""
    env = envs.make_env("pygame-spaceship", seed=0)
    game = env.backend.game
    first = env.reset(seed=0)[0]
    for seed in range(50):  # find a step with an asteroid on screen, then start a new episode there
        env.reset(seed=seed)
        for _ in range(200):
            env.step(np.zeros(2))
            if game.asteroid is not None and game.asteroid[0] < 150:
                break
        if game.asteroid is not None and game.asteroid[0] < 150:
            break
    rock = list(game.asteroid[:2])
    obs = env.reset()[0]
    assert obs[12] * 224 == pytest.approx(rock[0], abs=1e-3) and obs[13] * 224 == pytest.approx(
        rock[1], abs=1e-3
    )
    assert np.array_equal(env.reset(seed=0)[0], first)


def test_highway_crash_flag_stays_without_frames():
    """MMBench counts the crash flag down only while drawing; its state rollouts keep it at 1 after a crash, and
    here drawing frames does not change it."""
    env = envs.make_env("pygame-highway", seed=0)
    env.reset(seed=0)
    flags = []
    for t in range(500):
        obs, reward, *_ = env.step(np.array([1.0, 0.0]) if t % 40 < 20 else np.array([-1.0, 0.3]))
        if t % 7 == 0:
            env.backend.render()
        flags.append(obs[4])
    crash = flags.index(1.0)
    assert set(flags[:crash]) == {0.0} and set(flags[crash:]) == {1.0}


@pytest.mark.parametrize(
    "task",
    ["pygame-cowboy", "pygame-coinrun", "pygame-spaceship", "pygame-bird-attack", "pygame-highway",
     "pygame-landing", "pygame-air-hockey", "pygame-rocket-collect", "pygame-chase-evade", "pygame-coconut-dodge"],
)  # fmt: skip
def test_frames_render_headless_of_every_arcade_game(task):
    env = envs.make_env(task, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    for t in range(260 if "bird" in task else 60):  # far enough for the boss bird to appear
        env.step(rng.uniform(-1, 1, env.spec_.action_dim))
        if t % 25 == 0:
            env.backend.render()
    game = env.backend.game
    state = game.np_random.bit_generator.state
    frame = env.backend.render()
    assert frame.shape == (224, 224, 3) and frame.dtype == np.uint8 and frame.std() > 5, task
    assert game.np_random.bit_generator.state == state, f"{task}: drawing moved the state's RNG"
