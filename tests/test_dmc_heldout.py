"""Tests of suites/dmc_heldout.py: MMBench's 12 held-out DMControl tasks reproduce the reference rollouts of
MMBench's own task definitions (tests/data/dmc_heldout_reference_rollouts.npz: seeds 0 and 3, 300 control steps
of uniform random actions), have the right sizes and episode length, and their bodies and pose rewards are what
the module docstring says."""

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from suites import dmc_heldout  # noqa: E402

REFERENCE = Path(__file__).parent / "data" / "dmc_heldout_reference_rollouts.npz"

# (obs dim, action dim) of MMBench's definitions (the reference rollouts; action dims also in tasks.json)
SIZES = {
    "cartpole-balance-two-poles-sparse": (8, 1),
    "cartpole-balance-long-sparse": (5, 1),
    "walker-stand-incline": (24, 6),
    "walker-walk-incline": (24, 6),
    "walker-run-incline": (24, 6),
    "walker-arabesque": (24, 6),
    "walker-lie-down": (24, 6),
    "walker-legs-up": (24, 6),
    "walker-headstand": (24, 6),
    "spinner-spin-four": (13, 4),
    "spinner-spin-backward-four": (13, 4),
    "spinner-jump-four": (13, 4),
}


@pytest.fixture(scope="module")
def reference():
    with np.load(REFERENCE) as data:
        return {key: data[key] for key in data.files}


def flat(observation) -> np.ndarray:
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in observation.values()])


def test_task_names_in_mmbench_order():
    assert dmc_heldout.TASK_NAMES == tuple(SIZES)
    assert tuple(dmc_heldout.TASKS) == dmc_heldout.TASK_NAMES


def test_unknown_task_names_the_valid_ones():
    with pytest.raises(ValueError, match="cartpole-balance-two-poles-sparse.*spinner-jump-four"):
        dmc_heldout.load("walker-walk-decline", seed=0)


@pytest.mark.parametrize("seed", [0, 3])
@pytest.mark.parametrize("task", dmc_heldout.TASK_NAMES)
def test_reproduces_mmbench_reference_rollout(reference, task, seed):
    key = f"{task}|{seed}|"
    actions = reference[key + "actions"]
    np.testing.assert_array_equal(actions, np.random.default_rng(seed).uniform(-1, 1, actions.shape))
    env = dmc_heldout.load(task, seed=seed)
    assert env.control_timestep() == pytest.approx(float(reference[key + "control_timestep"]), abs=1e-12)
    timestep = env.reset()
    sizes = [f"{name}:{np.size(value)}" for name, value in timestep.observation.items()]
    assert sizes == reference[key + "obs_keys"].tolist()
    observations, rewards = [flat(timestep.observation)], []
    for action in actions:
        timestep = env.step(action)
        observations.append(flat(timestep.observation))
        rewards.append(timestep.reward)
    observations = np.array(observations)
    expected = reference[key + "observations"]
    np.testing.assert_allclose(observations[0], expected[0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(observations[:51], expected[:51], rtol=0, atol=1e-4)
    np.testing.assert_allclose(rewards, reference[key + "rewards"], rtol=0, atol=1e-4)


@pytest.mark.parametrize("task", dmc_heldout.TASK_NAMES)
def test_observation_and_action_sizes(task):
    env = dmc_heldout.load(task, seed=1)
    obs_dim, action_dim = SIZES[task]
    assert flat(env.reset().observation).shape == (obs_dim,)
    spec = env.action_spec()
    assert spec.shape == (action_dim,)
    np.testing.assert_array_equal(spec.minimum, -1.0)
    np.testing.assert_array_equal(spec.maximum, 1.0)


# one task per body: the episode is 1000 control steps (500 agent steps at MMBench's action repeat of 2)
@pytest.mark.parametrize(
    "task",
    ["cartpole-balance-two-poles-sparse", "walker-stand-incline", "walker-headstand", "spinner-jump-four"],
)
def test_full_episode_is_1000_control_steps_with_rewards_in_0_1(task):
    env = dmc_heldout.load(task, seed=2)
    timestep = env.reset()
    rng = np.random.default_rng(2)
    steps, rewards = 0, []
    while not timestep.last():
        timestep = env.step(rng.uniform(-1, 1, SIZES[task][1]))
        steps += 1
        rewards.append(timestep.reward)
    assert steps == 1000
    assert 0.0 <= min(rewards) and max(rewards) <= 1.0


def test_incline_tilts_the_long_floor_by_8_degrees_uphill_through_the_origin():
    physics = dmc_heldout.load("walker-walk-incline", seed=0).physics
    normal = physics.named.data.geom_xmat["floor"].reshape(3, 3)[:, 2]
    assert np.degrees(np.arccos(normal[2])) == pytest.approx(7.953, abs=1e-3)
    assert normal[0] < 0 and normal[1] == 0  # the floor rises along +x
    np.testing.assert_array_equal(physics.named.data.geom_xpos["floor"], 0.0)
    assert physics.named.model.geom_size["floor", 0] == 500
    flat_floor = dmc_heldout.load("walker-arabesque", seed=0).physics
    assert flat_floor.named.model.geom_size["floor", 0] == 500
    np.testing.assert_array_equal(flat_floor.named.data.geom_xmat["floor"], np.eye(3).ravel())


def test_cartpole_bodies():
    two = dmc_heldout.load("cartpole-balance-two-poles-sparse", seed=0).physics.model
    assert [two.body(i).name for i in range(two.nbody)] == ["world", "cart", "pole_1", "pole_2"]
    long = dmc_heldout.load("cartpole-balance-long-sparse", seed=0).physics.model
    assert long.nbody == 3
    assert long.body("pole_1").mass[0] == pytest.approx(0.2)
    assert long.geom("pole_1").size[1] == pytest.approx(0.75)  # capsule half-length: a 1.5 m pole


def test_four_arm_spinner_body():
    model = dmc_heldout.load("spinner-spin-four", seed=0).physics.model
    assert model.body_mass.sum() == pytest.approx(2.0)
    assert model.opt.timestep == 0.01
    np.testing.assert_allclose(model.actuator_gear[:, 0], [100] * 4)
    arms = [model.body(f"arm{i}") for i in range(4)]
    # the arm direction (body z-axis) in the torso frame: the arms sit at 0, 72, 144 and 216 degrees about y
    angles = [np.degrees(2 * np.arctan2(arm.quat[2], arm.quat[0])) for arm in arms]
    np.testing.assert_allclose(angles, [0, 72, 144, 216], atol=1e-9)
    np.testing.assert_allclose(np.degrees(model.jnt_range[3:]), [[-35, 35]] * 4)
    np.testing.assert_allclose(model.jnt_stiffness[3:], 220)
    body_geoms = model.geom_bodyid > 0
    assert model.geom_contype[body_geoms].all() and model.geom_conaffinity[body_geoms].all()


def reward_at(task: str, qpos: dict) -> float:
    """The task's reward in the walker's reference pose (upright, legs straight, at rest) moved by `qpos`."""
    env = dmc_heldout.load(task, seed=0)
    env.reset()
    physics = env.physics
    with physics.reset_context():
        physics.data.qpos[:] = physics.model.qpos0
        physics.data.qvel[:] = 0.0
        for name, value in qpos.items():
            physics.named.data.qpos[name] = value
    reward = env.task.get_reward(physics)
    assert 0.0 <= reward <= 1.0
    return reward


UPRIGHT = {}
UPSIDE_DOWN = {"rooty": np.pi}  # turned about the torso's centre: feet 2.5 m up, thighs at 1.6 m
LYING = {"rooty": np.pi / 2, "rootz": -1.3 + 0.07}  # torso flat, its capsule (radius 0.07) on the floor


def test_headstand_rewards_the_legs_up_in_the_air():
    assert reward_at("walker-headstand", UPSIDE_DOWN) == pytest.approx(1.0)
    assert reward_at("walker-headstand", UPRIGHT) < 0.5


def test_lie_down_rewards_torso_and_thighs_on_the_floor():
    # torso and thighs down (3 + 1), torso horizontal: half the upside-down term
    assert reward_at("walker-lie-down", LYING) == pytest.approx((3 + 1 + 0.5) / 5)
    assert reward_at("walker-lie-down", UPRIGHT) < 0.01


def test_legs_up_wants_the_feet_up_while_lying():
    lying_flat = reward_at("walker-legs-up", LYING)
    assert lying_flat == pytest.approx((3 + 1 + 0.5) / 7, abs=0.01)  # feet on the floor earn almost nothing
    assert reward_at("walker-legs-up", UPRIGHT) < 0.01


def test_arabesque_rewards_standing_on_the_left_foot_with_the_right_foot_high():
    right_leg_up = {"right_hip": np.radians(100), "right_knee": 0.0}
    assert reward_at("walker-arabesque", right_leg_up) > reward_at("walker-arabesque", UPRIGHT) + 0.05
