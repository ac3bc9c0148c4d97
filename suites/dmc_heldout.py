"""MMBench's 12 held-out DMControl tasks: the DeepMind Control tasks kept out of its 200-task mixture.

The Newt paper (Hansen et al., "Learning Massively Multitask World Models for Continuous Control") finetunes
on tasks its training mixture never saw. Twelve of them are DMControl tasks: new poses for the walker, the
walker on a slope, cartpoles with two poles or a longer pole, and a spinner with four arms. This module builds
them exactly like `suites/dmc_ext.py` builds the `dmcontrol-ext` suite and reuses its pieces (`TaskDef`,
`build`, the legged task and physics, the model loaders and reward terms): stock bodies are dm_control's own
MJCF changed in memory, the one new body is this project's `assets/spinner_four.xml`. Every reward lies in
[0, 1] per control step; every episode is 1000 control steps (500 agent steps with MMBench's action repeat
of 2). `load(task, seed)` returns a `dm_control.rl.control.Environment`, like
`dm_control.suite.load(..., task_kwargs={"random": seed})`.

Notation as in dmc_ext: tol(x, bounds, m) = `rewards.tolerance` (gaussian, 0.1 at distance m outside the
bounds), hi(z, t) = tol(z, [t, inf), t/2), lo(z, t, m) = tol(z, (-inf, t], m); z(b) = height of body b;
thighs / feet = mean height of the two thighs / feet; up = torso z-axis . world z (1 upright, -1 upside
down); stand = (3 hi(z(torso), 1.2) + (1 + up) / 2) / 4 (dm_control's walker); speed = forward velocity of
the torso subtree; angmom = its angular momentum about y.

| task | body | reward per control step |
|---|---|---|
| cartpole-balance-two-poles-sparse | stock cartpole with 2 poles | [cart in +-0.25] * [every pole's cos >= 0.995] |
| cartpole-balance-long-sparse | cartpole, pole 1.5 m, 0.2 kg | [cart in +-0.25] * [pole's cos >= 0.995] |
| walker-stand-incline | walker on an 8-degree slope | stand (dm_control's walker-stand) |
| walker-walk/run-incline | walker on an 8-degree slope | stand * (5 tol(speed, [S, inf), S/2, linear, .5) + 1) / 6, S = 1 / 8 |
| walker-arabesque | walker | (3 hi(z(torso), 1) + lo(z(left_foot), .08, .5) + hi(z(right_foot), 1) + (1 - up) / 2) / 6 |
| walker-lie-down | walker | (3 lo(z(torso), .08, .04) + lo(thighs, .08, .04) + (1 - up) / 2) / 5 |
| walker-legs-up | walker | (3 lo(z(torso), .08, .04) + 2 hi(feet, 1.1) + lo(thighs, .08, .04) + (1 - up) / 2) / 7 |
| walker-headstand | walker | (3 hi(feet, 1.1) + 2 hi(thighs, 1)) / 5 |
| spinner-spin(-backward)-four | 4-arm spinner | (2 tol(+-angmom, [8, inf), 8, lin, 0) + 3 tol(+-speed, [8, inf), 8, lin, 0)) / 5 |
| spinner-jump-four | 4-arm spinner | hi(z(torso), 1.5) |

Bodies. Every walker has MMBench's floor of half-length 500 (dm_control's is 250). The slope turns that floor
about y by atan(0.139173 / 0.996195) = 7.95 degrees (MMBench's normal vector, kept digit for digit so the
physics is the same), rising along +x through the origin, so walking forward is walking uphill. The long
cartpole stretches dm_control's pole from 1 m to 1.5 m and doubles its mass to 0.2 kg; the two-pole cartpole
is dm_control's own `get_model_and_assets(num_poles=2)`. The four-armed spinner keeps the five-armed body's
arm spacing of 72 degrees with the fifth arm left out (MMBench's body does so), and all its geoms collide.

Initial states are the base tasks': dm_control's cartpole balance (cart and pole angles near zero),
dm_control's walker (limited joints uniform in range, free hinges in [-pi, pi)), the cheetah's for the spinner
(limited joints uniform in range, then 200 settling steps). Facts from nicklashansen/newt
(`tdmpc2/envs/tasks/`: `walker.py`, `walker_incline.xml`, `cartpole.py`, `cartpole.xml`, `spinner.py`,
`spinner_four_arms.xml`). The rollouts of MMBench's own definitions in
`tests/data/dmc_heldout_reference_rollouts.npz` (dm-control 1.0.28, mujoco 3.3.0) are reproduced bit for bit
(observations, 300 steps) and to 3e-16 (rewards).
"""

from collections.abc import Callable

from dm_control.rl import control
from dm_control.suite import cartpole, walker
from dm_control.utils import rewards
from lxml import etree

from suites.dmc_ext import (
    LeggedPhysics,
    TaskDef,
    build,
    high,
    legged,
    own_model,
    spin,
    stock_model,
    torso_jump,
)

TASK_NAMES = (
    "cartpole-balance-two-poles-sparse",
    "cartpole-balance-long-sparse",
    "walker-stand-incline",
    "walker-walk-incline",
    "walker-run-incline",
    "walker-arabesque",
    "walker-lie-down",
    "walker-legs-up",
    "walker-headstand",
    "spinner-spin-four",
    "spinner-spin-backward-four",
    "spinner-jump-four",
)

# MMBench's floor normal for the inclined walker, as written there (MuJoCo normalises it): the falling walker
# is chaotic, a normal changed by 1e-5 already moves the observations by 1e-3 within 6 control steps.
INCLINE_NORMAL = "-0.139173 0 0.996195"
MMBENCH_FLOOR_SCALE = 2.0  # MMBench's walker floor is twice dm_control's (half-length 500 instead of 250)
LONG_POLE_LENGTH, LONG_POLE_MASS = 1.5, 0.2  # dm_control's pole: 1 m, 0.1 kg
YOGA_STAND_HEIGHT = 1.0  # torso (arabesque), raised foot (arabesque) and thighs (headstand)
YOGA_FEET_UP_HEIGHT = 1.1  # feet (legs-up, headstand)
YOGA_DOWN_HEIGHT = 0.08  # torso, thighs and the standing foot on the floor


# ---------------------------------------------------------------------------------------------------------
# Models: dm_control's walker and cartpole changed in memory, the four-armed spinner from assets/
# ---------------------------------------------------------------------------------------------------------
def inclined_walker_model() -> tuple[bytes, dict]:
    """MMBench's walker floor, tilted so that it rises along +x and passes through the origin."""
    xml, assets = stock_model(walker, MMBENCH_FLOOR_SCALE)
    root = etree.fromstring(xml)
    floor = root.find("./worldbody/geom[@name='floor']")
    # dm_control shifts its floor forward (x = 248) to extend it ahead of the walker; on a slope that shift
    # would also lower the floor under the walker's start, so the sloped floor is centred at the origin.
    floor.set("pos", "0 0 0")
    floor.set("zaxis", INCLINE_NORMAL)
    return etree.tostring(root), assets


def long_pole_cartpole_model() -> tuple[bytes, dict]:
    """dm_control's one-pole cartpole with a longer, heavier pole (the pole default class holds its geom)."""
    xml, assets = cartpole.get_model_and_assets(num_poles=1)
    root = etree.fromstring(xml)
    pole = root.find("./default/default[@class='pole']/geom")
    pole.set("fromto", f"0 0 0 0 0 {LONG_POLE_LENGTH:g}")
    pole.set("mass", f"{LONG_POLE_MASS:g}")
    return etree.tostring(root), assets


# ---------------------------------------------------------------------------------------------------------
# Reward terms of the walker poses
# ---------------------------------------------------------------------------------------------------------
def low(z: float, ceiling: float, margin: float) -> float:
    """1 when a height is at most `ceiling`, a gaussian falling to 0.1 at `margin` above it."""
    return float(rewards.tolerance(z, bounds=(-float("inf"), ceiling), margin=margin))


def mean_height(physics: walker.Physics, left: str, right: str) -> float:
    return float(physics.named.data.xpos[left, "z"] + physics.named.data.xpos[right, "z"]) / 2


def upside_down(physics: walker.Physics) -> float:
    """1 with the torso pointing down, 0.5 lying flat, 0 upright."""
    return (1 - float(physics.torso_upright())) / 2


def lying(physics: walker.Physics) -> tuple[float, float]:
    """(torso on the floor, thighs on the floor): the two terms lie-down and legs-up share."""
    down, margin = YOGA_DOWN_HEIGHT, YOGA_DOWN_HEIGHT / 2
    return (
        low(physics.torso_height(), down, margin),
        low(mean_height(physics, "left_thigh", "right_thigh"), down, margin),
    )


def arabesque(physics: walker.Physics) -> float:
    standing = high(physics.torso_height(), YOGA_STAND_HEIGHT)
    # the standing foot's margin is the stand height's half, much wider than the lying poses' margin
    left_down = low(physics.named.data.xpos["left_foot", "z"], YOGA_DOWN_HEIGHT, YOGA_STAND_HEIGHT / 2)
    right_up = high(physics.named.data.xpos["right_foot", "z"], YOGA_STAND_HEIGHT)
    return (3 * standing + left_down + right_up + upside_down(physics)) / 6


def lie_down(physics: walker.Physics) -> float:
    torso_down, thighs_down = lying(physics)
    return (3 * torso_down + thighs_down + upside_down(physics)) / 5


def legs_up(physics: walker.Physics) -> float:
    torso_down, thighs_down = lying(physics)
    feet_up = high(mean_height(physics, "left_foot", "right_foot"), YOGA_FEET_UP_HEIGHT)
    return (3 * torso_down + 2 * feet_up + thighs_down + upside_down(physics)) / 7


def headstand(physics: walker.Physics) -> float:
    feet_up = high(mean_height(physics, "left_foot", "right_foot"), YOGA_FEET_UP_HEIGHT)
    thighs_up = high(mean_height(physics, "left_thigh", "right_thigh"), YOGA_STAND_HEIGHT)
    return (3 * feet_up + 2 * thighs_up) / 5


class WalkerPose(walker.PlanarWalker):
    """dm_control's walker task (its random start and observations) rewarded for holding a pose."""

    def __init__(self, pose_reward: Callable[[walker.Physics], float], random=None):
        self._pose_reward = pose_reward
        super().__init__(move_speed=0, random=random)

    def get_reward(self, physics):
        return self._pose_reward(physics)


# ---------------------------------------------------------------------------------------------------------
# Task table and loader
# ---------------------------------------------------------------------------------------------------------
def sparse_balance(model: Callable[[], tuple[bytes, dict]]) -> TaskDef:
    # one control step per physics step (0.01 s), as dm_control's cartpole
    return TaskDef(
        cartpole.Physics,
        model,
        lambda random: cartpole.Balance(swing_up=False, sparse=True, random=random),
        0.01,
    )


def inclined_walker(speed: float) -> TaskDef:
    return TaskDef(
        walker.Physics, inclined_walker_model, lambda random: walker.PlanarWalker(speed, random), 0.025
    )


def walker_pose(pose_reward: Callable[[walker.Physics], float]) -> TaskDef:
    return TaskDef(
        walker.Physics,
        lambda: stock_model(walker, MMBENCH_FLOOR_SCALE),
        lambda random: WalkerPose(pose_reward, random),
        0.025,
    )


def four_arm_spinner(reward_fn: Callable[[LeggedPhysics], float]) -> TaskDef:
    return legged(lambda: own_model("spinner_four"), reward_fn)


TASKS: dict[str, TaskDef] = {
    "cartpole-balance-two-poles-sparse": sparse_balance(lambda: cartpole.get_model_and_assets(num_poles=2)),
    "cartpole-balance-long-sparse": sparse_balance(long_pole_cartpole_model),
    "walker-stand-incline": inclined_walker(0.0),
    "walker-walk-incline": inclined_walker(1.0),
    "walker-run-incline": inclined_walker(8.0),
    "walker-arabesque": walker_pose(arabesque),
    "walker-lie-down": walker_pose(lie_down),
    "walker-legs-up": walker_pose(legs_up),
    "walker-headstand": walker_pose(headstand),
    "spinner-spin-four": four_arm_spinner(lambda p: spin(p, 1.0)),
    "spinner-spin-backward-four": four_arm_spinner(lambda p: spin(p, -1.0)),
    "spinner-jump-four": four_arm_spinner(torso_jump),
}
assert tuple(TASKS) == TASK_NAMES


def load(task: str, seed: int) -> control.Environment:
    """A held-out DMControl task as a dm_control Environment seeded with `seed` (1000 control steps)."""
    if task not in TASKS:
        raise ValueError(f"unknown held-out DMControl task {task!r}; valid: {', '.join(TASK_NAMES)}")
    return build(TASKS[task], seed)
