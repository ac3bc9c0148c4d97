"""Cowboy (MMBench `pygame-cowboy`): a desert runner who stays at x = 40 while cacti scroll towards him; his
one action is a jump. Also holds the runner pieces `pygame-coinrun` shares (jump physics, sky, runner figure).

Facts (MMBench `tasks/pygame/cowboy.py`): ground line at y = 184, runner 18 x 30 px at x = 40; a positive
action on the ground sets the vertical speed to -12 * action px/step, gravity adds 1 px/step^2, the ground
stops him. The scenery scrolls 10 px/step. A cactus group is one of four (drawn uniformly): a short cactus
(15 x 25), a tall one (20 x 40), or the two side by side in either order, entering at x = 264; the runner
collides with the box around the whole group. Falling onto that box with more than half his width over it
lands him on its top; touching it otherwise stops the scrolling (the cacti wait in front of him) until a jump
clears them; a group whose right edge has passed x = 0 is replaced by a new one. Reward per step: +1, or -1
while colliding (so an episode returns -500..500); score = clip(R / 500, 0, 1). Observation (3): height above
the ground / 224 (<= 0), vertical speed / 10, the cactus box's left edge / 224.

Random draws, in MMBench's order from the game's generator: the cactus group, ten pebbles (x, y) and the sun
(radius, position, colour jitter) at the episode start, five dust specks (vx, vy) per jump, and a new pebble
(x, y) whenever one scrolls off; the scenery draws shift the cacti's, so they are all kept. MMBench's
constructor plays one unseeded episode start, which leaves nothing behind (every field is set again by reset).
"""

from __future__ import annotations

import numpy as np

from suites.pygame.base import HEIGHT, WIDTH, Game, import_pygame, rects_overlap

GROUND_Y = HEIGHT - 40
RUNNER_X, RUNNER_W, RUNNER_H = 40, 18, 30
STANDING_Y = GROUND_Y - RUNNER_H  # the runner's top edge while on the ground
GRAVITY, JUMP_SPEED, SCROLL = 1.0, 12, 10.0
SHORT_CACTUS, TALL_CACTUS = (15, 25), (20, 40)  # (width, height)
CACTUS_GROUPS = (  # (x offset, (width, height)) of each cactus, entering at x = WIDTH + 40
    ((0, SHORT_CACTUS),),
    ((0, TALL_CACTUS),),
    ((0, SHORT_CACTUS), (20, TALL_CACTUS)),
    ((0, TALL_CACTUS), (25, SHORT_CACTUS)),
)
PEBBLES, DUST_LIFE = 10, 20


def on_ground(y: float) -> bool:
    return y >= STANDING_Y - 1e-3


def jump_and_fall(y: float, vy: float, action: float) -> tuple[float, float, bool]:
    """One step of the runner's vertical motion: (new y, new speed, whether he took off)."""
    jumped = action > 0 and on_ground(y)
    if jumped:
        vy = -action * JUMP_SPEED
    vy += GRAVITY
    y += vy
    if y > STANDING_Y:
        y, vy = STANDING_Y, 0.0
    return y, vy, jumped


def draw_vertical_gradient(surface, top: tuple, bottom: tuple, y0: int, y1: int) -> None:
    pygame = import_pygame()
    for y in range(y0, y1):
        t = (y - y0) / (y1 - y0)
        color = tuple(int(a * (1 - t) + b * t) for a, b in zip(top, bottom, strict=True))
        pygame.draw.line(surface, color, (0, y), (WIDTH, y))


def draw_runner(surface, y: float, stride: int, body: tuple, hat: bool) -> None:
    """The stick-figure runner shared with coinrun: head, body, swinging arms and legs (`stride`: 0 or 1)."""
    pygame = import_pygame()
    x, y = RUNNER_X, int(y)
    pygame.draw.rect(surface, body, (x + 6, y + 10, 6, 15))
    pygame.draw.circle(surface, (222, 184, 135), (x + 9, y + 5), 5)
    if hat:
        pygame.draw.line(surface, (0, 0, 0), (x, y + 1), (x + 18, y + 1), 2)
        pygame.draw.polygon(surface, (0, 0, 0), [(x + 5, y - 3), (x + 13, y - 3), (x + 9, y - 8)])
    reach = 2 * stride
    for side in (-1, 1):
        joint_x = x + 9 + 3 * side  # shoulder and hip
        pygame.draw.line(surface, (0, 0, 0), (joint_x, y + 12), (joint_x + side * (8 + reach), y + 18), 2)
        pygame.draw.line(surface, (0, 0, 0), (joint_x, y + 25), (joint_x + side * (6 + reach), y + 35), 2)


class Cowboy(Game):
    obs_dim, action_dim = 3, 1

    def spawn_cacti(self) -> None:
        group = CACTUS_GROUPS[self.np_random.integers(0, 4)]
        self.cacti = [[WIDTH + 40 + dx, GROUND_Y - h, w, h] for dx, (w, h) in group]
        right = max(x + w for x, _, w, _ in self.cacti)
        top = min(y for _, y, _, _ in self.cacti)
        self.box = [WIDTH + 40, top, right - (WIDTH + 40), GROUND_Y - top]  # x, y, w, h

    def new_episode(self) -> None:
        rng = self.np_random
        self.y, self.vy = STANDING_Y, 0.0
        self.collided, self.stride, self.stride_timer = False, 0, 0
        self.spawn_cacti()
        self.pebbles = [[WIDTH + rng.uniform(0, WIDTH), GROUND_Y + rng.uniform(1, 4)] for _ in range(PEBBLES)]
        self.dust = []
        self.sun_radius = int(rng.integers(12, 20))
        self.sun_centre = (WIDTH - int(rng.integers(20, 40)), int(rng.integers(15, 35)))
        jitter = rng.integers(-10, 10, size=3)
        self.sun_color = tuple(
            int(np.clip(c + j, 0, 255)) for c, j in zip((230, 212, 100), jitter, strict=True)
        )

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        rng = self.np_random
        self.y, self.vy, jumped = jump_and_fall(self.y, self.vy, float(np.clip(action[0], -1, 1)))
        if jumped:  # a puff of dust at his feet: x, y, vx, vy, life
            for _ in range(5):
                vx, vy = rng.uniform(-1, 1), rng.uniform(-2, 0)
                self.dust.append([RUNNER_X + RUNNER_W // 2, GROUND_Y - 2, vx, vy, DUST_LIFE])
        for speck in self.dust:
            speck[0] += speck[2]
            speck[1] += speck[3]
            speck[3] += 0.1
            speck[4] -= 1
        self.dust = [speck for speck in self.dust if speck[4] > 0]

        box = self.box
        if rects_overlap((RUNNER_X, int(self.y), RUNNER_W, RUNNER_H), box) and self.vy > 0:
            over = min(RUNNER_X + RUNNER_W, box[0] + box[2]) - max(RUNNER_X, box[0])
            if over / RUNNER_W > 0.5 and self.y + RUNNER_H > box[1]:  # mostly above it: land on top
                self.y, self.vy = box[1] - RUNNER_H, 0.0
        # touching the cacti holds them in front of him (MMBench pins their box where it was first touched)
        self.collided = rects_overlap((RUNNER_X, int(self.y), RUNNER_W, RUNNER_H), box)
        if not self.collided:
            box[0] -= int(SCROLL)  # pygame.Rect.move_ip truncates the float offset
            for cactus in self.cacti:
                cactus[0] -= int(SCROLL)
            for pebble in self.pebbles:
                pebble[0] -= SCROLL
                if pebble[0] < 0:
                    pebble[0] = WIDTH + rng.uniform(0, 20)
                    pebble[1] = GROUND_Y + rng.uniform(1, 4)
        if box[0] + box[2] < 0:
            self.spawn_cacti()
            self.collided = False
        if on_ground(self.y) and not self.collided:
            self.stride_timer += 1
            if self.stride_timer % 6 == 0:
                self.stride = 1 - self.stride
        return (1.0 if not self.collided else -1.0), 0.0

    def observation(self) -> np.ndarray:
        return np.array(
            [(self.y - STANDING_Y) / HEIGHT, self.vy / 10.0, self.box[0] / WIDTH], dtype=np.float32
        )

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw(self, surface) -> None:
        pygame = import_pygame()
        draw_vertical_gradient(surface, (150, 190, 220), (210, 220, 235), 0, HEIGHT)
        draw_vertical_gradient(surface, (196, 166, 135), (140, 110, 90), GROUND_Y, HEIGHT)
        pygame.draw.line(surface, (115, 90, 65), (0, GROUND_Y), (WIDTH, GROUND_Y), 2)
        for x, y in self.pebbles:
            pygame.draw.circle(surface, (115, 90, 65), (int(x), int(y)), 1)
        glow = pygame.Surface((WIDTH, HEIGHT), pygame.SRCALPHA)
        for r in range(2 * self.sun_radius, self.sun_radius, -4):
            pygame.draw.circle(
                glow, (*self.sun_color, 30 - (2 * self.sun_radius - r) // 2), self.sun_centre, r
            )
        surface.blit(glow, (0, 0))
        pygame.draw.circle(surface, self.sun_color, self.sun_centre, self.sun_radius)
        draw_runner(surface, self.y, self.stride, (139, 69, 19), hat=True)
        for x, y, w, h in self.cacti:
            pygame.draw.rect(surface, (108, 138, 72), (x, y, w, h))
            pygame.draw.rect(surface, (108, 138, 72), (x - 4, y + h // 3, 4, 10))  # the arms
            pygame.draw.rect(surface, (108, 138, 72), (x + w, y + h // 3 - 5, 4, 10))
        for x, y, _, _, life in self.dust:
            pygame.draw.circle(
                surface, (150, 120, 100), (int(x) + 2, int(y) + 2), 2 if life > DUST_LIFE // 2 else 1
            )
        if self.collided:
            tint = pygame.Surface((WIDTH, HEIGHT), pygame.SRCALPHA)
            tint.fill((220, 60, 60, 20))
            surface.blit(tint, (0, 0))
