"""Point maze (MMBench `pygame-point-maze-var*`): a disc of radius 6 px steered by a velocity command through a
5 x 5 grid of wall cells to a goal disc, with one free "wind" cell that pushes it one way.

Facts (MMBench `tasks/pygame/point_maze.py`): the 184 px play area is split into 36.8 px cells (rounded to whole
pixels as pygame.Rect does); velocity = action * 5 px/step in float32, plus 2 px/step along the wind while the
disc's centre is in the wind cell; the move is axis-separated (x first, then y), each clamped to the area and
cancelled if the disc would overlap a wall cell (walls tested as cells grown by the radius, at integer pixels).
Start: the wind cell uniformly among the free cells and its direction (up, right, down, left); the disc uniformly
in the free space (up to 4000 tries, else the centre); the goal likewise at 0.2-0.7 area sizes from the disc.
Reward per step: 1 - min(distance / 184, 1); success (and MMBench's score): the discs touch (distance <= 12 px).
Observation (44): disc and goal positions / 224, velocity / 5, the 25 grid cells (1 wall, 0 free, -1 wind), the
wind direction one-hot, (goal - disc) / 184 and its length, inside-goal and inside-wind flags, the wind push here
(/5), and the disc's grid row and column / 4.

Layouts: MMBench's variants 1-4 use its templates 1-4 (var4 is held out). Variants 5-8 are listed in MMBench's
tasks.json but not built by its code; here (this project's own definitions) var5 uses template 0, the one template
no named variant uses, var6 draws one of the five templates per episode (the reference class's `grid_id=None`
path, one extra draw before the wind cell), and var7 and var8 are the transposes (rows as columns) of the var5
and var2 layouts, which differ from every template in at least 12 of the 25 cells.
The goal's glow flicker, drawn by MMBench's frames from the game's generator, uses `render_rng` here.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from suites.pygame.base import (
    AREA_SIZE,
    AREA_X,
    AREA_Y,
    HEIGHT,
    WIDTH,
    Game,
    import_pygame,
    rect_contains_point,
)

TEMPLATES = [
    np.array(rows, dtype=np.int32)
    for rows in (
        [[0, 1, 1, 0, 1], [0, 0, 1, 0, 0], [1, 0, 0, 0, 1], [1, 1, 0, 0, 0], [1, 0, 0, 1, 0]],
        [[1, 0, 1, 1, 0], [0, 0, 1, 0, 0], [1, 0, 0, 0, 1], [0, 0, 1, 0, 0], [0, 1, 1, 0, 1]],
        [[0, 1, 1, 0, 0], [0, 0, 0, 0, 1], [0, 1, 1, 0, 0], [0, 0, 1, 1, 0], [1, 0, 0, 0, 0]],
        [[0, 1, 1, 1, 0], [0, 0, 1, 0, 0], [0, 0, 1, 0, 0], [1, 0, 0, 0, 1], [1, 1, 1, 1, 1]],  # U shape
        [[1, 1, 0, 1, 1], [1, 0, 0, 0, 1], [0, 0, 0, 0, 0], [1, 0, 0, 0, 1], [1, 1, 0, 1, 1]],  # diamond
    )
]
CELLS = 5
RADIUS = 6  # disc and goal
SPEED, WIND = 5.0, 2.0  # px per step
WIND_STEP = ((0, -1), (1, 0), (0, 1), (-1, 0))  # up, right, down, left in screen coordinates (y down)
GOAL_MIN, GOAL_MAX = 0.2 * AREA_SIZE, 0.7 * AREA_SIZE


def cell_rect(i: int, j: int) -> tuple[int, int, int, int]:
    size = AREA_SIZE / CELLS
    return round(AREA_X + j * size), round(AREA_Y + i * size), round(size), round(size)


class PointMaze(Game):
    obs_dim, action_dim = 44, 2
    layout: int | None = None  # template index; None draws one per episode
    transposed = False

    def new_episode(self) -> None:
        rng = self.np_random
        grid = TEMPLATES[self.layout if self.layout is not None else rng.integers(0, len(TEMPLATES))]
        self.grid = grid.T.copy() if self.transposed else grid.copy()
        # walls grown by the disc radius: a centre inside one of them overlaps the wall
        self.walls = [cell_rect(i, j) for i in range(CELLS) for j in range(CELLS) if self.grid[i, j] == 1]
        self.grown_walls = [
            (x - RADIUS, y - RADIUS, w + 2 * RADIUS, h + 2 * RADIUS) for x, y, w, h in self.walls
        ]
        free = np.argwhere(self.grid == 0)
        self.wind_cell = tuple(int(v) for v in free[int(rng.integers(0, len(free)))])
        self.wind_rect = cell_rect(*self.wind_cell)
        self.wind_dir = int(rng.integers(0, 4))
        self.ax, self.ay = self.sample_free()
        self.vx = self.vy = 0.0
        self.gx, self.gy = self.sample_free(near=(self.ax, self.ay))
        self.glow_phase = float(rng.uniform(0.0, 2.0 * np.pi))
        self.trail = deque([(self.ax, self.ay)], maxlen=24)

    def sample_free(self, near: tuple[float, float] | None = None) -> tuple[float, float]:
        """A uniform point whose disc misses the walls (and, with `near`, at 0.2-0.7 area sizes from it)."""
        lo, hi = AREA_X + RADIUS + 2, AREA_X + AREA_SIZE - RADIUS - 2
        for _ in range(4000):
            x, y = self.np_random.uniform(lo, hi), self.np_random.uniform(lo, hi)
            if self.hits_wall(x, y):
                continue
            if near is not None and not GOAL_MIN <= np.hypot(x - near[0], y - near[1]) <= GOAL_MAX:
                continue
            return x, y
        return AREA_X + AREA_SIZE / 2, AREA_Y + AREA_SIZE / 2

    def hits_wall(self, x: float, y: float) -> bool:
        return any(rect_contains_point(wall, int(x), int(y)) for wall in self.grown_walls)

    def in_wind(self, x: float, y: float) -> bool:
        return rect_contains_point(self.wind_rect, int(x), int(y))

    def inside_goal(self) -> bool:
        return bool(np.hypot(self.ax - self.gx, self.ay - self.gy) <= 2 * RADIUS)

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        vx, vy = np.clip(action, -1.0, 1.0) * SPEED  # float32, as MMBench computes it
        if self.in_wind(self.ax, self.ay):
            dx, dy = WIND_STEP[self.wind_dir]
            vx, vy = (vx + dx * WIND, vy) if dx else (vx, vy + dy * WIND)
        self.vx, self.vy = float(vx), float(vy)
        lo, hi = AREA_X + RADIUS + 1, AREA_X + AREA_SIZE - RADIUS - 1
        x = np.clip(self.ax + self.vx, lo, hi)
        if not self.hits_wall(x, np.clip(self.ay, lo, hi)):
            self.ax = x
        y = np.clip(self.ay + self.vy, lo, hi)
        if not self.hits_wall(self.ax, y):
            self.ay = y
        self.trail.append((self.ax, self.ay))
        distance = np.clip(np.hypot(self.ax - self.gx, self.ay - self.gy) / AREA_SIZE, 0, 1)
        return float(1 - distance), float(self.inside_goal())

    def observation(self) -> np.ndarray:
        grid = self.grid.astype(np.float32)
        grid[self.wind_cell] = -1.0
        direction = np.zeros(4, dtype=np.float32)
        direction[self.wind_dir] = 1.0
        dx, dy = (self.gx - self.ax) / AREA_SIZE, (self.gy - self.ay) / AREA_SIZE
        push = WIND_STEP[self.wind_dir] if self.in_wind(self.ax, self.ay) else (0, 0)
        push_x, push_y = WIND / SPEED * push[0], WIND / SPEED * push[1]
        row = int(np.clip(np.floor(CELLS * ((self.ay - AREA_Y) / AREA_SIZE)), 0, CELLS - 1))
        col = int(np.clip(np.floor(CELLS * ((self.ax - AREA_X) / AREA_SIZE)), 0, CELLS - 1))
        return np.concatenate([
            np.array([self.ax / WIDTH, self.ay / HEIGHT, self.gx / WIDTH, self.gy / HEIGHT, self.vx / SPEED,
                      self.vy / SPEED], dtype=np.float32),
            grid.ravel(),
            direction,
            np.array([dx, dy, np.hypot(dx, dy), self.inside_goal(), float(push != (0, 0)), push_x, push_y],
                     dtype=np.float32),
            np.array([row / 4.0, col / 4.0], dtype=np.float32),
        ])  # fmt: skip

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw(self, surface) -> None:
        pygame = import_pygame()
        surface.fill((6, 8, 10))
        for k in range(AREA_SIZE):  # the floor darkens towards the bottom
            t = k / (AREA_SIZE - 1)
            color = (int(20 + 10 * (1 - t)), int(28 + 8 * (1 - t)), int(36 + 6 * (1 - t)))
            pygame.draw.line(surface, color, (AREA_X, AREA_Y + k), (AREA_X + AREA_SIZE - 1, AREA_Y + k))
        pygame.draw.rect(surface, (180, 180, 190), (AREA_X, AREA_Y, AREA_SIZE, AREA_SIZE), 2)
        wx, wy, ww, wh = self.wind_rect
        layer = pygame.Surface((ww, wh), pygame.SRCALPHA)
        layer.fill((90, 150, 210, 55))
        dx, dy = WIND_STEP[self.wind_dir]
        shift = (self.steps * 1.2) % 16  # the arrows drift along the wind
        for k in (-1, 0, 1):
            cx, cy = (
                ww / 2 + dx * (shift - 8) + (k * 12 if dy else 0),
                wh / 2 + dy * (shift - 8) + (k * 12 if dx else 0),
            )
            tip = (cx + 5 * dx, cy + 5 * dy)
            side = (-dy * 5, dx * 5)
            back = (cx - 4 * dx, cy - 4 * dy)
            points = [tip, (back[0] + side[0], back[1] + side[1]), (back[0] - side[0], back[1] - side[1])]
            pygame.draw.polygon(layer, (120, 230, 255, 150), [(int(px), int(py)) for px, py in points])
        surface.blit(layer, (wx, wy))
        glow = 1.0 + 0.08 * math.sin(2 * math.pi * self.steps / 40 + self.glow_phase)
        glow = min(1.15, max(0.85, glow + float(self.render_rng.normal(0.0, 0.02))))
        reach = int(round((RADIUS + 32) * glow))
        halo = pygame.Surface((2 * reach, 2 * reach), pygame.SRCALPHA)
        for r in range(reach, 0, -2):
            t = r / reach
            alpha = int(int(95 * glow) * (1.0 - t) ** 2.2)
            if alpha > 0:
                color = (int(90 - 30 * t), int(235 - 45 * t), int(150 - 30 * t), alpha)
                pygame.draw.circle(halo, color, (reach, reach), r)
        surface.blit(halo, (int(self.gx) - reach, int(self.gy) - reach))
        pygame.draw.circle(surface, (80, 220, 120), (int(self.gx), int(self.gy)), RADIUS)
        layer = pygame.Surface((WIDTH, HEIGHT), pygame.SRCALPHA)
        for k, (x, y) in enumerate(self.trail):
            fade = k / max(1, len(self.trail) - 1)
            pygame.draw.circle(
                layer,
                (255, 140, 0, int(20 + 220 * fade) // 3),
                (int(x), int(y)),
                max(2, int(RADIUS * (0.6 + 0.4 * fade))),
            )
        surface.blit(layer, (0, 0))
        for x, y, w, h in self.walls:
            pygame.draw.rect(surface, (30, 30, 35), (x + 1, y + 1, w, h), border_radius=4)
            pygame.draw.rect(surface, (180, 180, 190), (x, y, w, h), border_radius=4)
            pygame.draw.rect(surface, (120, 120, 130), (x, y, w, h), width=1, border_radius=4)
        pygame.draw.circle(surface, (255, 180, 80), (int(self.ax), int(self.ay)), RADIUS)
        pygame.draw.circle(surface, (255, 120, 0), (int(self.ax), int(self.ay)), RADIUS, width=1)


class Var1(PointMaze):
    layout = 1


class Var2(PointMaze):
    layout = 2


class Var3(PointMaze):
    layout = 3


class Var4(PointMaze):
    layout = 4


class Var5(PointMaze):
    layout = 0


class Var6(PointMaze):
    layout = None


class Var7(PointMaze):
    layout, transposed = 0, True


class Var8(PointMaze):
    layout, transposed = 2, True
