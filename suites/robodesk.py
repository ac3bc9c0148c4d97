"""RoboDesk tasks as MMBench runs them (nicklashansen/newt `tdmpc2/envs/robodesk.py`), on robodesk 1.0.0.

- Body: a Franka Panda arm at a desk with a sliding door, a drawer, three buttons, a bin and three objects.
  Action (5-d, [-1, 1]): end-effector displacement (x, y, z; 1 cm per unit and control step, through
  robodesk's inverse kinematics), a wrist rotation step and the gripper opening (absolute), passed on as
  float32 like MMBench's trainer does.
- Construction: `RoboDesk(task, reward="dense", action_repeat=10, episode_length=1001, image_size=1)`; an
  agent step is 10 robodesk control steps (of 10 physics steps each) whose dense rewards, each in [0, 1], are
  summed (so an agent step pays up to 10). Episodes last 100 agent steps.
- Reset: robodesk's reset, then one all-zero action step (10 of the 1001 base steps), whose observation is
  the first one (as MMBench does).
- Observation (73-d float32): the non-image entries in the key order of gymnasium's sorted Dict space, the
  order MMBench flattens them in: end_effector 3, qpos_objects 26, qpos_robot 9, qvel_objects 26,
  qvel_robot 9. robodesk 1.0.0 fills `qpos_objects` with the object *velocities* (so they appear twice and
  object positions are not observed); MMBench keeps that, and so do we. No image is rendered (no GL needed).
- Success: the task's own success test after the step; score = that flag (MMBench's "score = success"), so an
  episode's score is its success flag at the final step. Discount 0.95 (MMBench's heuristic for 100 steps).

Randomness: robodesk draws the arm's start pose and the object offsets from numpy's *global* RNG at every
reset (and nowhere else). MMBench lets it: a process seeds `np.random` once and every env advances it. We keep
one `np.random.RandomState` per env instead, seeded with the env's seed (and again on `reset(seed=s)`), and
make it the global state for the duration of robodesk's reset only. `np.random.seed(s)` and `RandomState(s)`
are the same stream, so a reset with seed s draws exactly MMBench's numbers after `np.random.seed(s)` (the
fixture protocol); the envs of a vector env draw distinct, reproducible numbers; unseeded resets continue the
env's own stream; and the caller's global RNG is left as it was.

Bit-level reproducibility: robodesk's inverse kinematics (dm_control `qpos_from_site_pose`) solves a
rank-deficient system with `np.linalg.lstsq` at every control step, and rollouts amplify its round-off, so
they depend on the BLAS kernel: the reference rollouts are reproduced with OpenBLAS's Haswell kernels
(`OPENBLAS_CORETYPE=Haswell`), and MMBench's own code, like ours, drifts from them on AVX-512 kernels.

MMBench's robodesk table has 12 tasks; its task list uses 6. The other six (stack, upright-block-off-table,
lift-upright-block, lift-ball, ball-off-table, ball-in-bin) are in no MMBench task list and are not
registered.
"""

from __future__ import annotations

import sys

import numpy as np

from suites import TaskSpec, global_rng_from, heuristic_discount, require

SUITE = "robodesk"
EPISODE_LENGTH, ACTION_REPEAT, OBS_DIM, ACTION_DIM = 100, 10, 73, 5
# robodesk's own episode end, in base steps: the reset step (10) plus 100 agent steps reach it exactly
BASE_STEPS = ACTION_REPEAT * EPISODE_LENGTH + 1
OBS_KEYS = ("end_effector", "qpos_objects", "qpos_robot", "qvel_objects", "qvel_robot")

BODIES = {
    "franka-desk": (
        "A Franka Panda arm with a two-finger gripper at a desk with a sliding door, a drawer, three buttons "
        "and a bin, controlled by end-effector displacement, wrist rotation and grip."
    ),
}

# MMBench TASK_SET order: (name without "rd-", robodesk task, goal)
TASKS = [
    ("push-red", "push_red", "Press the red button on the desk."),
    ("push-green", "push_green", "Press the green button on the desk."),
    ("push-blue", "push_blue", "Press the blue button on the desk."),
    ("open-slide", "open_slide", "Slide the cabinet door across to open it."),
    ("open-drawer", "open_drawer", "Pull the desk drawer open."),
    ("flat-block-in-bin", "flat_block_in_bin", "Move the flat block off the desk into the bin."),
]


def specs() -> list[TaskSpec]:
    return [
        TaskSpec(
            name=f"rd-{name}",
            suite=SUITE,
            body=BODIES["franka-desk"],
            goal=goal,
            obs_dim=OBS_DIM,
            action_dim=ACTION_DIM,
            episode_length=EPISODE_LENGTH,
            action_repeat=ACTION_REPEAT,
            discount=heuristic_discount(EPISODE_LENGTH),
            score_range=None,  # score = success flag of the step
            native_id=native,
            has_success=True,
        )
        for name, native, goal in TASKS
    ]


def _import_robodesk():
    """robodesk 1.0.0 does `import gym` only for its `gym.Env` base class and spaces. The old gym package is
    unmaintained (it warns that it does not support NumPy 2), gymnasium offers the same `Env` and `spaces`
    API, and the reference rollouts were recorded with the same alias. It is in place only while robodesk
    is imported, so nothing else gets gymnasium when it asks for gym."""
    import gymnasium

    previous = sys.modules.get("gym")
    sys.modules["gym"] = gymnasium
    try:
        return require("robodesk", "robodesk==1.0.0")
    finally:
        if previous is None:
            sys.modules.pop("gym", None)
        else:
            sys.modules["gym"] = previous


class Backend:
    """One RoboDesk task; robodesk's global-RNG draws come from this env's own RandomState."""

    def __init__(self, spec: TaskSpec, seed: int):
        robodesk = _import_robodesk()
        self.env = robodesk.RoboDesk(
            task=spec.native_id,
            reward="dense",
            action_repeat=spec.action_repeat,
            episode_length=BASE_STEPS,
            image_size=1,
        )
        self.env.render = lambda *args, **kwargs: None  # every observation would otherwise render an image
        self.success_of = self.env.reward_functions[spec.native_id]
        self.rng = np.random.RandomState(seed)
        self.frames = None  # made on the first render() only

    def _observation(self, obs: dict) -> np.ndarray:
        return np.concatenate([np.ravel(obs[key]) for key in OBS_KEYS], dtype=np.float32)

    def _reset_and_settle(self) -> dict:
        self.env.reset()
        obs, *_ = self.env.step(np.zeros(ACTION_DIM, dtype=np.float32))
        return obs

    def reset(self, seed: int | None) -> np.ndarray:
        if seed is not None:
            self.rng = np.random.RandomState(seed)
        with global_rng_from(self.rng):
            return self._observation(self._reset_and_settle())

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, float]:
        # float32 as MMBench's trainer hands it over: robodesk scales it before adding float64 positions
        obs, reward, _, _ = self.env.step(action.astype(np.float32))
        success = float(np.ravel(self.success_of("success"))[0])  # a bool, an int or a 1-element array
        return self._observation(obs), float(reward), success

    def render(self, size: int = 224) -> np.ndarray:
        """A (size, size, 3) uint8 frame from MMBench's camera (nicklashansen/newt `tdmpc2/envs/robodesk.py`, its
        replacement of robodesk's render): a free camera looking at (0, 0.535, 1.1) from distance 1.4, azimuth
        90, elevation -60, rendered at `size` without robodesk's crop."""
        if self.frames is None:
            from suites import CameraFrames, free_camera

            physics = self.env.physics
            camera = free_camera((0.0, 0.535, 1.1), distance=1.4, azimuth=90.0, elevation=-60.0)
            self.frames = CameraFrames(physics.model.ptr, physics.data.ptr, camera)
        return self.frames(size)

    def close(self) -> None:
        if self.frames is not None:
            self.frames.close()
