"""OGBench locomotion tasks as MMBench runs them (nicklashansen/newt `tdmpc2/envs/ogbench.py` and
`tdmpc2/envs/tasks/ogbench_maze.py`, commit 75def92), on the maintained `ogbench==1.2.2` package.

| task            | ogbench 1.2.2 env                       | obs | act | T    | AR | score             |
|-----------------|-----------------------------------------|-----|-----|------|----|-------------------|
| og-ant          | online_locomotion AntEnv + GymXYWrapper | 29  | 8   | 1000 | 1  | clip(R,0,250)/250 |
| og-antball      | online_locomotion AntBallEnv            | 42  | 8   | 200  | 1  | success           |
| og-point-<maze> | locomaze point maze                     | 9   | 2   | 100  | 4  | success           |
| og-ant-<maze>   | locomaze ant maze                       | 36  | 8   | 200  | 2  | success           |

Mazes: `arena` and `medium` are ogbench's layouts; `bottleneck`, `circle`, `spiral` (training) and `var1`,
`var2` (held out, suite `ogbench-heldout`) are MMBench's additions, re-created here as `MAZE_LAYOUTS` on
ogbench's maze env (same 4 m cells, offsets, wall blocks and goal tolerance: 1.0 point, 0.5 ant). MMBench's
task lists replace ogbench's: arena = every (start, goal) pair of the 3 x 3 inner cells at grid distance >= 2
(48 tasks); medium = ogbench's five with task 3's goal and task 4's start moved, plus five more; the added
mazes = every pair of their listed cells at grid distance >= 3. Each reset draws a task uniformly, then noise
of up to a quarter cell on its start and goal.

Maze rule (once per agent step, after the action-repeat loop, from the last sub-step):
    success = |xy - goal| <= tol
    reward  = success - (0.5 |xy - goal|_1 + 0.5 |xy - goal|_2 + v) / 20
    v = 0.025 |xy - xy_prev| (point; xy_prev = position before the last sub-step), 0.001 |qvel| (ant)
    point obs = [xy, xy - xy_prev, goal, xy - goal, |xy - goal|] / 20            (velocity 0 at reset)
    ant obs   = [qpos (15), qvel (14), xy, goal, xy - goal, |xy - goal|] / 20    (MMBench declares 29 but
                returns these 36, which are what its agents see, so obs_dim = 36 here)
og-ant: reward = torso xy displacement along a unit direction that is redrawn every 100 steps and is the last
two observation entries; no success notion. og-antball: ogbench's ball-pushing reward; MMBench moves the goal
to U(-3, 3)^2 after ogbench's reset (nearer the ant) and recomputes the observation; success = ball within 0.5
of the goal. No episode terminates (MMBench drops the termination at the goal). MMBench's inner time limit
counts sub-steps (400 for mazes, 1000 og-ant, 200 og-antball), exactly T agent steps, so `envs.MMBenchEnv`'s
truncation at T is the same. Discounts: og-ant 0.99 (tasks.json), the others MMBench's heuristic.

Randomness, kept per env: MMBench draws the maze task, the start/goal noise, og-ant's direction and
og-antball's placements from numpy's *global* legacy RNG (`np.random.randint/uniform/randn`) and the initial
joint noise from the env's own generator (`reset(seed)`); its trainer seeds the global RNG once per process,
so all its envs share one stream. Here each backend owns a `np.random.RandomState` and swaps it in as the
global state around the calls into ogbench that draw (`suites.global_rng_from`), then restores the caller's state. So
  - `make_env(task, seed=s)` and `reset(seed=s)` draw what MMBench draws after `np.random.seed(s)` (a fresh
    `RandomState(s)` is the state `np.random.seed(s)` sets) with the env generator seeded by s: the fixture
    protocol reproduces MMBench's rollouts bit for bit (the 24 fixture rollouts; also checked against
    MMBench's code for both held-out tasks and for two whole episodes of og-ant, og-antball, og-point-maze and
    og-ant-arena);
  - every env of a vector env draws its own reproducible stream from its own seed, whatever else uses the
    global RNG, and never moves the caller's global state;
  - `reset(seed=s)` re-seeds both streams with s and `reset()` continues them, except the first reset of a new
    env, which uses the construction seed (`make_env(task, s).reset()` equals `reset(seed=s)`).

Deliberate deviations (none changes a number): the envs are built from ogbench's classes, not gymnasium's
registry (no TimeLimit or checker wrappers; the time limit is ours, see above); og-antball's constructor
renders once only to aim its camera, which here aims a bare camera instead of opening a GL context, so the
suite runs with no GL backend; the random actions of ogbench's settling steps inside each maze reset are
seeded from the env seed (MMBench's come from OS entropy; the second internal reset undoes them, so they never
reach an observation); ogbench's temporary MJCF files are deleted once compiled. MMBench pins ogbench 1.1.5
and gymnasium 0.29; the fixture (tests/data/mmbench_ogbench_reference_rollouts.*) was recorded on ogbench
1.2.2, gymnasium 1.4.
"""

from __future__ import annotations

import functools
import os
import tempfile
import types
from contextlib import nullcontext

import numpy as np

from suites import TaskSpec, global_rng_from, heuristic_discount, require

SUITE = "ogbench"
HELDOUT = "ogbench-heldout"
PIP = "ogbench==1.2.2"

BODIES = {
    "point": "A point mass on the floor of a walled maze, moved by x-y displacement commands.",
    "ant": "A four-legged ant robot with eight controllable hip and ankle joints walking on flat ground.",
}

# (name, body, goal, native_id); native_id is "online-ant", "online-antball" or "<point|ant>/<maze>"
TASKS = [
    ("og-ant", "ant",
     "Walk as far as possible along the direction given in the observation, which changes every 100 steps.",
     "online-ant"),
    ("og-antball", "ant", "Push the ball onto the goal location.", "online-antball"),
    ("og-point-arena", "point", "Reach the goal in an open square arena.", "point/arena"),
    ("og-point-maze", "point", "Find the way through a medium-sized maze to the goal.", "point/medium"),
    ("og-point-bottleneck", "point", "Reach the goal across four rooms joined by a narrow middle passage.",
     "point/bottleneck"),
    ("og-point-circle", "point", "Reach the goal along a ring-shaped corridor around a central block.",
     "point/circle"),
    ("og-point-spiral", "point", "Reach the goal through the winding corridors of a spiral maze.",
     "point/spiral"),
    ("og-ant-arena", "ant", "Walk to the goal in an open square arena.", "ant/arena"),
    ("og-ant-maze", "ant", "Walk through a medium-sized maze to the goal.", "ant/medium"),
    ("og-ant-bottleneck", "ant", "Walk to the goal across four rooms joined by a narrow middle passage.",
     "ant/bottleneck"),
    ("og-ant-circle", "ant", "Walk to the goal along a ring-shaped corridor around a central block.",
     "ant/circle"),
    ("og-ant-spiral", "ant", "Walk to the goal through the winding corridors of a spiral maze.",
     "ant/spiral"),
]  # fmt: skip
HELDOUT_TASKS = [
    ("og-point-var1", "point", "Reach the goal in an unseen maze of short walls with gaps in its outer wall.",
     "point/var1"),
    ("og-point-var2", "point", "Reach the goal in an unseen maze of open rooms with gaps in its outer wall.",
     "point/var2"),
]  # fmt: skip
# per kind of env: obs_dim, action_dim, episode length (agent steps), action repeat
KIND_SIZES = {"online-ant": (29, 8, 1000, 1), "online-antball": (42, 8, 200, 1), "point": (9, 2, 100, 4),
              "ant": (36, 8, 200, 2)}  # fmt: skip
OG_ANT_DISCOUNT, OG_ANT_SCORE_RANGE = 0.99, (0.0, 250.0)  # tasks.json; MMBench's "clip(R, 0, 250) / 250"

# MMBench's added maze layouts (rows i, columns j; '#' wall block, '.' free cell), 4 m cells like ogbench's
MAZE_LAYOUTS = {
    "bottleneck": [
        "########",
        "#..##..#",
        "#..##..#",
        "#......#",
        "#......#",
        "#..##..#",
        "#..##..#",
        "########",
    ],
    "circle": [
        "########",
        "##....##",
        "#..##..#",
        "#.####.#",
        "#.####.#",
        "#..##..#",
        "##....##",
        "########",
    ],
    "spiral": [
        "########",
        "#......#",
        "#.#.##.#",
        "#.#....#",
        "#....#.#",
        "#.##.#.#",
        "#......#",
        "########",
    ],
    "var1": [
        "####..##",
        "##....##",
        "#.......",
        "#.##.#..",
        "..#..#.#",
        "#.......",
        "##....##",
        "##.#####",
    ],
    "var2": [
        "..##..##",
        "#......#",
        "#..##...",
        "#......#",
        ".......#",
        "...##...",
        "#..#...#",
        "##.#..##",
    ],
}
# the cells (i, j) where the tasks of MMBench's added mazes start and end, in its order (task ids follow it)
_CORNERS = [(1, 1), (1, 2), (2, 1), (2, 2), (5, 5), (5, 6), (6, 5), (6, 6), (1, 5), (2, 5), (1, 6), (2, 6),
            (5, 1), (6, 1), (5, 2), (6, 2), (3, 3), (3, 4), (4, 3), (4, 4)]  # fmt: skip
_RING = [(2, 1), (1, 2), (2, 2), (3, 1), (1, 3), (4, 1), (5, 1), (5, 2), (6, 2), (6, 3), (6, 4), (6, 5),
         (5, 5), (5, 6), (4, 6), (1, 4), (1, 5), (2, 5), (2, 6), (3, 6)]  # fmt: skip
_SPIRAL = [(1, 1), (1, 2), (2, 1), (1, 6), (2, 6), (1, 5), (6, 1), (6, 2), (5, 1), (6, 6), (5, 6), (6, 5),
           (3, 3), (3, 4), (4, 3), (4, 4)]  # fmt: skip
TASK_CELLS = {"bottleneck": _CORNERS, "var2": _CORNERS, "circle": _RING, "var1": _RING, "spiral": _SPIRAL}
# MMBench's medium-maze tasks: ogbench's five (task 3's goal and task 4's start moved) plus five of its own
MEDIUM_TASKS = [
    ((1, 1), (6, 6)), ((6, 1), (1, 6)), ((5, 3), (2, 4)), ((2, 2), (6, 1)), ((2, 6), (1, 1)),
    ((2, 1), (4, 5)), ((6, 5), (4, 6)), ((2, 2), (4, 4)), ((6, 1), (2, 1)), ((6, 3), (3, 3)),
]  # fmt: skip
POINT_VEL_PENALTY, ANT_VEL_PENALTY = 0.025, 0.001
SCALE = 20.0  # MMBench divides maze observations and the distance/velocity cost by 20
ANTBALL_GOAL_RANGE = 3.0  # MMBench redraws og-antball's goal in [-3, 3]^2 (ogbench's own: [-12, 12]^2)


def maze_tasks(maze: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """MMBench's (start cell, goal cell) list of a maze, in its order (reset draws an index into it)."""
    if maze == "arena":  # the 3 x 3 inner cells, start and goal at least two cells apart
        inner = [(i, j) for i in range(2, 5) for j in range(2, 5)]
        return [(a, b) for a in inner for b in inner if abs(a[0] - b[0]) + abs(a[1] - b[1]) >= 2]
    if maze == "medium":
        return list(MEDIUM_TASKS)
    cells = TASK_CELLS[maze]
    return [(a, b) for a in cells for b in cells if abs(a[0] - b[0]) + abs(a[1] - b[1]) >= 3]


def specs() -> list[TaskSpec]:
    out = []
    for suite, rows in ((SUITE, TASKS), (HELDOUT, HELDOUT_TASKS)):
        for name, body, goal, native_id in rows:
            obs_dim, action_dim, length, repeat = KIND_SIZES[native_id.split("/")[0]]
            og_ant = native_id == "online-ant"  # the one task without success: scored by its return
            out.append(
                TaskSpec(
                    name,
                    suite,
                    BODIES[body],
                    goal,
                    obs_dim,
                    action_dim,
                    length,
                    repeat,
                    OG_ANT_DISCOUNT if og_ant else heuristic_discount(length),
                    OG_ANT_SCORE_RANGE if og_ant else None,
                    native_id,
                    has_success=not og_ant,
                )
            )
    return out


@functools.cache
def _stock_maze_class(loco: str):
    """ogbench's maze env class for `loco` (made inside a factory there: one small instance hands it over)."""
    from ogbench.locomaze.maze import make_maze_env

    probe = make_maze_env(loco, "maze", maze_type="arena")
    _forget_temporary_xml(probe)
    return type(probe)


@functools.cache
def _added_layout_class(loco: str, maze: str):
    """ogbench's maze env, built with one of MMBench's added layouts instead of its own."""
    layout = np.array([[1 if c == "#" else 0 for c in row] for row in MAZE_LAYOUTS[maze]])

    class AddedLayoutMaze(_stock_maze_class(loco)):
        def update_tree(self, tree):
            # built as ogbench's arena (the same 8 x 8 size); our walls replace its map before ogbench writes
            # the wall blocks and the floor into the MJCF
            self.maze_map, self._maze_type = layout.copy(), maze
            super().update_tree(tree)

        def set_tasks(self):
            self.task_infos = []  # ogbench has no tasks for this layout; `_build` sets MMBench's

    return AddedLayoutMaze


@functools.cache
def _antball_class():
    import mujoco
    from ogbench.online_locomotion.ant_ball import AntBallEnv

    class AntBallWithoutRendering(AntBallEnv):
        def render(self):
            # the constructor renders once only to aim its camera: give it a bare camera, not a GL viewer
            if self.mujoco_renderer.viewer is None:
                self.mujoco_renderer.viewer = types.SimpleNamespace(cam=mujoco.MjvCamera())

    return AntBallWithoutRendering


def _forget_temporary_xml(env) -> None:
    """ogbench writes each maze (and the ant-ball scene) to a temporary MJCF file and never deletes it; the
    model is compiled by now, so the file can go."""
    path = env.unwrapped.fullpath
    if os.path.dirname(path) == tempfile.gettempdir() and path.endswith(".xml"):
        os.remove(path)


def _build(native_id: str):
    if native_id == "online-ant":
        from ogbench.online_locomotion.ant import AntEnv
        from ogbench.online_locomotion.wrappers import GymXYWrapper

        return GymXYWrapper(AntEnv(), resample_interval=100)
    if native_id == "online-antball":
        env = _antball_class()()
        _forget_temporary_xml(env)
        return env
    from ogbench.locomaze.maze import make_maze_env

    loco, maze = native_id.split("/")
    if maze in MAZE_LAYOUTS:
        env = _added_layout_class(loco, maze)(maze_type="arena")
    else:
        env = make_maze_env(loco, "maze", maze_type=maze)
    _forget_temporary_xml(env)
    env.task_infos = [
        {"task_name": f"task{k + 1}", "init_ij": start, "init_xy": env.ij_to_xy(start), "goal_ij": goal,
         "goal_xy": env.ij_to_xy(goal)}
        for k, (start, goal) in enumerate(maze_tasks(maze))
    ]  # fmt: skip
    env.num_tasks = len(env.task_infos)
    return env


class Backend:
    """One OGBench task under MMBench's wrapper rules, global-RNG draws taken from a per-env RandomState."""

    def __init__(self, spec: TaskSpec, seed: int):
        require("ogbench", PIP)
        self.kind = spec.native_id.split("/")[0]  # online-ant, online-antball, point or ant
        self.repeat, self.seed = spec.action_repeat, seed
        self.rng = np.random.RandomState(seed)
        with global_rng_from(self.rng):  # og-ant and og-antball reset once while being built
            self.env = _build(spec.native_id)
        self.inner = self.env.unwrapped
        self.frames = None  # made on the first render() only

    def reset(self, seed: int | None) -> np.ndarray:
        seed = self.seed if seed is None else seed  # the first reset of a new env uses the construction seed
        if seed is not None:
            self.rng = np.random.RandomState(seed)
            # the random actions of the settling steps that ogbench takes inside each maze reset
            if self.kind in ("point", "ant"):
                self.inner.action_space.seed(seed)
        self.seed = None
        with global_rng_from(self.rng):
            obs, info = self.env.reset(seed=seed)
            if self.kind == "online-antball":  # MMBench moves the goal nearer the ant after ogbench's reset
                self.inner.set_goal(np.random.uniform(-ANTBALL_GOAL_RANGE, ANTBALL_GOAL_RANGE, size=2))
                obs = self.inner._get_obs()
        return self._observation(obs, info)

    def _observation(self, obs: np.ndarray, info: dict) -> np.ndarray:
        if self.kind == "point":
            xy, goal = self.inner.get_xy(), self.inner.get_oracle_rep()
            velocity = xy - info.get("prev_qpos", xy)
            obs = np.concatenate([xy, velocity, goal, xy - goal, [np.linalg.norm(xy - goal)]]) / SCALE
        elif self.kind == "ant":
            xy, goal = self.inner.get_xy(), self.inner.get_oracle_rep()
            obs = np.concatenate([obs, xy, goal, xy - goal, [np.linalg.norm(xy - goal)]]) / SCALE
        return obs.astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, float]:
        # MMBench's trainer hands its envs float32 actions, and the point env scales them in float32
        action, reward = action.astype(np.float32), 0.0
        # only og-ant draws from the global RNG while stepping (a new direction every 100 steps); swapping the
        # RNG state costs more than a point-maze step, so the other tasks skip it
        with global_rng_from(self.rng) if self.kind == "online-ant" else nullcontext():
            for _ in range(self.repeat):
                obs, sub_reward, _, _, info = self.env.step(action)
                reward += sub_reward
        if self.kind in ("point", "ant"):  # MMBench's dense goal reward replaces ogbench's sparse one
            xy, goal = info["xy"], self.inner.get_oracle_rep()
            success = float(np.linalg.norm(self.inner.get_xy() - goal) <= self.inner._goal_tol)
            if self.kind == "point":
                velocity_penalty = POINT_VEL_PENALTY * np.linalg.norm(xy - info["prev_qpos"])
            else:
                velocity_penalty = ANT_VEL_PENALTY * np.linalg.norm(info["qvel"])
            distance = 0.5 * np.abs(xy - goal).sum() + 0.5 * np.linalg.norm(xy - goal)
            reward = success - (distance + velocity_penalty) / SCALE
        else:
            success = float(info.get("success", 0.0))
        return self._observation(obs, info), float(reward), success

    def render(self, size: int = 224) -> np.ndarray:
        """A (size, size, 3) uint8 frame from MMBench's view (nicklashansen/newt `tdmpc2/envs/ogbench.py`, which
        builds the env with `render_mode="rgb_array"` at 224 x 224): the mazes' own top-down camera of ogbench
        (`custom_camera`: above the maze centre, elevation -90); og-ant the model's "track" camera (gymnasium
        0.29.1's choice, see `mujoco_track_camera`); og-antball ogbench's top-down free camera above the origin
        with MMBench's distance of 8 (ogbench's own: 30)."""
        if self.frames is None:
            from suites import CameraFrames, GymMujocoFrames, mujoco_track_camera

            if self.kind in ("point", "ant"):
                self.frames = CameraFrames(self.inner.model, self.inner.data, self.inner.custom_camera)
            elif self.kind == "online-ant":
                self.frames = GymMujocoFrames(self.inner, camera=mujoco_track_camera(self.inner.model))
            else:
                view = {"lookat": (0.0, 0.0), "distance": 8.0, "elevation": -90.0}
                self.frames = GymMujocoFrames(self.inner, camera=-1, free_camera=view)
        return self.frames(size)

    def close(self) -> None:
        if self.frames is not None:
            self.frames.close()
