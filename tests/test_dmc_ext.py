"""Tests of suites/dmc_ext.py: the 16 dmcontrol-ext tasks (rollouts identical to MMBench's own, sizes, episode
length, reward ranges, reward sanity from hand-set physics states, seeding) and the project's own MJCF bodies
(structure as described in mmbench.md)."""

import functools
import os
from pathlib import Path

import mujoco
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from suites import dmc_ext  # noqa: E402

# (obs dim, action dim) as MMBench's tasks produce them (the reference rollouts' observation keys)
SIZES = {
    "walker-walk-backward": (24, 6),
    "walker-run-backward": (24, 6),
    "cheetah-run-backward": (17, 6),
    "cheetah-run-front": (17, 6),
    "cheetah-run-back": (17, 6),
    "cheetah-jump": (17, 6),
    "hopper-hop-backward": (15, 4),
    "reacher-three-easy": (8, 3),
    "reacher-three-hard": (8, 3),
    "cup-spin": (8, 2),
    "pendulum-spin": (3, 1),
    "jumper-jump": (9, 2),
    "spinner-spin": (15, 5),
    "spinner-spin-backward": (15, 5),
    "spinner-jump": (15, 5),
    "giraffe-run": (19, 7),
}


REFERENCE_ROLLOUTS = Path(__file__).resolve().parent / "data" / "dmc_ext_reference_rollouts.npz"
REFERENCE_SEEDS = (0, 3)


def flat(observation) -> np.ndarray:
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in observation.values()])


@functools.cache
def reference_rollouts() -> dict[str, np.ndarray]:
    with np.load(REFERENCE_ROLLOUTS) as data:
        return {key: data[key] for key in data.files}


def test_reference_rollouts_cover_every_task():
    tasks = {key.split("|")[0] for key in reference_rollouts()}
    assert tasks == set(dmc_ext.TASK_NAMES)


@pytest.mark.parametrize("seed", REFERENCE_SEEDS)
@pytest.mark.parametrize("task", dmc_ext.TASK_NAMES)
def test_rollout_matches_mmbench(task, seed):
    """Ours against MMBench's own task code and MJCF (dm-control 1.0.28, mujoco 3.3.0), both built with
    random=seed and driven by the stored actions: a body or task that differs in any physical fact drifts
    within a few steps."""
    reference = reference_rollouts()
    actions = reference[f"{task}|{seed}|actions"]
    expected_obs = reference[f"{task}|{seed}|observations"]
    expected_rewards = reference[f"{task}|{seed}|rewards"]
    env = dmc_ext.load(task, seed)
    timestep = env.reset()
    keys = [f"{name}:{np.asarray(value).size}" for name, value in timestep.observation.items()]
    assert keys == reference[f"{task}|{seed}|obs_keys"].tolist()
    observations, rewards = [flat(timestep.observation)], []
    for action in actions:
        timestep = env.step(action)
        observations.append(flat(timestep.observation))
        rewards.append(timestep.reward)
    observations = np.array(observations)
    np.testing.assert_allclose(
        observations[0], expected_obs[0], rtol=0, atol=1e-6, err_msg="reset observation"
    )
    np.testing.assert_allclose(
        observations[1:51], expected_obs[1:51], rtol=0, atol=1e-4, err_msg="first 50 steps"
    )
    np.testing.assert_allclose(rewards, expected_rewards, rtol=0, atol=1e-4, err_msg="rewards over 300 steps")


def reward_at(task: str, qpos: dict | None = None, qvel: dict | None = None) -> float:
    """The task's reward in the model's reference pose (qpos0, at rest) changed by the named joint values."""
    env = dmc_ext.load(task, seed=0)
    env.reset()
    physics = env.physics
    with physics.reset_context():
        physics.data.qpos[:] = physics.model.qpos0
        physics.data.qvel[:] = 0.0
        for name, value in (qpos or {}).items():
            physics.named.data.qpos[name] = value
        for name, value in (qvel or {}).items():
            physics.named.data.qvel[name] = value
    reward = env.task.get_reward(physics)
    assert 0.0 <= reward <= 1.0
    return reward


def test_task_names_in_suite_order():
    assert dmc_ext.TASK_NAMES == tuple(SIZES)
    assert tuple(dmc_ext.TASKS) == dmc_ext.TASK_NAMES


def test_unknown_task_names_the_valid_ones():
    with pytest.raises(ValueError, match="walker-walk-backward.*giraffe-run"):
        dmc_ext.load("giraffe-walk", seed=0)


@pytest.mark.parametrize("task", dmc_ext.TASK_NAMES)
def test_full_episode_through_dm_control(task):
    env = dmc_ext.load(task, seed=3)
    obs_dim, action_dim = SIZES[task]
    timestep = env.reset()
    assert flat(timestep.observation).shape == (obs_dim,)
    spec = env.action_spec()
    assert spec.shape == (action_dim,) and np.all(spec.minimum < spec.maximum)
    rng = np.random.default_rng(0)
    steps, rewards = 0, []
    while not timestep.last():
        timestep = env.step(rng.uniform(spec.minimum, spec.maximum))
        steps += 1
        rewards.append(timestep.reward)
        assert np.isfinite(flat(timestep.observation)).all()
    assert steps == 1000  # 500 agent steps at action repeat 2
    assert 0.0 <= min(rewards) and max(rewards) <= 1.0


@pytest.mark.parametrize("task", dmc_ext.TASK_NAMES)
def test_full_episode_through_envs(task):
    envs = pytest.importorskip("envs")
    assert envs.TASKS[task].suite == "dmcontrol-ext"
    assert (envs.TASKS[task].obs_dim, envs.TASKS[task].action_dim) == SIZES[task]
    env = envs.make_env(task, seed=1)
    obs, info = env.reset()
    assert obs.shape == (SIZES[task][0],) and obs.dtype == np.float32
    rng = np.random.default_rng(1)
    for step in range(1, 501):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, SIZES[task][1]))
        assert not terminated and truncated == (step == 500)
        assert 0.0 <= reward <= 2.0 and obs.shape == (SIZES[task][0],)
    assert info["score"] == pytest.approx(info["episode_return"] / 1000)


@pytest.mark.parametrize("task", dmc_ext.TASK_NAMES)
def test_initial_state_varies_with_seed_and_is_reproducible(task):
    first = flat(dmc_ext.load(task, seed=11).reset().observation)
    again = flat(dmc_ext.load(task, seed=11).reset().observation)
    other = flat(dmc_ext.load(task, seed=12).reset().observation)
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, other)


@pytest.mark.parametrize(
    "task, speed",
    [
        ("walker-walk-backward", 1),
        ("walker-run-backward", 8),
        ("cheetah-run-backward", 8),
        ("hopper-hop-backward", 1),
    ],
)
def test_backward_tasks_reward_negative_forward_velocity(task, speed):
    backward = reward_at(task, qvel={"rootx": -speed})
    forward = reward_at(task, qvel={"rootx": speed})
    still = reward_at(task)
    # the reference pose stands upright, so moving back at the target speed earns the full reward
    assert backward == pytest.approx(1.0, abs=1e-6)
    assert forward == pytest.approx(still) and forward < 0.2


@pytest.mark.parametrize("task, direction", [("spinner-spin", 1.0), ("spinner-spin-backward", -1.0)])
def test_spinner_spin_rewards_rolling_in_the_asked_direction(task, direction):
    # rolling forward (+x) on the floor is positive rotation about y
    asked = reward_at(task, qvel={"rootx": 10 * direction, "rooty": 40 * direction})
    opposite = reward_at(task, qvel={"rootx": -10 * direction, "rooty": -40 * direction})
    slow = reward_at(task, qvel={"rootx": 2 * direction, "rooty": 5 * direction})
    assert asked > 0.9 and opposite == 0.0 and 0.0 < slow < 0.3


def test_pendulum_spin_rewards_fast_rotation_either_way():
    assert reward_at("pendulum-spin", qvel={"hinge": 10}) == 1.0
    assert reward_at("pendulum-spin", qvel={"hinge": -10}) == 1.0
    assert reward_at("pendulum-spin", qvel={"hinge": 6}) < 0.7
    assert reward_at("pendulum-spin") == 0.0


def test_cup_spin_rewards_a_fast_ball_away_from_the_cup():
    away = {"ball_x": 0.0, "ball_z": -0.6}
    assert reward_at("cup-spin", away, {"ball_x": 8.0}) == 1.0
    assert reward_at("cup-spin", away) < 0.35
    physics = dmc_ext.load("cup-spin", seed=0).physics
    target_x, _, target_z = physics.named.data.site_xpos["target"] - physics.named.model.body_pos["ball"]
    in_cup = {"ball_x": target_x, "ball_z": target_z}  # slide joints count from the ball body's position
    assert reward_at("cup-spin", in_cup, {"ball_x": 8.0}) == 0.0


def test_cup_spin_starts_mostly_inside_the_cup():
    env = dmc_ext.load("cup-spin", seed=0)
    inside = []
    for _ in range(40):
        env.reset()
        inside.append(env.physics.in_target())
    assert np.mean(inside) >= 0.75


@pytest.mark.parametrize("task", ["jumper-jump", "spinner-jump", "cheetah-jump"])
def test_jump_tasks_reward_torso_height(task):
    high = reward_at(task, qpos={"rootz": 0.8})
    low = reward_at(task, qpos={"rootz": -0.3})
    assert high == pytest.approx(1.0) and low < 0.2


def test_giraffe_run_rewards_speed_with_the_head_up():
    fast_up = reward_at("giraffe-run", qvel={"rootx": 10})
    fast_flipped = reward_at("giraffe-run", qpos={"rooty": np.pi}, qvel={"rootx": 10})
    still_up = reward_at("giraffe-run")
    backward_up = reward_at("giraffe-run", qvel={"rootx": -10})
    assert fast_up == pytest.approx(1.0)
    assert fast_flipped < 0.05
    assert still_up == pytest.approx(0.25) and backward_up == pytest.approx(0.25)


def test_cheetah_run_front_and_back_lift_the_other_foot():
    nose_down = {"rooty": 1.0, "rootz": 0.6}  # back foot up
    nose_up = {"rooty": -1.0, "rootz": 0.6}  # front foot up
    run = {"rootx": 6}
    assert reward_at("cheetah-run-front", nose_down, run) > reward_at("cheetah-run-front", nose_up, run) + 0.3
    assert reward_at("cheetah-run-back", nose_up, run) > reward_at("cheetah-run-back", nose_down, run) + 0.3
    assert reward_at("cheetah-run-front", nose_down, run) > reward_at("cheetah-run-front", nose_down) + 0.5


@pytest.mark.parametrize("task, radius", [("reacher-three-easy", 0.05), ("reacher-three-hard", 0.015)])
def test_reacher_three_target_sizes_and_reward(task, radius):
    env = dmc_ext.load(task, seed=0)
    env.reset()
    physics = env.physics
    assert physics.named.model.geom_size["target", 0] == radius
    finger = physics.named.data.geom_xpos["finger", :2].copy()
    for offset, expected in ((0.0, 1.0), (0.04, 1.0 if radius == 0.05 else 0.0), (0.1, 0.0)):
        physics.named.model.geom_pos["target", :2] = finger + [offset, 0.0]
        physics.forward()
        assert env.task.get_reward(physics) == expected


def test_reacher_three_target_is_reachable():
    env = dmc_ext.load("reacher-three-easy", seed=5)
    for _ in range(20):
        env.reset()
        assert np.linalg.norm(env.physics.named.model.geom_pos["target", :2]) <= 0.2 < 0.27


def test_floor_lengths_as_in_mmbench():
    """MMBench's walker and cheetah copies (used by all their tasks) have a floor twice as long as
    dm_control's; the new legged bodies have a 200 m floor; the hopper keeps the stock one."""

    def floor_half_length(task):
        physics = dmc_ext.load(task, seed=0).physics
        planes = physics.model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE
        return float(physics.model.geom_size[planes][0, 0])

    assert floor_half_length("walker-walk-backward") == floor_half_length("walker-run-backward") == 500
    for task in ("cheetah-run-backward", "cheetah-run-front", "cheetah-run-back", "cheetah-jump"):
        assert floor_half_length(task) == 200
    for task in ("jumper-jump", "spinner-spin", "giraffe-run"):
        assert floor_half_length(task) == 200
    assert floor_half_length("hopper-hop-backward") == 50


@pytest.mark.parametrize(
    "task, mass, friction, gears, leg_range",
    [
        ("jumper-jump", 2.0, 0.15, [100] * 2, 35),
        ("spinner-spin", 2.0, 0.15, [100] * 5, 35),
        ("giraffe-run", 16.0, 0.45, [120, 90, 60, 90, 60, 30, 30], None),
    ],
)
def test_new_bodies_match_the_described_structure(task, mass, friction, gears, leg_range):
    model = dmc_ext.load(task, seed=0).physics.model
    assert model.body_mass.sum() == pytest.approx(mass)
    assert model.opt.timestep == 0.01
    body_geoms = model.geom_bodyid > 0
    assert np.allclose(model.geom_friction[body_geoms & (model.geom_conaffinity > 0), 0], friction)
    np.testing.assert_allclose(model.actuator_gear[:, 0], gears)
    np.testing.assert_allclose(model.actuator_ctrlrange, [[-1, 1]] * len(gears))
    assert list(model.jnt_limited[:3]) == [0, 0, 0]  # planar root: slide x, slide z, hinge y
    # as in MMBench every body geom (eyes included) collides; only MuJoCo's parent-child filter applies
    assert model.geom_contype[body_geoms].all() and model.geom_conaffinity[body_geoms].all()
    assert model.nexclude == 0 and model.npair == 0
    if leg_range is not None:
        np.testing.assert_allclose(np.degrees(model.jnt_range[3:]), [[-leg_range, leg_range]] * len(gears))
        np.testing.assert_allclose(model.jnt_stiffness[3:], 220)
    else:
        neck = model.joint("neck")
        np.testing.assert_allclose(np.degrees(neck.range), [-5, 20])


def test_reacher_three_structure():
    model = dmc_ext.load("reacher-three-easy", seed=0).physics.model
    assert list(model.jnt_limited) == [0, 1, 1]
    np.testing.assert_allclose(np.degrees(model.jnt_range[1:]), [[-80, 80]] * 2)
    np.testing.assert_allclose(model.actuator_gear[:, 0], 0.05)
    assert model.opt.timestep == 0.02
    assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    # joints .09 apart; MMBench's hand capsule is .1 long (half-length .05), reaching past the fingertip
    np.testing.assert_allclose(model.body_pos[model.body("finger").id], [0.09, 0, 0])
    assert model.geom_size[model.geom("hand").id, 1] == pytest.approx(0.05)
