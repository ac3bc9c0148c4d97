"""Rocket collect (MMBench `pygame-rocket-collect`): a rocket drifting in open space with a main engine and a
side thruster, collecting one coin after another while asteroids fly in from off screen and bounce around.

Facts (MMBench `tasks/pygame/rocket_collect.py`): rocket radius 10 starting at (112, 184) at rest; each step
the velocity gains action * 0.75 px/step, decays by 0.98 and is capped at 4 px/step (float32 throughout, as
MMBench's arithmetic on the float32 action runs), then the rocket moves and is kept 5 px inside the screen. A
coin (radius 9) appears at integer x in [30, 194), y in [40, 112) and moves on when the rocket's centre comes
within 19 px. There are min(1 + t // 150, 3) asteroids (radius 14; t = steps so far): each enters from a
random side (x or y uniform in [20, 204), 28 px beyond the edge), aimed at a point U(56, 168)^2 at U(1, 2.2)
px/step, with a jagged 8-corner outline (radius 14 + {-3..3} per corner) and a spin of U(-0.02, 0.02)
rad/step, and bounces off the screen edges once it has been fully inside. Reward per step:
0.002 * (1 - distance to the coin / 316.8, the screen's diagonal), +1 per coin, -0.2 per asteroid within 24 px
(which also starts a 6-step collision flag). Score = clip(R / 25, 0, 1). Observation (21): rocket
position / 224 and velocity / 4, coin position / 224, coin - rocket / 224, the collision flag, then each
asteroid slot's position / 224 and velocity / 4 (zeros while the slot is empty).

MMBench draws the 40 background stars from numpy's global RNG at construction and at every episode start, and
its frames draw the flame's flicker and the collision shake from it too; all of these are decoration only, so
here they come from `render_rng` (the caller's global RNG is never touched, and a state rollout is the same
whether or not frames are drawn).
"""

from __future__ import annotations

import math

import numpy as np

from suites.pygame.base import HEIGHT, WIDTH, Game, import_pygame

THRUST, MAX_SPEED, DAMPING, MARGIN = 0.75, 4.0, 0.98, 5
ROCKET_R, COIN_R, ROCK_R = 10, int(6 * 1.5), 14
MAX_ROCKS, ROCK_EVERY = 3, 150  # one more asteroid every 150 steps, up to 3
ROCK_CORNERS = 8
MAX_DIST = np.hypot(WIDTH, HEIGHT)
APPROACH_REWARD, COIN_REWARD, HIT_COST, FLAG_STEPS = 0.002, 1.0, 0.2, 6


def draw_stars(rng: np.random.Generator) -> list[tuple[int, int, int]]:
    """(x, y, radius) of the 40 decoration stars."""
    return [
        (int(x), int(y), int(r))
        for x, y, r in zip(
            *(rng.integers(0, n, 40) for n in (WIDTH, HEIGHT)), rng.integers(1, 3, 40), strict=True
        )
    ]


def touching(ax, ay, ar, bx, by, br) -> bool:
    return np.hypot(ax - bx, ay - by) < (ar + br)


class RocketCollect(Game):
    obs_dim, action_dim = 9 + MAX_ROCKS * 4, 2

    def __init__(self, seed: int | None = None):
        self.flame = 0.0  # |velocity| of the last step, for the exhaust flame
        super().__init__(seed)

    def spawn_coin(self) -> None:
        self.coin_x = self.np_random.integers(30, WIDTH - 30)
        self.coin_y = self.np_random.integers(40, HEIGHT // 2)

    def spawn_rock(self) -> dict:
        rng = self.np_random
        side = rng.integers(0, 4)  # top, bottom, left, right
        if side < 2:
            x, y = rng.integers(20, WIDTH - 20), (-2 * ROCK_R if side == 0 else HEIGHT + 2 * ROCK_R)
        else:
            x, y = (-2 * ROCK_R if side == 2 else WIDTH + 2 * ROCK_R), rng.integers(20, HEIGHT - 20)
        aim_x, aim_y = (
            float(rng.uniform(WIDTH * 0.25, WIDTH * 0.75)),
            float(rng.uniform(HEIGHT * 0.25, HEIGHT * 0.75)),
        )
        dx, dy = aim_x - x, aim_y - y
        length = math.hypot(dx, dy) + 1e-6
        speed = float(rng.uniform(1.0, 2.2))
        outline = [
            ((ROCK_R + rng.integers(-3, 4)) * np.cos(a), (ROCK_R + rng.integers(-3, 4)) * np.sin(a))
            for a in np.linspace(0, 2 * np.pi, ROCK_CORNERS, endpoint=False)
        ]
        return {"x": x, "y": y, "vx": speed * dx / length, "vy": speed * dy / length, "angle": 0.0,
                "spin": float(rng.uniform(-0.02, 0.02)), "outline": outline, "entered": False}  # fmt: skip

    def add_rocks(self, steps: int) -> None:
        while len(self.rocks) < min(1 + steps // ROCK_EVERY, MAX_ROCKS):
            self.rocks.append(self.spawn_rock())

    def new_episode(self) -> None:
        self.x, self.y = WIDTH / 2, HEIGHT - 40
        self.vx = self.vy = 0.0
        self.spawn_coin()
        self.rocks = []
        self.add_rocks(0)
        self.flag_timer = 0
        self.coins = 0
        self.stars = draw_stars(self.render_rng)

    def move_rock(self, rock: dict) -> None:
        rock["x"] += rock["vx"]
        rock["y"] += rock["vy"]
        rock["angle"] += rock["spin"]
        if not rock["entered"]:  # it bounces only once it has been wholly on screen
            rock["entered"] = ROCK_R <= rock["x"] <= WIDTH - ROCK_R and ROCK_R <= rock["y"] <= HEIGHT - ROCK_R
        if not rock["entered"]:
            return
        for pos, vel, size in (("x", "vx", WIDTH), ("y", "vy", HEIGHT)):
            if rock[pos] < ROCK_R:
                rock[pos], rock[vel] = ROCK_R, -rock[vel]
            elif rock[pos] > size - ROCK_R:
                rock[pos], rock[vel] = size - ROCK_R, -rock[vel]

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        action = np.clip(action, -1.0, 1.0)
        self.vx += action[0] * THRUST
        self.vy += action[1] * THRUST
        self.vx *= DAMPING
        self.vy *= DAMPING
        speed = np.hypot(self.vx, self.vy)
        if speed > MAX_SPEED:
            self.vx *= MAX_SPEED / speed
            self.vy *= MAX_SPEED / speed
        self.flame = float(np.hypot(self.vx, self.vy))
        self.x = np.clip(self.x + self.vx, MARGIN + ROCKET_R, WIDTH - MARGIN - ROCKET_R)
        self.y = np.clip(self.y + self.vy, MARGIN + ROCKET_R, HEIGHT - MARGIN - ROCKET_R)
        for rock in self.rocks:
            self.move_rock(rock)

        dist = np.hypot(self.x - self.coin_x, self.y - self.coin_y)
        reward = 0.0 + APPROACH_REWARD * (1.0 - np.clip(dist / MAX_DIST, 0, 1))
        if touching(self.x, self.y, ROCKET_R, self.coin_x, self.coin_y, COIN_R):
            reward += COIN_REWARD
            self.coins += 1
            self.spawn_coin()
        for rock in self.rocks:
            if touching(self.x, self.y, ROCKET_R, rock["x"], rock["y"], ROCK_R):
                reward -= HIT_COST
                self.flag_timer = FLAG_STEPS
        self.add_rocks(self.steps + 1)  # MMBench counts this step before it adds asteroids
        self.flag_timer = max(0, self.flag_timer - 1)
        return reward, 0.0

    def observation(self) -> np.ndarray:
        obs = [self.x / WIDTH, self.y / HEIGHT, self.vx / MAX_SPEED, self.vy / MAX_SPEED,
               self.coin_x / WIDTH, self.coin_y / HEIGHT,
               (self.coin_x - self.x) / WIDTH, (self.coin_y - self.y) / HEIGHT,
               1.0 if self.flag_timer > 0 else 0.0]  # fmt: skip
        for rock in self.rocks:
            obs += [rock["x"] / WIDTH, rock["y"] / HEIGHT, rock["vx"] / MAX_SPEED, rock["vy"] / MAX_SPEED]
        return np.array(obs + [0.0] * (self.obs_dim - len(obs)), dtype=np.float32)

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw(self, surface) -> None:
        pygame = import_pygame()
        for y in range(HEIGHT):  # deep purple, darker at the top
            c = int(20 + 40 * (y / HEIGHT))
            surface.fill((c // 2, 0, c), (0, y, WIDTH, 1))
        for sx, sy, r in self.stars:
            pygame.draw.circle(surface, (255, 255, 255), (int(sx), int(sy)), int(r))
        x, y = int(self.x), int(self.y)
        pygame.draw.polygon(surface, (180, 180, 255), [(x, y - 14), (x - 8, y + 10), (x + 8, y + 10)])
        for side in (-1, 1):  # fins
            pygame.draw.polygon(
                surface,
                (150, 150, 200),
                [(x + 8 * side, y + 10), (x + 12 * side, y + 16), (x + 4 * side, y + 10)],
            )
        if self.flame > 0.05:
            length = int(3 + 4 * self.flame + self.render_rng.integers(-1, 2))
            colour = (255, int(self.render_rng.integers(150, 200)), 80)
            pygame.draw.polygon(surface, colour, [(x - 3, y + 10), (x + 3, y + 10), (x, y + 10 + length)])
        for rock in self.rocks:
            cos, sin = math.cos(rock["angle"]), math.sin(rock["angle"])
            corners = [
                (float(rock["x"] + px * cos - py * sin), float(rock["y"] + px * sin + py * cos))
                for px, py in rock["outline"]
            ]
            pygame.draw.polygon(surface, (120, 120, 120), corners)
        coin = (int(self.coin_x), int(self.coin_y))
        pygame.draw.circle(surface, (255, 215, 0), coin, COIN_R)
        pygame.draw.circle(surface, (200, 120, 0), coin, COIN_R, 2)
        if getattr(self, "font", None) is None:
            pygame.font.init()
            self.font = pygame.font.Font(None, 20)  # pygame's bundled font: no system font lookup
        surface.blit(self.font.render(f"Score: {self.coins}", True, (255, 255, 255)), (5, 5))
        if self.flag_timer > 0:  # red flash and shake while hit
            tint = pygame.Surface((WIDTH, HEIGHT), pygame.SRCALPHA)
            tint.fill((255, 0, 0, 80))
            surface.blit(tint, (0, 0))
            frame = surface.copy()
            surface.fill((0, 0, 0))
            surface.blit(frame, tuple(int(v) for v in self.render_rng.integers(-3, 4, size=2)))
