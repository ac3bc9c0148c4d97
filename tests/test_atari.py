"""Tests of suites/atari.py: every recorded (task, seed) of MMBench's own Atari code replays identically
through `envs.make_env` (tests/mmbench_fixture.py), sizes and episode lengths equal MMBench's tasks.json, the
score rule is MMBench's per-game table, game over does not end an episode, and a missing ale-py is one clear
error."""

import sys
from pathlib import Path

import numpy as np
import pytest

import envs
import mmbench_fixture

SHARED_TABLE = Path(__file__).resolve().parents[1] / "assets" / "mmbench_clip_text_embeddings.npz"
MMBENCH_ORDER = (
    "alien assault asterix atlantis bank-heist battle-zone beamrider boxing chopper-command crazy-climber"
    " double-dunk gopher ice-hockey jamesbond kangaroo krull ms-pacman name-this-game phoenix pong"
    " road-runner robotank seaquest space-invaders tutankham upndown yars-revenge"
).split()


def test_suite_is_mmbench_task_set_in_order():
    assert envs.resolve_tasks("atari") == [f"atari-{name}" for name in MMBENCH_ORDER]
    _, facts = mmbench_fixture.load("atari")
    assert list(facts["tasks"]) == envs.resolve_tasks("atari")


def test_dims_and_lengths_equal_mmbench_tasks_json():
    table = np.load(SHARED_TABLE)
    action_dim = dict(zip(table["names"].tolist(), table["action_dim"].tolist(), strict=True))
    length = dict(zip(table["names"].tolist(), table["max_episode_steps"].tolist(), strict=True))
    _, facts = mmbench_fixture.load("atari")
    for task in envs.resolve_tasks("atari"):
        spec = envs.get_spec(task)
        assert (spec.action_dim, spec.episode_length) == (action_dim[task], length[task]), task
        assert spec.obs_dim == facts["tasks"][task]["obs_dim"] == 128, task
        assert spec.discount == 0.99 and not spec.has_success, task


def test_score_range_is_mmbench_per_game_table():
    _, facts = mmbench_fixture.load("atari")
    for task, fact in facts["tasks"].items():
        assert envs.get_spec(task).score_range == (fact["min_return"], fact["max_return"]), task
    boxing = envs.get_spec("atari-boxing")
    assert (
        boxing.score(0.0, 0.0) == 0.5 and boxing.score(150.0, 0.0) == 1.0 and boxing.score(-120.0, 0.0) == 0.0
    )


@pytest.mark.parametrize(("task", "seed"), mmbench_fixture.cases("atari"))
def test_rollout_matches_mmbench(task, seed):
    """RAM observations, rewards, scores and truncation of MMBench's AtariWrapper over 200 fixture actions."""
    mmbench_fixture.assert_matches_reference("atari", task, seed)


def test_game_over_does_not_end_the_episode():
    """MMBench forces terminated=False: a lost game keeps stepping to the time limit with zero reward."""
    env = envs.make_env("atari-pong", seed=0)
    env.reset(seed=0)
    truncated, steps, returns = False, 0, 0.0
    while not truncated:
        _, reward, terminated, truncated, info = env.step(
            np.array([-1.0, 0.0, -1.0])
        )  # stand still: the computer wins 21-0
        assert not terminated
        steps, returns = steps + 1, returns + reward
    assert steps == 1000 and returns == -21.0 and info["score"] == 0.0


def test_missing_ale_py_names_the_pip_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "ale_py", None)  # makes `import ale_py` fail
    with pytest.raises(envs.NotAvailableError, match=r"pip install ale-py==0\.12\.1"):
        envs.make_env("atari-pong", 0)
