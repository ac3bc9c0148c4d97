"""Coconut dodge (MMBench `pygame-coconut-dodge`): a traveller walking left and right along a beach under palm
trees while ever more coconuts fall and crack on the sand.

Facts (MMBench `tasks/pygame/coconut_dodge.py`): play area 200 x 200 px at (12, 12); the traveller (radius 9)
walks at y = 200 from x = 112; each step the speed gains action * 0.85, decays by 0.97 and is capped at
5 px/step (float32, as MMBench's arithmetic on the float32 action runs), then the traveller moves and is kept
inside. Difficulty d = t / 500 (t = steps so far) sets 1 + int(5 d) coconuts. A coconut has radius
7 + {-1, 0, 1} and appears 1 px inside the top edge at x uniform over the area, falling at U(1.4,
2.6) * (1 + 0.8 d) px/step with sideways speed U(-0.5, 0.5) * (1 + 0.6 d); it bounces off the side edges,
cracks on reaching the ground (lying there for 10 steps, throwing up a dust puff) and is then replaced in
place by a new one. Reward: -1 on a step when any falling coconut's centre is within 9 + its radius of the
traveller's (which also starts a 6-step collision flag), else 0; score = clip((R + 15) / 15, 0, 1).
Observation (29): traveller x offset / 200, speed / 5, offset to the nearest falling coconut / 200 ((0, -1)
when none falls), the collision flag, then the coconuts from nearest to farthest (padded with zeros to 6):
position in the area / 200 and velocity / 5.

The episode start draws the scenery (22 stars, the two palms' sizes, two dune shapes) and each coconut its
look (shade, stripe, 2-4 speckles) before its position, and each crack draws a 16-grain dust puff, all from
the game's generator and in MMBench's order, because the later coconuts' draws depend on them. MMBench's
frames shake the collision from numpy's global RNG; here the shake comes from `render_rng`, so a state rollout
is the same whether or not frames are drawn. Footprints are not drawn.
"""

from __future__ import annotations

import math

import numpy as np

from suites.pygame.base import HEIGHT, WIDTH, Game, import_pygame

SIZE = 200
LEFT = TOP = (WIDTH - SIZE) // 2
GROUND = TOP + SIZE
HORIZON = TOP + 92
THRUST, MAX_SPEED, DAMPING = 0.85, 5.0, 0.97
WALKER_R, WALKER_Y = 9, TOP + SIZE - 12
COCONUT_R, MAX_COCONUTS, CRACK_STEPS = 7, 6, 10
EPISODE_STEPS, FLAG_STEPS = 500, 6
SAND, SHELL, DARK_SHELL, RIM = (196, 178, 128), (133, 102, 62), (110, 82, 46), (90, 66, 38)
DUNES = (
    (None, 0, 23.0, (208, 190, 140)),
    (12, 40, 19.0, (192, 175, 132)),
)  # (lift or None = amplitude, shift, wave, shade)
PALMS = (
    (LEFT + int(SIZE * 0.28), HORIZON + 16, 1),
    (LEFT + int(SIZE * 0.76), HORIZON + 6, -1),
)  # (x, base y, mirror)


def difficulty(steps: int) -> float:
    return min(1.0, max(0.0, steps / max(1, EPISODE_STEPS)))


def distance_to(x: float, y: float):
    """Sort key: a coconut's distance to the point (x, y)."""
    return lambda coconut: math.hypot(x - coconut["x"], y - coconut["y"])


class CoconutDodge(Game):
    obs_dim, action_dim = 5 + MAX_COCONUTS * 4, 1

    def new_episode(self) -> None:
        rng = self.np_random
        self.flag_timer = 0
        self.grains = []  # dust: [x, y, vx, vy, frames left, radius]
        self.stars = [
            (int(rng.integers(LEFT + 6, LEFT + SIZE - 6)),
             int(rng.integers(TOP + 6, max(TOP + 7, HORIZON - 6))),
             int(rng.integers(1, 3)))
            for _ in range(22)
        ]  # fmt: skip
        self.palm_scales = (1.1 * float(rng.uniform(0.9, 1.1)), 0.55 * float(rng.uniform(0.9, 1.1)))
        self.dunes = [
            (float(rng.uniform(lo, hi)), float(rng.uniform(0, 2 * np.pi))) for lo, hi in ((3, 5), (4.5, 6))
        ]
        self.x, self.vx, self.walk_phase = LEFT + SIZE / 2, 0.0, 0.0
        self.coconuts = []
        self.add_coconuts(0)

    def speckles(self, radius: int, count: int) -> list[tuple[int, int, int]]:
        """Up to `count` dark dots inside the shell, by rejection (at most 200 tries) as MMBench draws."""
        dots, reach = [], max(1, radius - 2)
        for _ in range(200):
            if len(dots) >= count:
                break
            dx, dy = (
                int(self.np_random.integers(-reach, reach + 1)),
                int(self.np_random.integers(-reach, reach + 1)),
            )
            if dx * dx + dy * dy <= reach * reach:
                dots.append((dx, dy, int(self.np_random.integers(1, 3))))
        return dots

    def new_coconut(self, steps: int) -> dict:
        rng, d = self.np_random, difficulty(steps)
        r = int(COCONUT_R + int(rng.integers(-1, 2)))
        dark, stripe = int(rng.integers(0, 2)), bool(rng.integers(0, 2))
        dots = self.speckles(r, int(rng.integers(2, 5)))
        x = float(rng.uniform(LEFT + r, LEFT + SIZE - r))
        vx = float(rng.uniform(-0.5, 0.5) * (1.0 + 0.6 * d))
        vy = float(rng.uniform(1.4, 2.6) * (1.0 + 0.8 * d))
        return {"x": x, "y": float(TOP + r + 1), "vx": vx, "vy": vy, "r": r, "falling": True, "crack": 0,
                "split": 0, "dark": dark, "stripe": stripe, "dots": dots}  # fmt: skip

    def add_coconuts(self, steps: int) -> None:
        while len(self.coconuts) < 1 + int(difficulty(steps) * (MAX_COCONUTS - 1)):
            self.coconuts.append(self.new_coconut(steps))

    def dust_puff(self, x: float, y: float, direction: int) -> None:
        rng = self.np_random
        for _ in range(16):
            angle, speed = rng.uniform(0.9, 2.2), rng.uniform(0.8, 2.2)  # mostly upwards
            vx = speed * math.cos(angle) * (0.7 + 0.3 * direction)
            vy = -abs(speed * math.sin(angle)) * rng.uniform(0.6, 1.1)
            gx, gy = float(x + rng.uniform(-3, 3)), float(y + rng.uniform(-1, 1))
            self.grains.append([gx, gy, float(vx), float(vy), 16, int(rng.integers(2, 4))])

    def move_coconut(self, c: dict) -> None:
        c["x"] += c["vx"]
        c["y"] += c["vy"]
        if c["x"] < LEFT + c["r"]:
            c["x"], c["vx"] = LEFT + c["r"], c["vx"] * -1
        elif c["x"] > LEFT + SIZE - c["r"]:
            c["x"], c["vx"] = LEFT + SIZE - c["r"], c["vx"] * -1
        if c["y"] + c["r"] >= GROUND:  # it cracks on the sand
            c.update(y=GROUND - c["r"], falling=False, crack=CRACK_STEPS, split=1 if c["vx"] >= 0 else -1)
            self.dust_puff(c["x"], GROUND - 2, c["split"])

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        action = np.clip(action, -1.0, 1.0)
        self.vx += action[0] * THRUST
        self.vx *= DAMPING
        self.vx = float(np.clip(self.vx, -MAX_SPEED, MAX_SPEED))
        self.walk_phase += abs(self.vx) * 0.12
        self.x = float(np.clip(self.x + self.vx, LEFT + WALKER_R, LEFT + SIZE - WALKER_R))
        for c in self.coconuts:
            if c["falling"]:
                self.move_coconut(c)
            else:
                c["crack"] -= 1
                if c["crack"] <= 0:  # the cracked shell gives way to a new coconut in the same slot
                    c.update(self.new_coconut(self.steps))
        for g in self.grains:
            g[0], g[1], g[3], g[4] = g[0] + g[2], g[1] + g[3], g[3] + 0.15, g[4] - 1
        self.grains = [
            g for g in self.grains if g[4] > 0 and LEFT <= g[0] <= LEFT + SIZE and TOP <= g[1] <= GROUND
        ]
        hit = any(
            c["falling"] and math.hypot(self.x - c["x"], WALKER_Y - c["y"]) < WALKER_R + c["r"]
            for c in self.coconuts
        )
        if hit:
            self.flag_timer = FLAG_STEPS
        self.add_coconuts(self.steps + 1)  # MMBench counts this step before it adds coconuts
        self.flag_timer = max(0, self.flag_timer - 1)
        return -1.0 if hit else 0.0, 0.0

    def observation(self) -> np.ndarray:
        nearest = distance_to(self.x, WALKER_Y)
        falling = [c for c in self.coconuts if c["falling"]]
        if falling:
            c = min(falling, key=nearest)
            to_x, to_y = (c["x"] - self.x) / SIZE, (c["y"] - WALKER_Y) / SIZE
        else:
            to_x, to_y = 0.0, -1.0
        obs = [(self.x - LEFT) / SIZE, self.vx / MAX_SPEED, to_x, to_y, 1.0 if self.flag_timer > 0 else 0.0]
        for c in sorted(self.coconuts, key=nearest):
            obs += [(c["x"] - LEFT) / SIZE, (c["y"] - TOP) / SIZE, c["vx"] / MAX_SPEED, c["vy"] / MAX_SPEED]
        return np.array(obs + [0.0] * (self.obs_dim - len(obs)), dtype=np.float32)

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw(self, surface) -> None:
        pygame = import_pygame()
        surface.fill((0, 0, 0))
        sky_h = HORIZON - TOP
        for i in range(sky_h):  # sunset: violet at the top to orange at the horizon
            t = i / (sky_h - 1)
            colour = (int((1 - t) * 80 + t * 252), int((1 - t) * 40 + t * 165), int((1 - t) * 120 + t * 3))
            pygame.draw.line(surface, colour, (LEFT, TOP + i), (LEFT + SIZE - 1, TOP + i))
        for sx, sy, r in self.stars:
            pygame.draw.circle(surface, (255, 230, 220), (sx, sy), r)
        pygame.draw.rect(surface, SAND, (LEFT, HORIZON, SIZE, GROUND - HORIZON))
        for (amp, phase), (lift, shift, wave, shade) in zip(self.dunes, DUNES, strict=True):
            lift = amp if lift is None else lift
            crest = [
                (LEFT + i, HORIZON + int(lift + amp * math.sin((i + shift) / wave + phase)))
                for i in range(SIZE + 1)
            ]
            pygame.draw.polygon(surface, shade, [*crest, (LEFT + SIZE, GROUND), (LEFT, GROUND)])
        for (px, base_y, mirror), scale in zip(PALMS, self.palm_scales, strict=True):
            trunk = [
                (px + mirror * int(5 * math.sin(t / 11 * 1.2)), base_y - int(44 * scale * t / 11))
                for t in range(12)
            ]
            pygame.draw.lines(surface, (50, 35, 20), False, trunk, 3)
            for angle in (-1.05, -0.6, -0.2, 0.2, 0.6, 1.05):  # fronds
                length = 26 * scale * (0.9 + 0.2 * (1 - abs(angle)))
                tip = (
                    trunk[-1][0] + int(mirror * length * math.cos(angle)),
                    trunk[-1][1] - int(length * math.sin(angle)),
                )
                pygame.draw.line(surface, (50, 35, 20), trunk[-1], tip, 3)
        pygame.draw.rect(surface, (230, 230, 230), (LEFT, TOP, SIZE, SIZE), 2)
        for c in self.coconuts:
            cx, cy, r = int(c["x"]), int(c["y"]), c["r"]
            if c["falling"]:
                pygame.draw.circle(surface, DARK_SHELL if c["dark"] else SHELL, (cx, cy), r)
                pygame.draw.circle(surface, RIM, (cx, cy), r, 2)
                if c["stripe"]:
                    pygame.draw.arc(
                        surface, RIM, (cx - r + 2, cy - r + 2, 2 * r - 4, 2 * r - 4), -0.6, 0.6, 1
                    )
                for dx, dy, dot in c["dots"]:
                    pygame.draw.circle(surface, (70, 52, 30), (cx + dx, cy + dy), dot)
            else:  # two halves drifting apart as the crack ages
                spread = (CRACK_STEPS - max(0, c["crack"])) / CRACK_STEPS
                gap = int(6 * spread) + int(2 * spread) * c["split"]
                for side in (-1, 1):
                    hx, hy = cx + side * gap, cy + int(2 * spread)
                    start = math.pi / 2 if side < 0 else -math.pi / 2  # the left half faces left
                    rim = [
                        (float(hx + r * math.cos(a)), float(hy + r * math.sin(a)))
                        for a in np.linspace(start, start + math.pi, 14)
                    ]
                    pygame.draw.polygon(surface, (123, 92, 52), rim)
                    pygame.draw.lines(surface, (240, 240, 240), False, rim, 2)
        for gx, gy, _, _, left, r in self.grains:
            grain = pygame.Surface((2 * r + 2, 2 * r + 2), pygame.SRCALPHA)
            pygame.draw.circle(grain, (215, 195, 150, int(230 * left / 16)), (r + 1, r + 1), r)
            surface.blit(grain, (int(gx - r - 1), int(gy - r - 1)))
        x, y = int(self.x), WALKER_Y
        body = pygame.Rect(x - 7, y - 15, 14, 18)
        pygame.draw.ellipse(surface, (235, 205, 170), body)
        pygame.draw.ellipse(surface, (160, 120, 90), body, 2)
        pygame.draw.circle(surface, (245, 220, 185), (x, body.top - 4), 5)
        step = int(1.2 * math.sin(self.walk_phase))
        pygame.draw.ellipse(surface, (90, 70, 55), (x - 6, body.bottom - step, 6, 3))
        pygame.draw.ellipse(surface, (90, 70, 55), (x + 1, body.bottom + step, 6, 3))
        if self.flag_timer > 0:  # an amber flash and a shake while hit
            tint = pygame.Surface((WIDTH, HEIGHT), pygame.SRCALPHA)
            tint.fill((186, 108, 24, 70))
            surface.blit(tint, (0, 0))
            frame = surface.copy()
            surface.fill((0, 0, 0))
            surface.blit(frame, tuple(int(v) for v in self.render_rng.integers(-3, 4, size=2)))
