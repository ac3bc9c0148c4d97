"""Bird attack (MMBench `pygame-bird-attack`): a shooter at the bottom of the 184 px play area against two
rows of eight birds that sweep sideways, step down at the walls and drop bullets; from step 250 a boss bird
aims at it.

Facts (MMBench `tasks/pygame/bird_attack.py`): shooter 14 x 8 px at y = 184 moving action[0] * 6 px/step (a
fifth of that while stunned); action[1] > 0 fires when reloaded (8 steps). Birds 14 x 12 px, 20 px apart from
(40, 40), two hits each, 1 px/step sideways and 4 px down when the flock would leave the area; each bird fires
with probability 0.0075 a step. Bullets fly 7 px/step. A shot hits a bird whose box holds it (open bounds,
first bird first, one bird per shot); a bird bullet inside the shooter's box costs 2 and stuns it for 16 steps
(reload 16). The boss appears at the top centre at step 250, fades in for 5 steps, then jitters U(+-3 %) x
U(+-1 %) of the area around its spot each step; once its 50-step timer has run out and none of its bullets is
in flight, it fires a 10 px bullet at 5 px/step at the shooter's centre; it bounces off the side walls and
costs 2 like a bird bullet. Reward: +1 per bird shot down, -2 per hit taken, +1 on every step with no bird
left; score = clip(R / 16, 0, 1). Observation (55): shooter x / 224, reload / 5, birds left / 16, the 16 live
birds' x / 224 (0-padded), the lowest bird's y / 224 (or 20 / 224), 5 shots and 10 bird bullets (x, y) / 224
(0-padded), stun / 10, the boss bullet's position / 224 and velocity / 5, clipped to [0, 1] and [-1, 1] (zeros
when there is none).

Reproduced MMBench quirks: a bird bullet that hits the shooter is removed while the bullet list is being
walked, so the bullet after it is not tested on that step; on the step the boss fires, its bullet's hit test
is made against the shooter's centre moved by another half size (it is far from the shooter then, so it never
hits).
"""

from __future__ import annotations

import numpy as np

from suites.pygame.base import AREA_SIZE, AREA_X, AREA_Y, HEIGHT, WIDTH, Game, import_pygame

SHOOTER_W, SHOOTER_H, SHOOTER_SPEED, STUNNED_FACTOR = 14, 8, 6.0, 0.2
SHOOTER_Y = AREA_Y + AREA_SIZE - 20
LEFT, RIGHT = AREA_X, AREA_X + AREA_SIZE  # walls
RELOAD, STUN = 8, 16
BIRD_W, BIRD_H, BIRD_ROWS, BIRD_COLS, BIRD_SPACING, BIRD_HP = 14, 12, 2, 8, 20, 2
FLOCK_SPEED, FLOCK_DROP, BIRD_FIRE_PROB = 1.0, 4, 0.0075
BULLET_SPEED, SHOTS_SEEN, BIRD_BULLETS_SEEN = 7, 5, 10
BOSS_STEP, BOSS_FADE, BOSS_PERIOD = 250, 5, 50
BOSS_SPAN, BOSS_DEPTH = 64, 16  # the boss's "M" outline: wingtip to wingtip, top to bottom
BOSS_X, BOSS_Y = AREA_X + AREA_SIZE // 2, AREA_Y + 20
BOSS_BULLET_R, BOSS_BULLET_SPEED = 10, 5.0


def hits_shooter(x: float, y: float, shooter_x: float, shooter_y: float, reach: float) -> bool:
    """A bullet at (x, y) within `reach` of the shooter's box (open bounds) hits it."""
    return (
        abs(x - (shooter_x + SHOOTER_W / 2)) < SHOOTER_W / 2 + reach
        and abs(y - (shooter_y + SHOOTER_H / 2)) < SHOOTER_H / 2 + reach
    )


class BirdAttack(Game):
    obs_dim, action_dim = 55, 2

    def new_episode(self) -> None:
        self.x = WIDTH // 2 - SHOOTER_W // 2
        self.reload = self.stun = 0
        self.shots, self.bird_bullets = [], []  # [x, y] each
        self.birds = [  # [x, y, hits left]
            [AREA_X + 20 + c * BIRD_SPACING, AREA_Y + 20 + r * BIRD_SPACING, BIRD_HP]
            for r in range(BIRD_ROWS)
            for c in range(BIRD_COLS)
        ]
        self.flock_dir = 1
        self.boss = None  # [x, y] of its centre once it is there
        self.boss_fade = self.boss_timer = 0
        self.boss_bullet = None  # [x, y, vx, vy]
        self.birds_shot = 0  # shown on the frame

    def move_flock(self) -> None:
        shift = FLOCK_SPEED * self.flock_dir
        xs = [x for x, _, _ in self.birds]
        if xs and (max(xs) + BIRD_W + shift > RIGHT or min(xs) + shift < LEFT):
            self.flock_dir *= -1
            for bird in self.birds:
                bird[1] += FLOCK_DROP
        elif xs:
            for bird in self.birds:
                bird[0] += shift

    def take_hit(self) -> None:
        self.stun = self.reload = STUN

    def move_boss(self, shooter_x: float, shooter_y: float) -> tuple[float, float]:
        """Appearance, jitter and firing of the boss; returns the point its bullet's hit test is made against
        (the shooter's top-left corner, or its centre on a step the boss fires, as MMBench does)."""
        if self.boss is None and self.steps >= BOSS_STEP:
            self.boss, self.boss_timer, self.boss_fade = [BOSS_X, BOSS_Y], BOSS_PERIOD, BOSS_FADE
        if self.boss is None:
            return shooter_x, shooter_y
        if self.boss_fade > 0:
            self.boss_fade -= 1
            return shooter_x, shooter_y
        jitter_x = self.np_random.uniform(-0.03, 0.03) * AREA_SIZE
        jitter_y = self.np_random.uniform(-0.01, 0.01) * AREA_SIZE
        self.boss = [
            np.clip(BOSS_X + jitter_x, LEFT + BOSS_SPAN / 2, RIGHT - BOSS_SPAN / 2),
            np.clip(BOSS_Y + jitter_y, AREA_Y + BOSS_DEPTH / 2, AREA_Y + AREA_SIZE // 2 - BOSS_DEPTH / 2),
        ]
        self.boss_timer -= 1
        if self.boss_timer <= 0 and self.boss_bullet is None:  # aim from the M's centre dip at the shooter
            origin_x, origin_y = self.boss[0], self.boss[1] + BOSS_DEPTH / 2
            shooter_x, shooter_y = self.x + SHOOTER_W / 2, SHOOTER_Y + SHOOTER_H / 2
            dx, dy = shooter_x - origin_x, shooter_y - origin_y
            norm = max(1e-6, np.hypot(dx, dy))
            self.boss_bullet = [
                origin_x,
                origin_y,
                BOSS_BULLET_SPEED * dx / norm,
                BOSS_BULLET_SPEED * dy / norm,
            ]
            self.boss_timer = BOSS_PERIOD
        return shooter_x, shooter_y

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        move, fire = np.clip(action, -1, 1)
        reward = 0.0
        speed = SHOOTER_SPEED * STUNNED_FACTOR if self.stun > 0 else SHOOTER_SPEED
        self.x = np.clip(self.x + move * speed, LEFT, RIGHT - SHOOTER_W)
        self.stun = max(self.stun - 1, 0)
        if fire > 0 and self.reload == 0:
            self.shots.append([self.x + SHOOTER_W // 2, SHOOTER_Y - 6])
            self.reload = RELOAD
        self.reload = max(self.reload - 1, 0)
        for shot in self.shots:
            shot[1] -= BULLET_SPEED
        self.shots = [shot for shot in self.shots if shot[1] > AREA_Y]

        self.move_flock()
        for x, y, _ in self.birds:  # one draw per bird, in flock order
            if self.np_random.random() < BIRD_FIRE_PROB:
                self.bird_bullets.append([x + BIRD_W // 2, y + BIRD_H])
        for bullet in self.bird_bullets:
            bullet[1] += BULLET_SPEED
        self.bird_bullets = [b for b in self.bird_bullets if b[1] < AREA_Y + AREA_SIZE]

        survivors = []
        for x, y, hits_left in self.birds:
            for i, (sx, sy) in enumerate(self.shots):
                if abs(sx - (x + BIRD_W / 2)) < BIRD_W / 2 and abs(sy - (y + BIRD_H / 2)) < BIRD_H / 2:
                    del self.shots[i]
                    hits_left -= 1
                    if hits_left == 0:
                        reward += 1.0
                        self.birds_shot += 1
                    break
            if hits_left > 0:
                survivors.append([x, y, hits_left])
        self.birds = survivors

        i = 0
        while i < len(self.bird_bullets):  # MMBench's loop removes a hit bullet from the list it walks,
            if hits_shooter(*self.bird_bullets[i], self.x, SHOOTER_Y, 0):  # so the next one is skipped
                reward -= 2.0
                del self.bird_bullets[i]
                self.take_hit()
            i += 1

        target_x, target_y = self.move_boss(self.x, SHOOTER_Y)
        if self.boss_bullet is not None:
            bullet = self.boss_bullet
            bullet[0] += bullet[2]
            bullet[1] += bullet[3]
            if bullet[0] - BOSS_BULLET_R < LEFT or bullet[0] + BOSS_BULLET_R > RIGHT:
                bullet[2] *= -1
            if bullet[1] - BOSS_BULLET_R >= AREA_Y + AREA_SIZE:
                self.boss_bullet = None
            elif hits_shooter(bullet[0], bullet[1], target_x, target_y, BOSS_BULLET_R):
                reward -= 2.0
                self.take_hit()
                self.boss_bullet = None
        if not self.birds:
            reward += 1.0
        return reward, 0.0

    def observation(self) -> np.ndarray:
        birds = [x / WIDTH for x, _, _ in self.birds] + [0.0] * (BIRD_ROWS * BIRD_COLS - len(self.birds))
        lowest = max((y for _, y, _ in self.birds), default=AREA_Y) / HEIGHT
        shots = [v for x, y in self.shots[:SHOTS_SEEN] for v in (x / WIDTH, y / HEIGHT)]
        shots += [0.0] * (2 * SHOTS_SEEN - len(shots))
        bullets = [v for x, y in self.bird_bullets[:BIRD_BULLETS_SEEN] for v in (x / WIDTH, y / HEIGHT)]
        bullets += [0.0] * (2 * BIRD_BULLETS_SEEN - len(bullets))
        boss = [0.0] * 4
        if self.boss_bullet is not None:
            x, y, vx, vy = self.boss_bullet
            boss = [np.clip(x / WIDTH, 0.0, 1.0), np.clip(y / HEIGHT, 0.0, 1.0)]
            boss += [np.clip(vx / BOSS_BULLET_SPEED, -1.0, 1.0), np.clip(vy / BOSS_BULLET_SPEED, -1.0, 1.0)]
        head = [self.x / WIDTH, self.reload / 5.0, len(self.birds) / (BIRD_ROWS * BIRD_COLS)]
        return np.array(
            head + birds + [lowest] + shots + bullets + [self.stun / 10.0] + boss, dtype=np.float32
        )

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw(self, surface) -> None:
        pygame = import_pygame()
        surface.fill((0, 0, 0))
        pygame.draw.rect(surface, (255, 255, 255), (AREA_X, AREA_Y, AREA_SIZE, AREA_SIZE), 2)
        x = int(self.x)
        pygame.draw.rect(surface, (255, 140, 0), (x, SHOOTER_Y, SHOOTER_W, SHOOTER_H))
        muzzle = x + SHOOTER_W // 2
        pygame.draw.polygon(
            surface,
            (255, 140, 0),
            [(muzzle - 4, SHOOTER_Y), (muzzle + 4, SHOOTER_Y), (muzzle, SHOOTER_Y - 6)],
        )
        for bx, by, hits_left in self.birds:  # a "V"; filled while unhurt
            v = [(float(bx), by), (float(bx) + BIRD_W // 2, by + BIRD_H), (float(bx) + BIRD_W, by)]
            pygame.draw.polygon(surface, (200, 200, 200), v, 0 if hits_left == BIRD_HP else 2)
        for sx, sy in self.shots:
            pygame.draw.rect(surface, (255, 140, 0), (int(sx - 2), int(sy - 6), 4, 6))
        for bx, by in self.bird_bullets:
            pygame.draw.rect(surface, (200, 200, 200), (int(bx - 2), int(by), 4, 6))
        if self.boss is not None:
            cx, cy = float(self.boss[0]), float(self.boss[1])
            half_w, half_h = BOSS_SPAN / 2, BOSS_DEPTH / 2
            outline = [(cx + f * half_w, cy + (half_h if k % 2 == 0 else -half_h))
                       for k, f in enumerate((-1.0, -0.5, 0.0, 0.5, 1.0))]  # fmt: skip
            layer = pygame.Surface((WIDTH, HEIGHT), pygame.SRCALPHA)
            alpha = int(255 * (1.0 - self.boss_fade / BOSS_FADE))
            pygame.draw.lines(layer, (200, 200, 200, alpha), False, outline, 3)
            surface.blit(layer, (0, 0))
        if self.boss_bullet is not None:
            center = (int(self.boss_bullet[0]), int(self.boss_bullet[1]))
            pygame.draw.circle(surface, (200, 200, 200), center, BOSS_BULLET_R)
        if getattr(self, "font", None) is None:
            pygame.font.init()
            self.font = pygame.font.Font(None, 24)  # pygame's bundled font: no system font lookup
        cleared = self.birds_shot >= BIRD_ROWS * BIRD_COLS
        text = self.font.render(str(self.birds_shot), True, (80, 200, 110) if cleared else (255, 255, 255))
        surface.blit(text, (AREA_X + 4, AREA_Y - 20))
        if self.stun > 0:  # a red flash over the play area, fading with the stun
            flash = pygame.Surface((AREA_SIZE, AREA_SIZE))
            flash.set_alpha(int(140 * self.stun / STUN))
            flash.fill((220, 30, 10))
            surface.blit(flash, (AREA_X, AREA_Y))
