"""Tests of suites/robodesk.py: every recorded (task, seed) of MMBench's own RoboDesk code replays
identically through `envs.make_env` (tests/mmbench_fixture.py), sizes and episode lengths equal MMBench's
tasks.json, the per-env RNG gives distinct reproducible resets without touching numpy's global RNG, and a
missing robodesk is one clear error.

The rollout comparison runs in a subprocess with OpenBLAS's Haswell kernels (`OPENBLAS_CORETYPE=Haswell`),
the ones the fixture machine used. robodesk's inverse kinematics (dm_control `qpos_from_site_pose`) solves a
rank-3 6x6 system with `np.linalg.lstsq` at every control step; its result moves with the round-off of the
BLAS kernel, and the arm amplifies that within one agent step (an action change of 1e-12 moves the next
observation by ~1e-3). On an AVX-512 machine OpenBLAS picks its SkylakeX kernels, and MMBench's own code
then leaves the fixture at the first step (max |obs diff| 0.04) exactly as ours does."""

import os
import platform
import sys
from pathlib import Path

import numpy as np
import pytest

import envs
import mmbench_fixture

ROOT = Path(__file__).resolve().parents[1]
SHARED_TABLE = ROOT / "assets" / "mmbench_clip_text_embeddings.npz"
CASES = mmbench_fixture.cases("robodesk")
MMBENCH_ORDER = ["rd-push-red", "rd-push-green", "rd-push-blue", "rd-open-slide", "rd-open-drawer",
                 "rd-flat-block-in-bin"]  # fmt: skip


def test_suite_is_mmbench_task_set_in_order():
    assert envs.resolve_tasks("robodesk") == MMBENCH_ORDER
    _, facts = mmbench_fixture.load("robodesk")
    assert list(facts["tasks"]) == MMBENCH_ORDER


def test_dims_and_lengths_equal_mmbench_tasks_json():
    table = np.load(SHARED_TABLE)
    action_dim = dict(zip(table["names"].tolist(), table["action_dim"].tolist(), strict=True))
    length = dict(zip(table["names"].tolist(), table["max_episode_steps"].tolist(), strict=True))
    _, facts = mmbench_fixture.load("robodesk")
    for task in MMBENCH_ORDER:
        spec = envs.get_spec(task)
        assert (spec.action_dim, spec.episode_length) == (action_dim[task], length[task]), task
        assert spec.obs_dim == facts["tasks"][task]["obs_dim"] == 73, task
        assert spec.has_success and spec.score_range is None and spec.discount == 0.95, task


@pytest.fixture(scope="module")
def replays_on_fixture_kernel(tmp_path_factory) -> dict[tuple[str, int], dict[str, np.ndarray]]:
    if platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip("the fixture's BLAS kernel (OpenBLAS Haswell) exists only on x86-64")
    chosen = os.environ.get("OPENBLAS_CORETYPE", "Haswell")
    if (
        chosen != "Haswell"
    ):  # a machine that pins a kernel for OpenBLAS's own sake: respect it, do not override
        pytest.skip(
            f"this machine pins OPENBLAS_CORETYPE={chosen}; the fixture needs OpenBLAS's Haswell kernels"
        )
    path = tmp_path_factory.mktemp("robodesk") / "replays.npz"
    # OPENBLAS_CORETYPE is read by OpenBLAS when numpy loads it
    return mmbench_fixture.replay_in_subprocess("robodesk", CASES, {"OPENBLAS_CORETYPE": "Haswell"}, path)


@pytest.mark.parametrize(("task", "seed"), CASES)
def test_rollout_matches_mmbench(task, seed, replays_on_fixture_kernel, monkeypatch):
    """Observations, dense rewards, success flags, scores and truncation of MMBench's RoboDeskWrapper over one
    100-step episode, with robodesk's reset noise drawn as after np.random.seed(seed)."""
    monkeypatch.setattr(mmbench_fixture, "replay", lambda *_: replays_on_fixture_kernel[(task, seed)])
    mmbench_fixture.assert_matches_reference("robodesk", task, seed)


def test_resets_draw_from_the_env_and_leave_the_global_rng_alone():
    np.random.seed(123)
    before = np.random.get_state()
    env_a, env_b = envs.make_env("rd-push-red", seed=5), envs.make_env("rd-push-red", seed=6)
    first_a, first_b = env_a.reset()[0], env_b.reset()[0]
    env_a.step(np.ones(5))
    second_a = env_a.reset()[0]
    restarted, continued = env_b.reset(seed=5)[0], env_b.reset()[0]
    after = np.random.get_state()
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2:] == after[2:]
    assert not np.allclose(first_a, first_b)  # another seed, another start
    assert not np.allclose(first_a, second_a)  # the next episode starts elsewhere
    np.testing.assert_array_equal(
        restarted, first_a
    )  # reset(seed=s) starts the stream of construction seed s
    np.testing.assert_array_equal(continued, second_a)  # unseeded resets continue the env's own stream


def test_gym_alias_is_undone_after_import():
    import gymnasium

    from suites import robodesk

    assert robodesk._import_robodesk().robodesk.gym is gymnasium  # robodesk's Env base class is gymnasium's
    assert sys.modules.get("gym") is not gymnasium


def test_missing_robodesk_names_the_pip_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "robodesk", None)  # makes `import robodesk` fail
    with pytest.raises(envs.NotAvailableError, match=r"pip install robodesk==1\.0\.0"):
        envs.make_env("rd-push-red", 0)
