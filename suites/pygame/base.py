"""Shared pieces of the pygame games: the `Game` base class (episode loop, seeding, headless rendering) and the
small geometry helpers several games need.

How to add a game
-----------------
1. Write `suites/pygame/<game>.py` with one class per task variant, subclassing `Game`:

       class Pong(Game):
           obs_dim, action_dim = 6, 1

           def new_episode(self) -> None: ...            # draw the initial state from self.np_random
           def advance(self, action) -> tuple[float, float]: ...   # one game step -> (reward, success)
           def observation(self) -> np.ndarray: ...      # float32 vector of length obs_dim
           def draw(self, surface) -> None: ...          # optional: paint the state on a pygame Surface

   Variants of one game are subclasses that change class attributes (a grid id, a target size, ...). State that
   outlives an episode (MMBench sets it only in its constructor) goes in `__init__`, before `super().__init__(seed)`.
2. Add its tasks to `TASKS` in `suites/pygame/__init__.py` with `native_id = "<game>.<ClassName>"`; the class is
   imported only when one of its tasks is built, so a missing or broken module fails for its tasks only.
3. Add the task to the fixture test (`tests/test_pygame.py` parametrises over the fixture's tasks already).

The episode loop is the package's: `reset(seed)` re-creates the generator when a seed is given, zeroes the step
counter, calls `new_episode()` and returns `observation()`; `step(action)` calls `advance()` once and counts the
step. Episode length, truncation, score and the [-1, 1] action clip are `envs.MMBenchEnv`'s, so a game neither
counts to its time limit nor terminates (MMBench forces `terminated=False` for every game).

Actions reach `advance` as float32 arrays, as MMBench's trainer hands them to its games, so that a game that
casts or multiplies them reproduces the reference's float32 arithmetic. Keep each quantity in the dtype the
reference computes it in (numpy 2 keeps float32 * python float in float32): the fixtures are compared to 1e-4.

Random numbers: `self.np_random` is a `numpy.random.Generator` made exactly as gymnasium's `reset(seed=s)` makes
it (`np.random.default_rng(s)`: PCG64 over SeedSequence(s)); draw from it in the reference's order, one call for
one call, with the same method (`uniform`, `integers`, `choice`, `random`, ...) and the same arguments, or the
stream shifts. A game whose reference draws from numpy's global RNG (`np.random.rand`, ...) draws those numbers,
in the same order, from its own `np.random.RandomState` seeded like `np_random` (see `coinrun.GlobalRngGame`):
the same numbers under MMBench's seeding, and the caller's global RNG is never touched. Draws the reference makes only while rendering (visual noise) stay in `draw` and use a separate
`self.render_rng`, so state rollouts never depend on whether frames are drawn (say so in the game's docstring if
the reference differs). A reference constructor that already plays one episode start (several call
`self.reset()` unseeded) is mirrored with `reset_on_construction = True`: the base then runs `new_episode()` once
at construction with `self.np_random = default_rng(seed)`, as MMBench's fixtures seed that lazily created
generator, so that state which the reference never clears carries over into the first episode.

Rendering: `render()` returns a (224, 224, 3) uint8 frame. pygame is imported only there (headless:
`SDL_VIDEODRIVER=dummy`, no audio, no window, no `pygame.init()` beyond fonts), onto one Surface per game made on
the first call. Pass Python ints or floats to pygame's draw calls (`float(x)`), never numpy scalars: two reference
games crash there. State rollouts never render. Geometry the state depends on (rectangle overlap tests) uses the
pure-Python helpers below, which follow pygame.Rect's integer semantics, so the state code needs no pygame.
"""

from __future__ import annotations

import os

import numpy as np

from suites import require

WIDTH = HEIGHT = 224  # every MMBench game draws a 224 x 224 canvas
AREA_SIZE = 184  # the square play area most games use, centred on the canvas
AREA_X = AREA_Y = (WIDTH - AREA_SIZE) // 2
PYGAME_PIP = "pygame-ce==2.5.8"


def import_pygame():
    """pygame, headless and quiet (no window, no audio, no banner on stdout), or one line naming the pip command."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    return require("pygame", PYGAME_PIP)


class Game:
    """One MMBench pygame task: subclass it and implement `new_episode`, `advance`, `observation` (and `draw`)."""

    obs_dim: int = 0
    action_dim: int = 0
    width, height = WIDTH, HEIGHT
    reset_on_construction = (
        False  # the reference constructor already starts an episode (see module docstring)
    )

    def __init__(self, seed: int | None = None):
        self.np_random = np.random.default_rng(seed)
        self.render_rng = np.random.default_rng(seed)  # visual-only noise; never touches the state's stream
        self.steps = 0
        self._surface = None
        if self.reset_on_construction:
            self.new_episode()

    # ---- to implement -----------------------------------------------------------------------------------------
    def new_episode(self) -> None:
        raise NotImplementedError

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        raise NotImplementedError

    def observation(self) -> np.ndarray:
        raise NotImplementedError

    def draw(self, surface) -> None:
        """Paints the current state; the default is a blank canvas."""
        surface.fill((0, 0, 0))

    # ---- the loop ---------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
            self.render_rng = np.random.default_rng(seed)
        self.steps = 0
        self.new_episode()
        return self.observation()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, float]:
        reward, success = self.advance(np.asarray(action, dtype=np.float32))
        self.steps += 1
        return self.observation(), float(reward), float(success)

    def render(self) -> np.ndarray:
        pygame = import_pygame()
        if self._surface is None:
            self._surface = pygame.Surface((self.width, self.height))
        self.draw(self._surface)
        return np.ascontiguousarray(pygame.surfarray.array3d(self._surface).transpose(1, 0, 2))


# ---- pygame.Rect semantics on plain integers (x, y, w, h) -----------------------------------------------------


def rect_contains_point(rect: tuple[int, int, int, int], px: int, py: int) -> bool:
    """pygame.Rect.collidepoint: the left and top edges are inside, the right and bottom edges are not."""
    x, y, w, h = rect
    return x <= px < x + w and y <= py < y + h


def rects_overlap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    """pygame.Rect.colliderect for rectangles of positive size: interiors intersect (touching edges do not)."""
    return a[0] < b[0] + b[2] and a[1] < b[1] + b[3] and a[0] + a[2] > b[0] and a[1] + a[3] > b[1]


def rect_inflate(rect: tuple[int, int, int, int], dx: int, dy: int) -> tuple[int, int, int, int]:
    """pygame.Rect.inflate: grows the size by (dx, dy) about the centre, the offset rounded as C integer division."""
    x, y, w, h = rect
    return x - int(dx / 2), y - int(dy / 2), w + dx, h + dy
