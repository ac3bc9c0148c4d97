"""Spaceship (MMBench `pygame-spaceship`): a ship thrusting in two dimensions through a star field that
scrolls 12 px/step towards it, collecting coin trails and avoiding the asteroid that sometimes follows a
trail.

Facts (MMBench `tasks/pygame/spaceship.py`): ship 28 x 18 px starting at (40, 112) at rest; each step the
velocity gains action * 0.65 px/step, moves the ship, then decays by 0.95 (float32 throughout, as MMBench's
arithmetic on the float32 action runs), and the ship is kept on screen. A trail has 2-4 coins (`coinrun.py`:
radius 9, 27 px apart) entering 20-59 px right of the screen at y = 30..193, each next coin 18 px up or down
with probability 0.6 within y = 20..204. When no asteroid is on screen, a new trail brings one with
probability 0.5: up to five tries at x = the trail's start + (n + 2) coin steps + U(-30, 30), y = 40..183, the
first whose 36 px box overlaps no coin (none if all five do). Reward: +1 per coin whose integer box the ship's
overlaps, -2 on every step the ship's box overlaps the asteroid's; score = clip(R / 60, 0, 1). Observation
(14): ship position / 224, velocity / 10, the (x, y) / 224 of 4 coin slots ((-1, -1) when collected or empty),
the asteroid's (x, y) / 224 or (-1, -1).

Random draws: the trail's length, the asteroid's x offsets and the 50 stars (and a new star height whenever
one scrolls off) come from the game's generator; the trail's start and steps, the asteroid's chance, heights
and outline from numpy's global RNG in MMBench, here from the game's own stand-in for it
(`coinrun.GlobalRngGame`). MMBench's constructor plays one unseeded episode start (mirrored:
`reset_on_construction`) and its reset never clears the asteroid, so an asteroid spawned there flies on into
the first episode; one that is on screen when an episode ends also flies on into the next (`reset()`).
`reset(seed=s)` starts over as a game newly built with seed s, constructor episode included (MMBench never
seeds a reset), so that a seeded reset is reproducible. MMBench's frames draw the exhaust flame's flicker from
the game's generator; here it comes from `render_rng`, so a state rollout is the same whether or not frames
are drawn.
"""

from __future__ import annotations

import math

import numpy as np

from suites.pygame.base import HEIGHT, WIDTH, import_pygame, rects_overlap
from suites.pygame.coinrun import (
    COIN_R,
    COIN_STEP_X,
    GlobalRngGame,
    coin_box,
    coin_features,
    coin_trail,
    collect_coins,
    draw_coin,
    trail_gone,
)

SCROLL, THRUST, DAMPING = 12.0, 0.65, 0.95
SHIP_W, SHIP_H = 28, 18
START_X, START_Y = 40, HEIGHT // 2
MAX_COINS = 4
ASTEROID_R = 2 * COIN_R
ASTEROID_CORNERS = 10
STARS = 50


class Spaceship(GlobalRngGame):
    obs_dim, action_dim = 14, 2
    reset_on_construction = True

    def __init__(self, seed: int | None = None):
        self.asteroid = None  # [x, y, angle, outline radii]; outlives episodes (MMBench never clears it)
        self.hit = False  # the ship touches the asteroid (a red tint on the frame)
        super().__init__(seed)

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:  # a seeded reset starts over as a game newly built with that seed (MMBench's
            self.asteroid = None  # constructor episode included), so that it is reproducible on its own
            self.np_random, self.legacy_rng = np.random.default_rng(seed), np.random.RandomState(seed)
            self.new_episode()
        return super().reset(seed)

    def spawn_trail(self) -> None:
        n = self.np_random.integers(2, MAX_COINS + 1)
        rng = self.legacy_rng  # MMBench: numpy's global RNG
        start_x = WIDTH + rng.randint(20, 60)
        start_y = rng.randint(30, HEIGHT - 30)
        self.coins = coin_trail(rng, n, start_x, start_y, 20, HEIGHT - 20)
        if self.asteroid is None and rng.rand() < 0.5:
            for _ in range(5):
                x = start_x + (n + 2) * COIN_STEP_X + self.np_random.uniform(-30, 30)
                y = rng.randint(40, HEIGHT - 40)
                box = (int(x - ASTEROID_R), int(y - ASTEROID_R), 2 * ASTEROID_R, 2 * ASTEROID_R)
                if not any(rects_overlap(box, coin_box(cx, cy)) for cx, cy, _ in self.coins):
                    radii = ASTEROID_R * (0.7 + 0.6 * rng.rand(ASTEROID_CORNERS))
                    self.asteroid = [x, y, 0.0, radii]
                    break

    def new_episode(self) -> None:
        self.x, self.y = START_X, START_Y
        self.vx = self.vy = 0.0
        self.spawn_trail()
        self.stars = [
            [self.np_random.uniform(0, WIDTH), self.np_random.uniform(0, HEIGHT)] for _ in range(STARS)
        ]

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        action = np.clip(action, -1, 1)
        self.vx += action[0] * THRUST  # float32 from here on, as in MMBench
        self.vy += action[1] * THRUST
        self.x += self.vx
        self.y += self.vy
        self.vx *= DAMPING
        self.vy *= DAMPING
        self.x = np.clip(self.x, 0, WIDTH - SHIP_W)
        self.y = np.clip(self.y, 0, HEIGHT - SHIP_H)
        ship = (int(self.x), int(self.y), SHIP_W, SHIP_H)
        reward = 0.0
        if self.asteroid is not None:
            rock = self.asteroid
            rock[0] -= SCROLL
            rock[2] += 0.02  # it turns slowly
            if rock[0] < -ASTEROID_R:
                self.asteroid = None  # gone, but it still hits on this last step
            box = (int(rock[0] - ASTEROID_R), int(rock[1] - ASTEROID_R), 2 * ASTEROID_R, 2 * ASTEROID_R)
            self.hit = rects_overlap(ship, box)
            if self.hit:
                reward -= 2.0
        for coin in self.coins:
            coin[0] -= SCROLL
        for star in self.stars:
            star[0] -= SCROLL * 0.5
            if star[0] < 0:
                star[:] = [WIDTH, self.np_random.uniform(0, HEIGHT)]
        if trail_gone(self.coins):
            self.spawn_trail()
        reward += len(collect_coins(self.coins, ship))
        return reward, 0.0

    def observation(self) -> np.ndarray:
        rock = (
            [-1.0, -1.0] if self.asteroid is None else [self.asteroid[0] / WIDTH, self.asteroid[1] / HEIGHT]
        )
        ship = [self.x / WIDTH, self.y / HEIGHT, self.vx / 10.0, self.vy / 10.0]
        return np.array(ship + coin_features(self.coins, MAX_COINS) + rock, dtype=np.float32)

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw(self, surface) -> None:
        pygame = import_pygame()
        surface.fill((0, 0, 0))
        for x, y in self.stars:
            pygame.draw.circle(surface, (255, 255, 255), (int(x), int(y)), 1)
        x, y = int(self.x), int(self.y)
        speed = math.hypot(float(self.vx), float(self.vy))
        if speed > 0.1:  # exhaust flame, longer and wider with speed, flickering
            length = min(SHIP_W, SHIP_W / 2 + 4 * speed) * (1 + self.render_rng.uniform(-0.1, 0.1))
            width = (4 + 0.3 * speed) * (1 + self.render_rng.uniform(-0.1, 0.1))
            for color, f in (((255, 255, 120), 1.0), ((255, 200, 60), 0.7), ((255, 140, 0), 0.5)):
                mid, w = y + SHIP_H // 2, int(width * f)
                pygame.draw.polygon(surface, color, [(x - length * f, mid), (x, mid - w), (x, mid + w)])
        pygame.draw.polygon(
            surface, (180, 180, 255), [(x, y), (x, y + SHIP_H), (x + SHIP_W, y + SHIP_H // 2)]
        )
        pygame.draw.line(surface, (100, 100, 200), (x + 4, y - 2), (x + 4, y + SHIP_H + 2), 2)
        for cx, cy, live in self.coins:
            if live:
                draw_coin(surface, cx, cy)
        if self.asteroid is not None:
            ax, ay, turn, radii = self.asteroid
            corners = [
                (float(ax + math.cos(2 * math.pi * k / ASTEROID_CORNERS + turn) * r),
                 float(ay + math.sin(2 * math.pi * k / ASTEROID_CORNERS + turn) * r))
                for k, r in enumerate(radii)
            ]  # fmt: skip
            pygame.draw.polygon(surface, (100, 100, 100), corners)
            pygame.draw.polygon(surface, (60, 60, 60), corners, 2)
        if self.hit:
            tint = pygame.Surface((WIDTH, HEIGHT), pygame.SRCALPHA)
            tint.fill((220, 60, 60, 40))
            surface.blit(tint, (0, 0))
