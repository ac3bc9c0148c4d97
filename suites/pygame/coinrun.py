"""CoinRun (MMBench `pygame-coinrun`): the cowboy's runner and jump (`cowboy.py`) in a meadow, jumping for
trails of coins that scroll towards her. Also holds the pieces `pygame-spaceship` shares (coin trails and the
stand-in for numpy's global RNG).

Facts (MMBench `tasks/pygame/coinrun.py`): runner, jump, gravity and 10 px/step scrolling as in cowboy, no
obstacles. A trail has 2-5 coins of radius 9, 27 px apart, entering 20-59 px right of the screen at one of
four heights 18-72 px above the lowest coin row (y = 173); each next coin steps 18 px up or down with
probability 0.6, kept within y = 83..173. A new trail comes when every coin is collected or 9 px past the left
edge. The runner collects a coin when her box overlaps the coin's integer box (reward +1 each); score =
clip(R / 50, 0, 1). Observation (12): height above the ground / 224 (<= 0), vertical speed / 10, then for each
of 5 slots the coin's (x, y) / 224, or (-1, -1) for a collected coin or an empty slot.

Random draws: the trail's length from the game's generator, its start and steps from numpy's global RNG in
MMBench, here from the game's own stand-in for it (`GlobalRngGame`, below: a `RandomState` seeded like the
game). The game's generator also draws the meadow (10 pebbles, 7 clouds, 8 grass tufts, 4 flowers) at the
episode start, their replacements when they scroll off, and 8 sparkles per collected coin, in MMBench's order:
the pebbles', clouds' and sparkles' draws shift the trails' lengths, so all of them are kept. MMBench's
constructor plays one unseeded episode start (mirrored: `reset_on_construction`), which advances the global
RNG's stream and leaves nothing else behind. MMBench's frames draw the grass blades from the game's generator;
here they come from `render_rng`, so a state rollout is the same whether or not frames are drawn.
"""

from __future__ import annotations

import math

import numpy as np

from suites.pygame.base import HEIGHT, WIDTH, Game, import_pygame, rects_overlap
from suites.pygame.cowboy import (
    GROUND_Y,
    RUNNER_H,
    RUNNER_W,
    RUNNER_X,
    SCROLL,
    STANDING_Y,
    draw_runner,
    draw_vertical_gradient,
    jump_and_fall,
    on_ground,
)

COIN_R = 9
COIN_STEP_X, COIN_STEP_Y = 3 * COIN_R, 2 * COIN_R  # spacing along a trail, height change between coins
MAX_COINS = 5
LOWEST_COIN = GROUND_Y - COIN_R - 2
HIGHEST_COIN = LOWEST_COIN - COIN_STEP_Y * 5
PEBBLES, CLOUDS, TUFTS, FLOWERS = 10, 7, 8, 4
PETALS = ((255, 182, 193), (255, 204, 229), (255, 255, 153), (221, 160, 221))


# ---- shared with spaceship ---------------------------------------------------------------------------------
class GlobalRngGame(Game):
    """A game whose MMBench reference also draws from numpy's global legacy RNG (`np.random.randint`, ...).

    Here those draws come from the game's own `legacy_rng`, a `np.random.RandomState` seeded with the game's
    seed at construction and again on `reset(seed=s)` (`reset()` continues it), as the other domains'
    stand-ins for the global RNG do. A fresh `RandomState(s)` is the stream `np.random.seed(s)` gives, so
    MMBench's protocol (global seed s, build, global seed s, `reset(seed=s)`) draws the same numbers, while a
    seeded reset is reproducible on its own, envs in one process draw independent streams and the caller's
    global RNG is never touched."""

    def __init__(self, seed: int | None = None):
        self.legacy_rng = np.random.RandomState(seed)
        super().__init__(seed)

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self.legacy_rng = np.random.RandomState(seed)
        return super().reset(seed)


def coin_trail(rng: np.random.RandomState, n: int, x: int, y: int, top: int, bottom: int) -> list[list]:
    """n coins [x, y, uncollected] from (x, y) rightwards, each next one 18 px up or down with probability 0.6
    (`rng`: the legacy stream MMBench draws them from), kept within [top, bottom]."""
    coins = []
    for _ in range(n):
        coins.append([x, y, True])
        x += COIN_STEP_X
        if rng.rand() < 0.6:
            y += COIN_STEP_Y * rng.choice([-1, 1])
        y = np.clip(y, top, bottom)
    return coins


def trail_gone(coins: list[list]) -> bool:
    return all(not live or x < -COIN_R for x, _, live in coins)


def coin_box(x: float, y: float) -> tuple[int, int, int, int]:
    """The coin's pygame.Rect (coordinates truncated towards zero, as pygame-ce stores them)."""
    return int(x - COIN_R), int(y - COIN_R), 2 * COIN_R, 2 * COIN_R


def collect_coins(coins: list[list], box: tuple[int, int, int, int]) -> list[tuple]:
    """Marks the live coins that overlap `box` collected; returns their positions."""
    taken = []
    for coin in coins:
        if coin[2] and rects_overlap(box, coin_box(coin[0], coin[1])):
            coin[2] = False
            taken.append((coin[0], coin[1]))
    return taken


def coin_features(coins: list[list], slots: int) -> list[float]:
    features = []
    for i in range(slots):
        live = i < len(coins) and coins[i][2]
        features += [coins[i][0] / WIDTH, coins[i][1] / HEIGHT] if live else [-1.0, -1.0]
    return features


def draw_coin(surface, x: float, y: float) -> None:
    pygame = import_pygame()
    pygame.draw.circle(surface, (255, 215, 0), (int(x), int(y)), COIN_R)
    pygame.draw.circle(surface, (200, 160, 0), (int(x), int(y)), COIN_R, 2)


class CoinRun(GlobalRngGame):
    obs_dim, action_dim = 12, 1
    reset_on_construction = True

    def spawn_trail(self) -> None:
        n = self.np_random.integers(2, MAX_COINS + 1)
        start_x = WIDTH + self.legacy_rng.randint(20, 60)
        start_y = LOWEST_COIN - COIN_STEP_Y * self.legacy_rng.randint(1, 5)
        self.coins = coin_trail(self.legacy_rng, n, start_x, start_y, HIGHEST_COIN, LOWEST_COIN)

    # the meadow: [x, y, ...] lists whose draws follow MMBench's, one call for one call
    def new_tuft(self, x: float) -> list:
        rng = self.np_random
        base_y, height, spread = (
            GROUND_Y + rng.uniform(-2.0, 3.0),
            rng.uniform(5.0, 10.0),
            rng.uniform(2.0, 4.0),
        )
        return [x, base_y, height, spread, rng.random() < 0.35]  # the last: drawn in front of the runner

    def new_flower(self, x: float, with_petal: bool) -> list:
        rng = self.np_random
        head_y = GROUND_Y - rng.uniform(1.0, 6.0) + rng.uniform(-2.0, 2.0)
        petal = int(rng.integers(0, len(PETALS))) if with_petal else None
        return [x, head_y, petal, rng.uniform(2.0, 3.2), rng.random() < 0.3]

    def new_cloud(self, x: float) -> list:
        rng = self.np_random
        y, size = rng.uniform(15, GROUND_Y * 0.45), rng.uniform(16, 26)
        return [x, y, size, SCROLL * rng.uniform(0.18, 0.42)]  # x, y, size, speed

    def new_episode(self) -> None:
        rng = self.np_random
        self.y, self.vy, self.stride, self.stride_timer = STANDING_Y, 0.0, 0, 0
        self.spawn_trail()
        self.pebbles = [
            [WIDTH * rng.uniform(-0.1, 1.0), GROUND_Y + rng.uniform(1, 4)] for _ in range(PEBBLES)
        ]
        # the first 60-65 % of each kind start on screen, the rest also off its edges
        self.clouds = [
            self.new_cloud(rng.uniform(0, WIDTH) if i < 4 else rng.uniform(-0.3 * WIDTH, 1.3 * WIDTH))
            for i in range(CLOUDS)
        ]
        self.tufts = [
            self.new_tuft(rng.uniform(0, WIDTH) if i < 5 else rng.uniform(-0.1 * WIDTH, 1.3 * WIDTH))
            for i in range(TUFTS)
        ]
        self.flowers = [
            self.new_flower(rng.uniform(0, WIDTH) if i < 2 else rng.uniform(-0.1 * WIDTH, 1.2 * WIDTH), True)
            for i in range(FLOWERS)
        ]
        self.sparkles = []

    def sparkle(self, x: float, y: float) -> None:
        """Eight sparkles fly out of a collected coin: [x, y, vx, vy, life, full life, size]."""
        rng = self.np_random
        for k in range(8):
            angle = 2 * np.pi * k / 8 + float(rng.uniform(-0.25, 0.25))
            speed = float(rng.uniform(1.0, 2.4))
            vx, vy = np.cos(angle) * speed, np.sin(angle) * speed - float(rng.uniform(0.0, 0.3))
            life = int(rng.integers(10, 16))
            self.sparkles.append([x, y, vx, vy, life, life, float(rng.uniform(1.0, 2.0))])

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        rng = self.np_random
        self.y, self.vy, _ = jump_and_fall(self.y, self.vy, float(np.clip(action[0], -1, 1)))
        if on_ground(self.y):
            self.stride_timer += 1
            if self.stride_timer % 3 == 0:  # MMBench counts the stride twice a step on the ground
                self.stride = 1 - self.stride
        for coin in self.coins:
            coin[0] -= SCROLL
        for pebble in self.pebbles:
            pebble[0] -= SCROLL
            if pebble[0] < -5:
                pebble[:] = [WIDTH + rng.uniform(0, 20), GROUND_Y + rng.uniform(1, 4)]
        for i, tuft in enumerate(self.tufts):
            tuft[0] -= SCROLL
            if tuft[0] < -6:
                self.tufts[i] = self.new_tuft(WIDTH + rng.uniform(0, 40))
        for i, flower in enumerate(self.flowers):
            flower[0] -= SCROLL
            if flower[0] < -6:  # a new flower keeps its petal colour
                self.flowers[i] = self.new_flower(WIDTH + rng.uniform(0, 60), False)
                self.flowers[i][2] = flower[2]
        for i, cloud in enumerate(self.clouds):
            cloud[0] -= cloud[3]
            if cloud[0] < -cloud[2] * 3:
                self.clouds[i] = self.new_cloud(WIDTH + rng.uniform(0, 60))
        if trail_gone(self.coins):
            self.spawn_trail()
        taken = collect_coins(self.coins, (RUNNER_X, int(self.y), RUNNER_W, RUNNER_H))
        for x, y in taken:
            self.sparkle(x, y)
        for spark in self.sparkles:
            spark[0] += spark[2]
            spark[1] += spark[3]
            spark[3] += 0.05
            spark[4] -= 1
        self.sparkles = [spark for spark in self.sparkles if spark[4] > 0]
        return float(len(taken)), 0.0

    def observation(self) -> np.ndarray:
        head = [(self.y - STANDING_Y) / HEIGHT, self.vy / 10.0]
        return np.array(head + coin_features(self.coins, MAX_COINS), dtype=np.float32)

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw_tuft(self, surface, x, base_y, height, spread) -> None:
        pygame = import_pygame()
        depth = float(np.clip((base_y - (GROUND_Y - 6.0)) / 12.0, 0.0, 1.0))  # lighter further down
        blade = (int(34 + 26 * depth), int(110 + 40 * depth), int(38 + 26 * depth))
        pygame.draw.line(surface, blade, (int(x - spread), int(base_y)), (int(x + spread), int(base_y)), 2)
        blades = 3 + int(self.render_rng.integers(0, 3))
        for i in range(blades):
            t = (i - (blades - 1) / 2.0) / max(1.0, (blades - 1) / 2.0)
            tip = (int(x + t * spread * 1.2), int(base_y - height * self.render_rng.uniform(0.85, 1.1)))
            pygame.draw.line(surface, blade, (int(x + t * spread * 0.4), int(base_y)), tip, 2)

    def draw_flower(self, surface, x, head_y, petal, size) -> None:
        pygame = import_pygame()
        pygame.draw.line(surface, (60, 120, 60), (int(x), int(head_y + size)), (int(x), GROUND_Y), 2)
        for k in range(5):
            angle = 2 * math.pi * k / 5
            centre = (int(x + math.cos(angle) * size * 1.6), int(head_y + math.sin(angle) * size * 1.6))
            pygame.draw.circle(surface, PETALS[petal], centre, int(max(1, size)))
        pygame.draw.circle(surface, (255, 230, 120), (int(x), int(head_y)), int(max(1, size * 0.9)))

    def draw(self, surface) -> None:
        pygame = import_pygame()
        draw_vertical_gradient(surface, (173, 216, 230), (255, 182, 193), 0, GROUND_Y)
        draw_vertical_gradient(surface, (76, 130, 78), (112, 170, 112), GROUND_Y, HEIGHT)
        pygame.draw.line(surface, (51, 92, 53), (0, GROUND_Y), (WIDTH, GROUND_Y), 2)
        for x, y, size, _ in self.clouds:
            for dx, dy, w, h in ((0, 0, 2.0, 1.0), (-0.6, 0.15, 1.6, 0.9), (0.9, 0.1, 1.6, 0.9)):
                box = (int(x + dx * size), int(y + dy * size), int(w * size), int(h * size))
                pygame.draw.ellipse(surface, (255, 204, 214), box)
        for in_front in (False, True):  # the front layer hides the runner's feet
            for x, base_y, height, spread, front in self.tufts:
                if front == in_front:
                    self.draw_tuft(surface, x, base_y, height, spread)
            for x, head_y, petal, size, front in self.flowers:
                if front == in_front:
                    self.draw_flower(surface, x, head_y, petal, size)
            if not in_front:
                for x, y in self.pebbles:
                    pygame.draw.circle(surface, (51, 92, 53), (int(x), int(y)), 1)
                pygame.draw.rect(
                    surface, (220, 20, 60), (RUNNER_X + 2, int(self.y) - 1, 14, 18), border_radius=7
                )
                draw_runner(surface, self.y, self.stride, (139, 69, 19), hat=False)
        for x, y, live in self.coins:
            if live:
                draw_coin(surface, x, y)
        for x, y, _, _, life, full, size in self.sparkles:
            fade = 0.6 + 0.4 * life / full
            radius = int(max(1, size * (0.6 + 0.8 * life / full)))
            pygame.draw.circle(surface, (255, int(240 * fade), int(180 * fade)), (int(x), int(y)), radius)
