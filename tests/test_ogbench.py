"""Tests of suites/ogbench.py: every recorded (task, seed) of MMBench's own ogbench code replays identically
through `envs.make_env` (tests/mmbench_fixture.py), sizes and episode lengths equal MMBench's tasks.json, the
re-created maze layouts are the walls the simulator gets, success and the dense reward at the goal, per-env
draws of MMBench's global-RNG randomness, and a missing ogbench is one clear error."""

import sys
from pathlib import Path

import numpy as np
import pytest

import envs
import mmbench_fixture
from suites import ogbench

SHARED_TABLE = Path(__file__).resolve().parents[1] / "assets" / "mmbench_clip_text_embeddings.npz"
MMBENCH_ORDER = (
    "og-ant og-antball og-point-arena og-point-maze og-point-bottleneck og-point-circle og-point-spiral "
    "og-ant-arena og-ant-maze og-ant-bottleneck og-ant-circle og-ant-spiral"
).split()
HELDOUT_ORDER = ["og-point-var1", "og-point-var2"]


def test_suites_are_mmbench_task_sets_in_order():
    assert envs.resolve_tasks("ogbench") == MMBENCH_ORDER
    assert envs.resolve_tasks("ogbench-heldout") == HELDOUT_ORDER
    _, facts = mmbench_fixture.load("ogbench")
    assert list(facts["tasks"]) == MMBENCH_ORDER


def test_dims_lengths_and_rules_equal_mmbench():
    table = np.load(SHARED_TABLE)
    action_dim = dict(zip(table["names"].tolist(), table["action_dim"].tolist(), strict=True))
    length = dict(zip(table["names"].tolist(), table["max_episode_steps"].tolist(), strict=True))
    _, facts = mmbench_fixture.load("ogbench")
    for task in MMBENCH_ORDER + HELDOUT_ORDER:
        spec = envs.get_spec(task)
        assert (spec.action_dim, spec.episode_length) == (action_dim[task], length[task]), task
        if (
            task in facts["tasks"]
        ):  # the observation MMBench returns (36 for the ant mazes, not the declared 29)
            fact = facts["tasks"][task]
            assert spec.obs_dim == fact["obs_dim"], task
            assert (spec.episode_length, spec.action_repeat) == (
                fact["episode_length"],
                fact["action_repeat"],
            )
        else:
            assert (spec.obs_dim, spec.action_repeat) == (9, 4), task
        if task == "og-ant":  # no success notion: scored by the clipped return
            assert spec.score_range == (0.0, 250.0) and not spec.has_success and spec.discount == 0.99
        else:
            assert spec.score_range is None and spec.has_success, task
            assert spec.discount == (0.975 if spec.episode_length == 200 else 0.95), task


@pytest.mark.parametrize(("task", "seed"), mmbench_fixture.cases("ogbench"))
def test_rollout_matches_mmbench(task, seed):
    """Observations, rewards, success, scores and truncation of MMBench's OGBenchWrapper (fixture actions)."""
    mmbench_fixture.assert_matches_reference("ogbench", task, seed)


def _wall_cells(env) -> set[tuple[int, int]]:
    """The (i, j) maze cells holding a wall block in the compiled MuJoCo model, read from their positions."""
    model, cells = env.unwrapped.model, set()
    for g in range(model.ngeom):
        if (model.geom(g).name or "").startswith("block_"):
            x, y = model.geom_pos[g][:2]
            cells.add(env.unwrapped.xy_to_ij((x, y)))
    return cells


@pytest.mark.parametrize("maze", sorted(ogbench.MAZE_LAYOUTS))
def test_added_layouts_are_the_simulated_walls(maze):
    """Each '#' of a re-created layout is a 4 x 4 wall block at its cell in the model, and nothing else is."""
    env = ogbench._build(f"point/{maze}")
    layout = ogbench.MAZE_LAYOUTS[maze]
    expected = {(i, j) for i, row in enumerate(layout) for j, c in enumerate(row) if c == "#"}
    assert _wall_cells(env) == expected
    assert np.allclose(env.unwrapped.model.geom("block_{}_{}".format(*min(expected))).size, [2.0, 2.0, 1.0])


@pytest.mark.parametrize(
    ("maze", "count"), [("arena", 48), ("medium", 10), ("bottleneck", 312), ("circle", 300), ("spiral", 204)]
)
def test_task_lists_start_and_end_in_free_cells(maze, count):
    """MMBench's task tables (sizes from its wrapper and ogbench_maze.py); no start or goal inside a wall."""
    env = ogbench._build(f"point/{maze}")
    walls = _wall_cells(env)
    tasks = env.unwrapped.task_infos
    assert len(tasks) == env.unwrapped.num_tasks == count
    for info in tasks:
        assert info["init_ij"] not in walls and info["goal_ij"] not in walls, info
        i, j = info["goal_ij"]
        assert info["goal_xy"] == (4.0 * j - 4.0, 4.0 * i - 4.0)


def test_medium_maze_tasks_are_mmbench_edits_of_ogbench():
    tasks = ogbench.maze_tasks("medium")
    assert tasks[2] == ((5, 3), (2, 4)) and tasks[3] == (
        (2, 2),
        (6, 1),
    )  # task 3's goal, task 4's start moved
    assert tasks[5:] == [
        ((2, 1), (4, 5)),
        ((6, 5), (4, 6)),
        ((2, 2), (4, 4)),
        ((6, 1), (2, 1)),
        ((6, 3), (3, 3)),
    ]


def test_heldout_mazes_share_the_task_cells_of_their_training_twins():
    assert ogbench.maze_tasks("var1") == ogbench.maze_tasks("circle")
    assert ogbench.maze_tasks("var2") == ogbench.maze_tasks("bottleneck")
    assert ogbench.MAZE_LAYOUTS["var1"] != ogbench.MAZE_LAYOUTS["circle"]


# returns of MMBench's own code (nicklashansen/newt 75def92 `envs/ogbench.py`; ogbench 1.2.2, gymnasium 1.4.0)
# on the held-out tasks, which the shared fixture does not cover: the fixture protocol with 10 straight runs
# of 10 steps each (`_sweeping_actions`), long enough to run into walls; measured once, outside this project
HELDOUT_REFERENCE_RETURNS = {
    ("og-point-var1", 0): -101.9793843767341,
    ("og-point-var1", 1): -113.9131279618211,
    ("og-point-var1", 2): -81.78367474004578,
    ("og-point-var1", 3): -67.74892955266267,
    ("og-point-var2", 0): -104.74567400459746,
    ("og-point-var2", 1): -111.68404059884841,
    ("og-point-var2", 2): -183.5072398065139,
    ("og-point-var2", 3): -114.29340682617783,
}


def _sweeping_actions(seed: int) -> np.ndarray:
    return np.repeat(np.random.default_rng(seed).uniform(-1, 1, (10, 2)), 10, axis=0).astype(np.float32)


@pytest.mark.parametrize(("task", "seed"), sorted(HELDOUT_REFERENCE_RETURNS))
def test_heldout_return_matches_mmbench(task, seed):
    ours = mmbench_fixture.replay(task, seed, _sweeping_actions(seed))
    assert ours["truncated"][-1] == 1.0 and ours["truncated"][:-1].sum() == 0.0
    np.testing.assert_allclose(ours["rewards"].sum(), HELDOUT_REFERENCE_RETURNS[task, seed], rtol=1e-9)


@pytest.mark.parametrize(("task", "tolerance"), [("og-point-spiral", 1.0), ("og-ant-circle", 0.5)])
def test_reaching_the_goal_is_success_and_dense_reward(task, tolerance):
    """The fixture's random actions never reach a maze goal: put the body on the goal, then the goal away."""
    env = envs.make_env(task, seed=4)
    env.reset()
    inner = env.backend.inner
    goal = np.array(inner.get_oracle_rep())
    inner.set_xy(goal)
    obs, reward, terminated, truncated, info = env.step(np.zeros(env.spec_.action_dim))
    xy = inner.get_xy()
    assert (
        np.linalg.norm(xy - goal) < tolerance and not terminated
    )  # MMBench never ends an episode at the goal
    assert info["success"] == 1.0 and info["score"] == 1.0
    assert 0.9 < reward <= 1.0  # success minus a small distance and velocity cost
    np.testing.assert_allclose(
        obs[-1], np.linalg.norm(xy - goal) / 20, rtol=1e-5
    )  # last entry: distance / 20
    inner.set_goal(
        goal_xy=inner.get_xy() + np.array([tolerance + 0.3, 0.0])
    )  # moving the goal needs no physics
    _, reward, _, _, info = env.step(np.zeros(env.spec_.action_dim))
    assert info["success"] == 0.0 and info["score"] == 0.0 and reward < 0.0


def test_draws_come_from_the_env_not_the_global_rng():
    """MMBench draws task and noise from numpy's global RNG; here each env draws from its own seed's stream,
    the caller's global state stays untouched, and `np.random.seed(s)` + seed s is the same stream."""
    np.random.seed(123)
    _, key, pos, *_ = np.random.get_state()
    first = envs.make_env("og-point-circle", seed=7).reset()[0]
    _, key_after, pos_after, *_ = np.random.get_state()
    assert np.array_equal(key_after, key) and pos_after == pos
    np.random.seed(999)  # whatever the caller did to the global RNG
    env = envs.make_env("og-point-circle", seed=7)
    assert np.array_equal(env.reset()[0], first)  # first reset uses the construction seed
    other = envs.make_env("og-point-circle", seed=8).reset()[0]
    assert not np.array_equal(other[4:6], first[4:6])  # another seed, another goal
    for _ in range(env.spec_.episode_length):
        env.step(np.ones(2))
    second = env.reset()[0]
    assert not np.array_equal(second[4:6], first[4:6])  # the stream goes on to a new task
    assert np.array_equal(env.reset(seed=7)[0], first)  # and a reset seed restarts it


def test_vector_env_draws_distinct_reproducible_tasks():
    def goals() -> np.ndarray:
        vec = envs.make_multitask_env(
            ["og-point-maze"], seed=3, envs_per_task=3, mode="sync", encoder="onehot"
        )
        obs, _ = vec.reset()
        vec.close()
        return obs[:, 4:6]  # the goal entries of the point observation

    first = goals()
    assert len({tuple(g) for g in first}) == 3
    assert np.array_equal(goals(), first)


def test_og_ant_direction_is_a_unit_vector_redrawn_every_100_steps():
    env = envs.make_env("og-ant", seed=2)
    obs, _ = env.reset()
    directions = [obs[-2:]]
    for t in range(1, 201):
        obs, *_ = env.step(np.zeros(8))
        if t % 100 == 0:
            directions.append(obs[-2:])
        else:
            assert np.array_equal(obs[-2:], directions[-1]), t
    assert np.allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-6)
    assert not np.allclose(directions[0], directions[1]) and not np.allclose(directions[1], directions[2])


def test_missing_ogbench_names_the_pip_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "ogbench", None)  # makes `import ogbench` fail
    with pytest.raises(envs.NotAvailableError, match=r"pip install ogbench==1\.2\.2"):
        envs.make_env("og-point-maze", 0)
