"""MMBench's `dmcontrol-ext` suite: 16 custom DeepMind Control tasks.

MMBench (Hansen et al., "Learning Massively Multitask World Models for Continuous Control", the Newt paper)
extends the DMControl suite with reward variants of stock bodies and four new bodies. This module rebuilds
them on top of `dm_control.suite`: the stock bodies load dm_control's own MJCF from the installed package
(with the longer floor of MMBench's copy where it has one), the new bodies load this project's MJCF files in
`suites/assets/` (`reacher_three.xml`, `jumper.xml`, `spinner.xml`, `giraffe.xml`), written from the physical
facts of MMBench's files (geometry, masses, joints, actuators, contacts, options). Every task reproduces
MMBench's own rollouts (`tests/data/dmc_ext_reference_rollouts.npz`, dm-control 1.0.28, mujoco 3.3.0;
checked by `tests/test_dmc_ext.py`). Every reward is built from `dm_control.utils.rewards.tolerance` and lies
in [0, 1] per control step; every episode is 1000 control steps (500 agent steps with MMBench's action
repeat of 2). `load(task, seed)` returns a `dm_control.rl.control.Environment`, exactly like
`dm_control.suite.load(..., task_kwargs={"random": seed})`.

Notation: tol(x, [lo, hi], m, sigmoid, v) = `rewards.tolerance` (1 inside the bounds, falling to v at
distance m outside; gaussian with v = 0.1 unless stated). speed = forward velocity of the torso subtree,
angmom = its angular momentum about y.

| task | body | reward per control step |
|---|---|---|
| walker-walk/run-backward | walker, 2x floor | stand * (5 tol(-speed, [S, inf), S/2, linear, .5) + 1) / 6, S = 1 / 8 |
| cheetah-run-backward | cheetah, 2x floor | tol(-speed, [8, inf), 8, linear, 0) |
| cheetah-run-front/back | cheetah, 2x floor | lift the back/front foot and the torso to 1.2 while running at >= 6 |
| cheetah-jump | cheetah, 2x floor | mean over both feet of: stand on the other foot at height 1.2, speed within +-0.5 |
| hopper-hop-backward | hopper | [torso-foot height in [0.6, 2]] * tol(-speed, [1, inf), 0.5, linear, .5) |
| reacher-three-easy/hard | 3-link reacher | [finger within target radius (0.05 / 0.015) + finger radius] |
| cup-spin | ball-in-cup | (1 - in_cup) (tol(dist, [.5, inf), .25, lin, .5) + 2 tol(ball speed, [6, inf), 3, lin, .5)) / 3 |
| pendulum-spin | pendulum | tol(abs(angular velocity), [9, inf), 4.5, linear, .5) |
| jumper-jump, spinner-jump | jumper / spinner | tol(torso height, [1.5, inf), 0.75) |
| spinner-spin(-backward) | spinner | (2 tol(+-angmom, [8, inf), 8, lin, 0) + 3 tol(+-speed, [8, inf), 8, lin, 0)) / 5 |
| giraffe-run | giraffe | tol(head height, [.5, inf), .25) * (3 tol(speed, [10, inf), 10, linear, 0) + 1) / 4 |

Bodies (MMBench's): reacher-three = three .09 links (hand capsule .1 long), contacts off; jumper / spinner =
a ball of radius .22 with two eye spheres and 2 / 5 springy legs (hinges at its centre, +-35 deg, stiffness
220), 2 kg; giraffe = a cheetah-like runner with a stiff, weakly actuated long neck and a head, 16 kg.
In these three legged bodies every geom may touch every geom of a body that is not its parent or child:
the legs of the jumper and spinner touch each other, the giraffe's neck its front thigh. "2x floor": the floor
plane of MMBench's walker and cheetah copies is twice as long as dm_control's; that only changes the rendered
plane (MuJoCo planes are infinite for collisions).

Initial states follow the base tasks: cheetah-like bodies (cheetah, jumper, spinner, giraffe) draw every
limited joint uniformly in its range and settle for 200 physics steps; walker, hopper and reacher draw limited
joints in their range and free hinges in [-pi, pi); the reacher target sits at angle U(0, 2 pi), radius
U(.05, .2); the pendulum starts at an angle U(-pi, pi); the cup-spin ball starts contact-free inside the cup,
except in one episode in ten (one coin flip per episode) where it may start anywhere.
Facts from nicklashansen/newt (`tdmpc2/envs/tasks/*.py` and `*.xml`, MIT License).
"""

import os
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from dm_control.suite import ball_in_cup, cheetah, common, hopper, pendulum, reacher, walker
from dm_control.utils import rewards
from lxml import etree

ASSETS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")
EPISODE_CONTROL_STEPS = 1000
INF = float("inf")

TASK_NAMES = (
    "walker-walk-backward",
    "walker-run-backward",
    "cheetah-run-backward",
    "cheetah-run-front",
    "cheetah-run-back",
    "cheetah-jump",
    "hopper-hop-backward",
    "reacher-three-easy",
    "reacher-three-hard",
    "cup-spin",
    "pendulum-spin",
    "jumper-jump",
    "spinner-spin",
    "spinner-spin-backward",
    "spinner-jump",
    "giraffe-run",
)


# ---------------------------------------------------------------------------------------------------------
# Models: dm_control's own files (possibly with a longer floor) or this project's files in assets/
# ---------------------------------------------------------------------------------------------------------
def stock_model(domain, floor_scale: float = 1.0) -> tuple[bytes, dict]:
    """A stock suite domain's MJCF; `floor_scale` stretches the floor plane's half-length (x size)."""
    xml, assets = domain.get_model_and_assets()
    if floor_scale != 1.0:
        root = etree.fromstring(xml)
        floor = root.find("./worldbody/geom[@type='plane']")
        size = [float(v) for v in floor.get("size").split()]
        size[0] *= floor_scale
        floor.set("size", " ".join(f"{v:g}" for v in size))
        xml = etree.tostring(root)
    return xml, assets


def own_model(name: str) -> tuple[bytes, dict]:
    """One of this project's MJCF files; it includes dm_control's common skybox, visual and materials."""
    with open(os.path.join(ASSETS_DIR, f"{name}.xml"), "rb") as f:
        return f.read(), common.ASSETS


# ---------------------------------------------------------------------------------------------------------
# Reward terms
# ---------------------------------------------------------------------------------------------------------
def at_least(x: float, target: float, margin: float, value_at_margin: float = 0.0) -> float:
    """1 when x >= target, falling linearly to `value_at_margin` at target - margin (and on to 0)."""
    return float(
        rewards.tolerance(
            x, bounds=(target, INF), margin=margin, value_at_margin=value_at_margin, sigmoid="linear"
        )
    )


def high(z: float, target: float) -> float:
    """1 when a height reaches `target`, a gaussian falling to 0.1 at half the target below it."""
    return float(rewards.tolerance(z, bounds=(target, INF), margin=target / 2))


class LeggedPhysics(cheetah.Physics):
    """Cheetah physics (forward speed from the torso sensor) plus the torso's spin and body heights."""

    def angular_momentum(self) -> float:
        return float(self.named.data.subtree_angmom["torso"][1])

    def height(self, body: str) -> float:
        return float(self.named.data.xpos[body, "z"])


def run_backward(physics: LeggedPhysics, speed: float = 8.0) -> float:
    return at_least(-physics.speed(), speed, speed)


def run_on_one_leg(physics: LeggedPhysics, raised_foot: str, speed: float = 6.0) -> float:
    lift = (3 * high(physics.height(raised_foot), 1.2) + 2 * high(physics.height("torso"), 1.2)) / 5
    return lift * (5 * at_least(physics.speed(), speed, speed) + 1) / 6


def rear_up(physics: LeggedPhysics, raised_foot: str, speed: float = 0.5) -> float:
    lift = high((physics.height("torso") + physics.height(raised_foot)) / 2, 1.2)
    still = float(
        rewards.tolerance(
            physics.speed(), bounds=(-speed, speed), margin=speed, value_at_margin=0, sigmoid="linear"
        )
    )
    return (5 * lift + still) / 6


def cheetah_jump(physics: LeggedPhysics) -> float:
    return (rear_up(physics, "bfoot") + rear_up(physics, "ffoot")) / 2


def torso_jump(physics: LeggedPhysics) -> float:
    return high(physics.height("torso"), 1.5)


def spin(physics: LeggedPhysics, direction: float) -> float:
    rotation = at_least(direction * physics.angular_momentum(), 8.0, 8.0)
    travel = at_least(direction * physics.speed(), 8.0, 8.0)
    return (2 * rotation + 3 * travel) / 5


def giraffe_run(physics: LeggedPhysics, speed: float = 10.0) -> float:
    return high(physics.height("head"), 0.5) * (3 * at_least(physics.speed(), speed, speed) + 1) / 4


# ---------------------------------------------------------------------------------------------------------
# Tasks: stock dm_control tasks with the initial states kept and the reward (or start) replaced
# ---------------------------------------------------------------------------------------------------------
class LeggedTask(cheetah.Cheetah):
    """The cheetah task (random limited joints, 200 settling steps, obs = qpos[1:], qvel), any reward."""

    def __init__(self, reward_fn: Callable[[LeggedPhysics], float], random=None):
        self._reward_fn = reward_fn
        super().__init__(random=random)

    def get_reward(self, physics):
        return self._reward_fn(physics)


class BackwardWalker(walker.PlanarWalker):
    def get_reward(self, physics):
        standing = high(physics.torso_height(), 1.2)
        stand = (3 * standing + (1 + physics.torso_upright()) / 2) / 4
        move = at_least(-physics.horizontal_velocity(), self._move_speed, self._move_speed / 2, 0.5)
        return stand * (5 * move + 1) / 6


class BackwardHopper(hopper.Hopper):
    def __init__(self, random=None):
        super().__init__(hopping=True, random=random)

    def get_reward(self, physics):
        standing = float(rewards.tolerance(physics.height(), (0.6, 2.0)))
        return standing * at_least(-physics.speed(), 1.0, 0.5, 0.5)


class SpinCup(ball_in_cup.BallInCup):
    def initialize_episode(self, physics):
        # One coin per episode: in 10% of episodes the ball may start outside the cup.
        anywhere = self.random.uniform() < 0.1
        while True:
            physics.named.data.qpos["ball_x"] = self.random.uniform(-0.2, 0.2)
            physics.named.data.qpos["ball_z"] = self.random.uniform(0.2, 0.5)
            physics.after_reset()
            if physics.data.ncon == 0 and (anywhere or physics.in_target()):
                break
        # Skip BallInCup's own placement loop, keep the base Task's reset.
        super(ball_in_cup.BallInCup, self).initialize_episode(physics)

    def get_reward(self, physics):
        dist = at_least(float(np.linalg.norm(physics.ball_to_target())), 0.5, 0.25, 0.5)
        ball_speed = float(np.linalg.norm(physics.named.data.qvel[["ball_x", "ball_z"]]))
        return (1 - physics.in_target()) * (dist + 2 * at_least(ball_speed, 6.0, 3.0, 0.5)) / 3


class SpinPendulum(pendulum.SwingUp):
    def get_reward(self, physics):
        return at_least(float(np.abs(physics.angular_velocity()).max()), 9.0, 4.5, 0.5)


# ---------------------------------------------------------------------------------------------------------
# Task table and loader
# ---------------------------------------------------------------------------------------------------------
class TaskDef(NamedTuple):
    physics: type[mujoco.Physics]
    model: Callable[[], tuple[bytes, dict]]
    task: Callable  # random (seed or RandomState) -> dm_control.suite.base.Task
    control_timestep: float  # seconds per control step (the physics timestep or a multiple of it)


def legged(model: Callable[[], tuple[bytes, dict]], reward_fn: Callable[[LeggedPhysics], float]) -> TaskDef:
    return TaskDef(LeggedPhysics, model, lambda random: LeggedTask(reward_fn, random=random), 0.01)


def reacher_three(target_size: float) -> TaskDef:
    return TaskDef(
        reacher.Physics,
        lambda: own_model("reacher_three"),
        lambda random: reacher.Reacher(target_size, random),
        0.02,
    )


def backward_walker(speed: float) -> TaskDef:
    return TaskDef(
        walker.Physics, lambda: stock_model(walker, 2.0), lambda random: BackwardWalker(speed, random), 0.025
    )


TASKS: dict[str, TaskDef] = {
    "walker-walk-backward": backward_walker(1.0),
    "walker-run-backward": backward_walker(8.0),
    "cheetah-run-backward": legged(lambda: stock_model(cheetah, 2.0), run_backward),
    "cheetah-run-front": legged(lambda: stock_model(cheetah, 2.0), lambda p: run_on_one_leg(p, "bfoot")),
    "cheetah-run-back": legged(lambda: stock_model(cheetah, 2.0), lambda p: run_on_one_leg(p, "ffoot")),
    "cheetah-jump": legged(lambda: stock_model(cheetah, 2.0), cheetah_jump),
    "hopper-hop-backward": TaskDef(hopper.Physics, lambda: stock_model(hopper), BackwardHopper, 0.02),
    "reacher-three-easy": reacher_three(0.05),
    "reacher-three-hard": reacher_three(0.015),
    "cup-spin": TaskDef(ball_in_cup.Physics, lambda: stock_model(ball_in_cup), SpinCup, 0.02),
    "pendulum-spin": TaskDef(pendulum.Physics, lambda: stock_model(pendulum), SpinPendulum, 0.02),
    "jumper-jump": legged(lambda: own_model("jumper"), torso_jump),
    "spinner-spin": legged(lambda: own_model("spinner"), lambda p: spin(p, 1.0)),
    "spinner-spin-backward": legged(lambda: own_model("spinner"), lambda p: spin(p, -1.0)),
    "spinner-jump": legged(lambda: own_model("spinner"), torso_jump),
    "giraffe-run": legged(lambda: own_model("giraffe"), giraffe_run),
}
assert tuple(TASKS) == TASK_NAMES


def build(spec: TaskDef, seed: int) -> control.Environment:
    """A dm_control Environment of one task definition, seeded with `seed` (1000 control steps)."""
    physics = spec.physics.from_xml_string(*spec.model())
    return control.Environment(
        physics,
        spec.task(seed),
        time_limit=EPISODE_CONTROL_STEPS * spec.control_timestep,
        control_timestep=spec.control_timestep,
    )


def load(task: str, seed: int) -> control.Environment:
    """Builds a dmcontrol-ext task as a dm_control Environment seeded with `seed` (1000 control steps)."""
    if task not in TASKS:
        raise ValueError(f"unknown dmcontrol-ext task {task!r}; valid: {', '.join(TASK_NAMES)}")
    return build(TASKS[task], seed)
