"""The DeepMind Control Suite family of MMBench: `dmcontrol` (21 stock tasks), `dmcontrol-ext` (16 custom tasks,
physics in `dmc_ext.py`) and `dmcontrol-heldout` (12 held-out transfer tasks, physics in `dmc_heldout.py`).

Protocol (nicklashansen/newt `tdmpc2/envs/dmcontrol.py`): the task is loaded with `task_kwargs.random = seed`,
actions in [-1, 1] are rescaled to the actuator range, every agent step applies the action for 2 control steps and
sums their rewards, an episode is 1000 control steps (500 agent steps), nothing terminates, and the score is
return / 1000. There is no success notion.
"""

from __future__ import annotations

import importlib

import numpy as np

from suites import TaskSpec, heuristic_discount, require

SUITE = "dmcontrol"
EPISODE_LENGTH, ACTION_REPEAT = 500, 2

BODIES = {
    "walker": "A planar two-legged walker robot with six controllable joints at the hips, knees and ankles.",
    "cheetah": "A planar running cheetah robot with a torso, a back and a front leg, and six controllable joints.",
    "reacher": "A planar robotic arm with two links and two controllable joints.",
    "reacher3": "A planar robotic arm with three links and three controllable joints.",
    "acrobot": "An underactuated double pendulum whose only controllable joint is the elbow.",
    "pendulum": "A single pendulum on a hinge with one controllable joint and limited torque.",
    "cartpole": "A cart on a rail carrying a free hinged pole, controlled by one horizontal force on the cart.",
    "cup": "A cup moved in the vertical plane by two controllable forces, with a ball tied to it by a string.",
    "finger": "A planar finger with two controllable joints next to a free-spinning hinged body.",
    "fish": "A fish swimming in fluid, with five controllable tail and fin joints.",
    "hopper": "A planar one-legged hopping robot with four controllable joints.",
    "quadruped": "A four-legged robot walking in three dimensions with twelve controllable joints.",
    "jumper": "A ball-shaped body with two springy legs and two controllable leg joints.",
    "spinner": "A ball-shaped body with five springy limbs spread around it and five controllable joints.",
    "giraffe": "A planar two-legged giraffe robot with a long neck, a head and seven controllable joints.",
    "cartpole2": "A cart on a rail carrying two free hinged poles stacked end to end, pushed by one horizontal force.",
    "cartpole-long": "A cart on a rail carrying one long free hinged pole, controlled by one horizontal force.",
    "walker-incline": "A planar two-legged walker robot with six controllable joints, on an inclined floor.",
    "spinner4": "A ball-shaped body with four springy limbs spread around it and four controllable joints.",
}

# (name, body, goal, obs_dim, action_dim)
DMC_TASKS = [
    ("walker-stand", "walker", "Stand up and stay upright with the torso held high.", 24, 6),
    ("walker-walk", "walker", "Walk forward at a moderate speed while staying upright.", 24, 6),
    ("walker-run", "walker", "Run forward as fast as possible while staying upright.", 24, 6),
    ("cheetah-run", "cheetah", "Run forward as fast as possible.", 17, 6),
    ("reacher-easy", "reacher", "Move the fingertip onto a large target.", 6, 2),
    ("reacher-hard", "reacher", "Move the fingertip onto a small target.", 6, 2),
    ("acrobot-swingup", "acrobot", "Swing the tip up and balance it above the base.", 6, 1),
    ("pendulum-swingup", "pendulum", "Swing the pendulum up and balance it upright.", 3, 1),
    (
        "cartpole-balance",
        "cartpole",
        "Keep the pole balanced upright from a near-upright start; a smooth reward for staying centred.",
        5,
        1,
    ),
    (
        "cartpole-balance-sparse",
        "cartpole",
        "Keep the pole balanced upright from a near-upright start; reward only inside a narrow upright band.",
        5,
        1,
    ),
    (
        "cartpole-swingup",
        "cartpole",
        "Swing the pole up from hanging down and balance it; a smooth reward shaped by angle and position.",
        5,
        1,
    ),
    (
        "cartpole-swingup-sparse",
        "cartpole",
        "Swing the pole up from hanging down and balance it; reward only when upright and centred.",
        5,
        1,
    ),
    ("cup-catch", "cup", "Swing the ball up and catch it in the cup.", 8, 2),
    ("finger-spin", "finger", "Flick the free body so that it keeps spinning fast.", 9, 2),
    ("finger-turn-easy", "finger", "Turn the free body until its tip points at a large target.", 12, 2),
    ("finger-turn-hard", "finger", "Turn the free body until its tip points at a small target.", 12, 2),
    ("fish-swim", "fish", "Swim to the target and stay close to it.", 24, 5),
    ("hopper-stand", "hopper", "Stand up on the leg and stay upright with the torso held high.", 15, 4),
    ("hopper-hop", "hopper", "Hop forward as fast as possible while staying upright.", 15, 4),
    ("quadruped-walk", "quadruped", "Walk forward at a moderate speed.", 78, 12),
    ("quadruped-run", "quadruped", "Run forward as fast as possible.", 78, 12),
]

DMC_EXT_TASKS = [
    ("walker-walk-backward", "walker", "Walk backwards at a moderate speed while staying upright.", 24, 6),
    ("walker-run-backward", "walker", "Run backwards as fast as possible while staying upright.", 24, 6),
    ("cheetah-run-backward", "cheetah", "Run backwards as fast as possible.", 17, 6),
    ("cheetah-run-front", "cheetah", "Run forward on the front leg only, keeping the back foot high.", 17, 6),
    ("cheetah-run-back", "cheetah", "Run forward on the back leg only, keeping the front foot high.", 17, 6),
    ("cheetah-jump", "cheetah", "Rise onto one foot and jump high while staying in place.", 17, 6),
    ("hopper-hop-backward", "hopper", "Hop backwards as fast as possible while staying upright.", 15, 4),
    ("reacher-three-easy", "reacher3", "Move the fingertip onto a large target.", 8, 3),
    ("reacher-three-hard", "reacher3", "Move the fingertip onto a small target.", 8, 3),
    ("cup-spin", "cup", "Swing the ball around the cup fast without catching it.", 8, 2),
    ("pendulum-spin", "pendulum", "Spin the pendulum around its hinge as fast as possible.", 3, 1),
    ("jumper-jump", "jumper", "Jump as high as possible.", 9, 2),
    ("spinner-spin", "spinner", "Roll forward by spinning the body as fast as possible.", 15, 5),
    ("spinner-spin-backward", "spinner", "Roll backwards by spinning the body as fast as possible.", 15, 5),
    ("spinner-jump", "spinner", "Jump as high as possible.", 15, 5),
    ("giraffe-run", "giraffe", "Run forward as fast as possible while keeping the head up high.", 19, 7),
]

# MMBench's held-out DMControl tasks (kept out of the 200-task mixture, used for transfer); order of its tasks.json
DMC_HELDOUT_TASKS = [
    ("cartpole-balance-two-poles-sparse", "cartpole2", "Keep both stacked poles inside a narrow upright band with the cart near the centre of the rail.", 8, 1),
    ("cartpole-balance-long-sparse", "cartpole-long", "Keep the long, heavy pole inside a narrow upright band with the cart near the centre.", 5, 1),
    ("walker-stand-incline", "walker-incline", "Stand tall and upright on the floor that slopes uphill.", 24, 6),
    ("walker-walk-incline", "walker-incline", "Walk uphill at a moderate speed while staying upright.", 24, 6),
    ("walker-run-incline", "walker-incline", "Run uphill as fast as possible while staying upright.", 24, 6),
    ("walker-arabesque", "walker", "Stand tall on the left foot with the right foot raised high and the torso tilted.", 24, 6),
    ("walker-lie-down", "walker", "Lie flat with the torso and both thighs on the floor.", 24, 6),
    ("walker-legs-up", "walker", "Lie with the torso and thighs on the floor and both feet raised high.", 24, 6),
    ("walker-headstand", "walker", "Turn upside down with the feet and thighs held high above the floor.", 24, 6),
    ("spinner-spin-four", "spinner4", "Roll forward by spinning the four-armed body as fast as possible.", 13, 4),
    ("spinner-spin-backward-four", "spinner4", "Roll backwards by spinning the four-armed body as fast as possible.", 13, 4),
    ("spinner-jump-four", "spinner4", "Jump the torso of the four-armed body as high as possible.", 13, 4),
]  # fmt: skip

_GROUPS = (
    ("dmcontrol", DMC_TASKS),
    ("dmcontrol-ext", DMC_EXT_TASKS),
    ("dmcontrol-heldout", DMC_HELDOUT_TASKS),
)
HELDOUT = "dmcontrol-heldout"


def specs() -> list[TaskSpec]:
    out = []
    for suite, rows in _GROUPS:
        for name, body, goal, obs_dim, action_dim in rows:
            domain, task = name.replace("-", "_").split("_", 1)
            domain = "ball_in_cup" if domain == "cup" else domain  # MMBench's alias
            out.append(
                TaskSpec(
                    name,
                    suite,
                    BODIES[body],
                    goal,
                    obs_dim,
                    action_dim,
                    EPISODE_LENGTH,
                    ACTION_REPEAT,
                    heuristic_discount(EPISODE_LENGTH),
                    (0.0, 1000.0),
                    f"{domain}/{task}",
                )  # fmt: skip
            )
    return out


class Backend:
    """One dm_control task: the same action for `action_repeat` control steps, rewards summed."""

    def __init__(self, spec: TaskSpec, seed: int):
        if spec.suite == "dmcontrol":
            suite = require("dm_control.suite", "dm-control==1.0.28")
            domain, task = spec.native_id.split("/")
            self.env = suite.load(domain, task, task_kwargs={"random": seed})
        else:  # the custom tasks build their own dm_control Environment
            require("dm_control", "dm-control==1.0.28")
            module = "suites.dmc_ext" if spec.suite == "dmcontrol-ext" else "suites.dmc_heldout"
            self.env = importlib.import_module(module).load(spec.name, seed)
        action_spec = self.env.action_spec()
        self.low, self.high = action_spec.minimum.astype(np.float64), action_spec.maximum.astype(np.float64)
        self.repeat = spec.action_repeat
        # MMBench's camera (nicklashansen/newt `tdmpc2/envs/dmcontrol.py`, DMControlWrapper.camera_id): id 2 for
        # the quadruped, else id 0 (the model's first camera: "side" of the stock walker/cheetah/hopper, this
        # project's own bodies in `suites/assets/` put theirs first too), for every task of the three suites
        self.camera_id = 2 if spec.native_id.split("/")[0] == "quadruped" else 0

    @staticmethod
    def _flat(observation) -> np.ndarray:
        return np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in observation.values()])

    def reset(self, seed: int | None) -> np.ndarray:
        if seed is not None:  # dm_control tasks draw their initial state from this RandomState
            self.env.task.random.seed(seed)
        return self._flat(self.env.reset().observation)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, float]:
        native = self.low + (action + 1.0) * 0.5 * (self.high - self.low)
        reward = 0.0
        for _ in range(self.repeat):
            timestep = self.env.step(native)
            reward += timestep.reward or 0.0
        return self._flat(timestep.observation), reward, 0.0

    def render(self, size: int = 224) -> np.ndarray:
        """A (size, size, 3) uint8 frame of the current state, rendered offscreen at that size (MUJOCO_GL)."""
        return np.ascontiguousarray(self.env.physics.render(size, size, camera_id=self.camera_id))
