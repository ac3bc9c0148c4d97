"""MMBench's pygame games ("MiniArcade", nicklashansen/newt `tdmpc2/envs/pygame.py` and `tasks/pygame/*.py`),
re-created from the reference's facts in this package: one module per game, on the shared `Game` base
(`suites/pygame/base.py`, which also tells how to add a game).

- Observation: each game's own state vector (float32, 3 to 55 entries), never pixels.
- Action: the game's own box, [-1, 1]^A, A = 1 or 2, passed on unchanged (as float32, as MMBench's trainer does).
- Episodes: the game's fixed length (200 or 500 agent steps), action repeat 1; MMBench forces `terminated=False`,
  so a lost game keeps stepping to the time limit.
- Score: clip((R - lo) / (hi - lo), 0, 1) with MMBench's per-game (lo, hi) below; point-maze: score = success flag
  of the step (agent inside the goal), the only games with a success notion. Discount: MMBench's heuristic of the
  episode length (tasks.json gives none).
- Seeding: `reset(seed)` re-creates the game's generator as gymnasium does; what coinrun and spaceship take from
  numpy's global RNG in MMBench comes from a per-game RandomState seeded the same way.

Held-out tasks (suite `pygame-heldout`, not in `soup`): MMBench's tasks.json lists point-maze var4-var8 and reacher
easy/hard/var1/var2, but its code (75def92) builds only point-maze-var4 and reacher-easy/-hard. The other five are
this project's definitions (deliberate, documented in their modules): point-maze-var5 uses the one maze template
no named variant uses, var6 draws a template per episode (the reference class's `grid_id=None` path), var7 and
var8 are the transposes of the var5 and var2 mazes; reacher-var1/-var2 move the arm's 0.22 m reach
towards the shoulder link (0.13 m + 0.09 m) or the forearm (0.09 m + 0.13 m), the reference class's two link-length
parameters.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np

from suites import NotAvailableError, TaskSpec, heuristic_discount
from suites.pygame.base import import_pygame

SUITE = "pygame"
HELDOUT = "pygame-heldout"

BODIES = {
    "cowboy": "A side-scrolling cowboy who runs on his own and has one action, a jump.",
    "coinrun": "A side-scrolling runner who moves on his own and has one action, a jump.",
    "spaceship": "A spaceship in a side-scrolling field that thrusts up, down, forward and back.",
    "pong": "A Pong paddle on the left edge of the court that moves up and down.",
    "bird-attack": "A shooter at the bottom of the screen that moves left and right and fires upwards.",
    "highway": "A car on a multi-lane highway that steers across lanes and speeds up or slows down.",
    "landing": "A helicopter above the sea that moves horizontally and vertically.",
    "air-hockey": "An air-hockey mallet in its half of the table that moves in two dimensions.",
    "rocket-collect": "A rocket in open space with a main engine and a side thruster.",
    "chase-evade": "A round player in a walled arena that moves in two dimensions.",
    "coconut-dodge": "A character on a beach that walks left and right.",
    "cartpole": "A cart on a rail in a mine with a pole hinged on top, pushed left or right by one force.",
    "point-maze": "A point mass in a five-by-five grid maze, commanded by a two-dimensional velocity.",
    "reacher": "A planar two-link arm seen from above, driven by a torque on each of its two joints.",
}

# (name, native_id = "<game module>.<class>", body, goal, obs_dim, action_dim, episode_length, score range or None
# for "score = success flag of the step"); training tasks in MMBench's TASK_SET order, then the held-out tasks in
# the order of its tasks.json. Score ranges from PygameWrapper._extract_info.
TRAINING = [
    ("pygame-cowboy", "cowboy.Cowboy", "cowboy", "Jump over the obstacles that come along for as long as possible.", 3, 1, 500, (0, 500)),
    ("pygame-coinrun", "coinrun.CoinRun", "coinrun", "Jump to collect as many coins as possible.", 12, 1, 500, (0, 50)),
    ("pygame-spaceship", "spaceship.Spaceship", "spaceship", "Collect the coins and steer clear of the asteroids.", 14, 2, 500, (0, 60)),
    ("pygame-pong", "pong.Pong", "pong", "Get the ball past the computer's paddle more often than it gets past yours.", 6, 1, 500, (-3, 3)),
    ("pygame-bird-attack", "bird_attack.BirdAttack", "bird-attack", "Shoot down all of the attacking birds.", 55, 2, 500, (0, 16)),
    ("pygame-highway", "highway.Highway", "highway", "Drive on without hitting the other vehicles.", 24, 2, 500, (0, 10)),
    ("pygame-landing", "landing.Landing", "landing", "Set the helicopter down on the deck of the moving ship.", 7, 2, 200, (0, 200)),
    ("pygame-air-hockey", "air_hockey.AirHockey", "air-hockey", "Hit the puck into the opponent's goal.", 12, 2, 500, (0, 10)),
    ("pygame-rocket-collect", "rocket_collect.RocketCollect", "rocket-collect", "Fly through the coins while avoiding the asteroids.", 21, 2, 500, (0, 25)),
    ("pygame-chase-evade", "chase_evade.ChaseEvade", "chase-evade", "Catch the opponent when chasing and escape it when being chased.", 15, 2, 500, (-50, 50)),
    ("pygame-coconut-dodge", "coconut_dodge.CoconutDodge", "coconut-dodge", "Stay out of the way of the falling coconuts.", 29, 1, 500, (-15, 0)),
    ("pygame-cartpole-balance", "cartpole.Balance", "cartpole", "Keep the pole upright, starting from upright.", 4, 1, 500, (0, 500)),
    ("pygame-cartpole-swingup", "cartpole.Swingup", "cartpole", "Swing the hanging pole up and keep it upright.", 4, 1, 500, (0, 500)),
    ("pygame-cartpole-balance-sparse", "cartpole.BalanceSparse", "cartpole", "Keep the pole within a narrow upright band, starting from upright.", 4, 1, 500, (0, 500)),
    ("pygame-cartpole-swingup-sparse", "cartpole.SwingupSparse", "cartpole", "Swing the hanging pole up into a narrow upright band and hold it there.", 4, 1, 500, (0, 500)),
    ("pygame-cartpole-tremor", "cartpole.Tremor", "cartpole", "Keep the pole upright while tremors shake the mine.", 4, 1, 500, (0, 500)),
    ("pygame-point-maze-var1", "point_maze.Var1", "point-maze", "Reach the goal disc in maze layout 1.", 44, 2, 200, None),
    ("pygame-point-maze-var2", "point_maze.Var2", "point-maze", "Reach the goal disc in maze layout 2.", 44, 2, 200, None),
    ("pygame-point-maze-var3", "point_maze.Var3", "point-maze", "Reach the goal disc through the U-shaped maze.", 44, 2, 200, None),
]  # fmt: skip
HELDOUT_TASKS = [
    ("pygame-point-maze-var4", "point_maze.Var4", "point-maze", "Reach the goal disc through the diamond-shaped maze.", 44, 2, 200, None),
    ("pygame-point-maze-var5", "point_maze.Var5", "point-maze", "Reach the goal disc in maze layout 5.", 44, 2, 200, None),
    ("pygame-point-maze-var6", "point_maze.Var6", "point-maze", "Reach the goal disc in a maze layout drawn anew every episode.", 44, 2, 200, None),
    ("pygame-point-maze-var7", "point_maze.Var7", "point-maze", "Reach the goal disc in maze layout 5 turned rows into columns.", 44, 2, 200, None),
    ("pygame-point-maze-var8", "point_maze.Var8", "point-maze", "Reach the goal disc in maze layout 2 turned rows into columns.", 44, 2, 200, None),
    ("pygame-reacher-easy", "reacher.Easy", "reacher", "Hold the fingertip on the large target.", 6, 2, 200, (0, 200)),
    ("pygame-reacher-hard", "reacher.Hard", "reacher", "Hold the fingertip on the small target.", 6, 2, 200, (0, 200)),
    ("pygame-reacher-var1", "reacher.Var1", "reacher", "Hold the fingertip on the target with a long upper and a short lower link.", 6, 2, 200, (0, 200)),
    ("pygame-reacher-var2", "reacher.Var2", "reacher", "Hold the fingertip on the target with a short upper and a long lower link.", 6, 2, 200, (0, 200)),
]  # fmt: skip
ACTION_REPEAT = 1


def specs() -> list[TaskSpec]:
    return [
        TaskSpec(
            name,
            suite,
            BODIES[body],
            goal,
            obs_dim,
            action_dim,
            length,
            ACTION_REPEAT,
            heuristic_discount(length),
            None if score is None else (float(score[0]), float(score[1])),
            native_id,
            has_success=score is None,  # only the point mazes define success, and score it
        )  # fmt: skip
        for suite, rows in ((SUITE, TRAINING), (HELDOUT, HELDOUT_TASKS))
        for name, native_id, body, goal, obs_dim, action_dim, length, score in rows
    ]


def game_class(spec: TaskSpec) -> type:
    """The game class of a task, imported on demand: a game not built yet fails for its own tasks only."""
    module_name, class_name = spec.native_id.split(".")
    try:
        module = importlib.import_module(f"suites.pygame.{module_name}")
    except ModuleNotFoundError as exc:
        if exc.name != f"suites.pygame.{module_name}":
            raise
        raise NotAvailableError(
            f"{spec.name}: game not built yet (suites/pygame/{module_name}.py is missing); built pygame games: "
            f"{', '.join(built_games()) or 'none'}"
        ) from None
    return getattr(module, class_name)


def built_games() -> list[str]:
    """The game modules present in this package."""
    here = Path(__file__).resolve().parent
    return sorted(p.stem for p in here.glob("*.py") if p.stem not in ("__init__", "base"))


class Backend:
    """One pygame game: its state vector is the observation; frames are drawn only when `render()` asks."""

    def __init__(self, spec: TaskSpec, seed: int):
        import_pygame()  # the domain's package: every game draws with it (and a missing one fails here, once)
        self.game = game_class(spec)(seed)
        assert (self.game.obs_dim, self.game.action_dim) == (spec.obs_dim, spec.action_dim), spec.name
        self.seed = seed

    def reset(self, seed: int | None) -> np.ndarray:
        obs = self.game.reset(self.seed if seed is None else seed)
        self.seed = None  # only the first reset is seeded by the construction seed
        return obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, float]:
        return self.game.step(action)

    def render(self, size: int = 224) -> np.ndarray:
        """A (size, size, 3) uint8 frame of the current state (headless): the game's 224 x 224 canvas, the frame
        MMBench renders (nicklashansen/newt `tdmpc2/envs/pygame.py`), resized when another size is asked for."""
        from suites import resize_frame

        return resize_frame(self.game.render(), size)
