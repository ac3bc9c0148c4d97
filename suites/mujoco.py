"""Gymnasium MuJoCo (v4) tasks under MMBench's rules (nicklashansen/newt `tdmpc2/envs/mujoco.py`): early
termination off, per-task action repeat and episode length, health-aware rewards for hopper and walker, zero
reward from the sub-step on which the inverted pendulum first falls, clipped-return scores.
"""

from __future__ import annotations

import warnings

import numpy as np

from suites import TaskSpec, heuristic_discount, require

SUITE = "mujoco"
# made with terminate_when_unhealthy=False: an unhealthy body keeps stepping (MMBench)
NO_EARLY_TERMINATION = ("mujoco-ant", "mujoco-hopper", "mujoco-walker")

BODIES = {
    "ant": "A four-legged ant robot moving in three dimensions with eight controllable joints.",
    "gym-cheetah": "A planar half-cheetah robot from gymnasium with six controllable joints.",
    "gym-hopper": "A planar one-legged hopper robot from gymnasium with three controllable joints.",
    "gym-pendulum": "A cart on a rail with an inverted pole on top, controlled by one horizontal force.",
    "gym-reacher": "A planar two-link arm from gymnasium with two controllable joints.",
    "gym-walker": "A planar two-legged walker robot from gymnasium with six controllable joints.",
}

# (name, gymnasium id, body, goal, obs_dim, action_dim, episode_length, action_repeat, discount, score range)
TASKS = [
    ("mujoco-ant", "Ant-v4", "ant", "Walk forward as fast as possible.", 27, 8, 500, 2, 0.99, (0, 5000)),
    (
        "mujoco-halfcheetah",
        "HalfCheetah-v4",
        "gym-cheetah",
        "Run forward as fast as possible.",
        17,
        6,
        1000,
        1,
        0.99,
        (0, 15000),
    ),
    (
        "mujoco-hopper",
        "Hopper-v4",
        "gym-hopper",
        "Hop forward as fast as possible without falling.",
        11,
        3,
        500,
        2,
        0.99,
        (0, 5000),
    ),
    (
        "mujoco-inverted-pendulum",
        "InvertedPendulum-v4",
        "gym-pendulum",
        "Keep the pole upright for as long as possible.",
        4,
        1,
        500,
        2,
        0.99,
        (0, 1000),
    ),
    (
        "mujoco-reacher",
        "Reacher-v4",
        "gym-reacher",
        "Move the fingertip to a random target and hold it there.",
        11,
        2,
        50,
        1,
        None,
        (-50, 0),
    ),
    (
        "mujoco-walker",
        "Walker2d-v4",
        "gym-walker",
        "Walk forward as fast as possible without falling.",
        17,
        6,
        500,
        2,
        0.99,
        (0, 5000),
    ),
]


def specs() -> list[TaskSpec]:
    return [
        TaskSpec(
            name,
            SUITE,
            BODIES[body],
            goal,
            obs_dim,
            action_dim,
            length,
            repeat,
            heuristic_discount(length) if discount is None else discount,
            (float(score[0]), float(score[1])),
            gym_id,
        )  # fmt: skip
        for name, gym_id, body, goal, obs_dim, action_dim, length, repeat, discount, score in TASKS
    ]


class Backend:
    """One gymnasium MuJoCo v4 task; an agent step is `action_repeat` env steps with rewards summed."""

    def __init__(self, spec: TaskSpec, seed: int):
        require("mujoco", "gymnasium[mujoco]==1.4.0 mujoco==3.3.0")
        import gymnasium as gym

        kwargs = {"terminate_when_unhealthy": False} if spec.name in NO_EARLY_TERMINATION else {}
        # .unwrapped: the agent-step time limit is ours, and the pendulum must keep stepping after it falls
        with warnings.catch_warnings():  # MMBench uses the v4 tasks on purpose; silence the upgrade notice
            warnings.simplefilter("ignore")
            self.env = gym.make(spec.native_id, **kwargs).unwrapped
        self.high = self.env.action_space.high.astype(np.float64)  # MMBench: action * high (symmetric bounds)
        self.name, self.repeat, self.seed, self.fallen = spec.name, spec.action_repeat, seed, False
        self.frames = None  # made on the first render() only: state runs never open a GL context

    def reset(self, seed: int | None) -> np.ndarray:
        obs, _ = self.env.reset(seed=self.seed if seed is None else seed)
        self.seed, self.fallen = None, False  # only the first reset is seeded by the construction seed
        return obs.astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, float]:
        reward = 0.0
        for _ in range(self.repeat):
            obs, r, terminated, _, _ = self.env.step(action * self.high)
            if self.name in ("mujoco-hopper", "mujoco-walker"):
                r = max(0.0, r) if self.env.is_healthy else -1.0
            elif self.name == "mujoco-inverted-pendulum":
                # MMBench pays nothing from the sub-step on which the pole falls, and the episode runs on
                self.fallen = self.fallen or bool(terminated)
                r = 0.0 if self.fallen else r
            reward += r
        return obs.astype(np.float32), reward, 0.0

    def render(self, size: int = 224) -> np.ndarray:
        """A (size, size, 3) uint8 frame from MMBench's camera (nicklashansen/newt `tdmpc2/envs/mujoco.py`:
        `gym.make(..., render_mode="rgb_array")`, gymnasium 0.29.1): the model's "track" camera where it has one
        (ant, half-cheetah, hopper, walker), else the free camera of the task's `default_camera_config`
        (inverted pendulum, reacher). MMBench renders 480 x 480 and resizes to 224; this renders at `size`."""
        if self.frames is None:
            from suites import GymMujocoFrames, mujoco_track_camera

            self.frames = GymMujocoFrames(self.env, camera=mujoco_track_camera(self.env.model))
        return self.frames(size)

    def close(self) -> None:
        if self.frames is not None:
            self.frames.close()
