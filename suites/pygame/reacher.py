"""Reacher (MMBench's held-out `pygame-reacher-*`): a planar two-link arm seen from above, torque-driven at both
hinges, that must hold its fingertip on a target disc.

Facts (MMBench `tasks/pygame/reacher.py`): links 0.11 m + 0.11 m; torques = action * (90, 180) in float32, joint
drag (4, 38) * w + (1.2, 0.05) * |w| * w; semi-implicit Euler with dt = 0.02 s, the joint speeds in float32 and
clipped to +-30 rad/s, the angles in float64; the shoulder turns freely (its angle is never wrapped), the elbow
stops at +-160 degrees (the speed is zeroed there). Start: shoulder U(-pi, pi), elbow U(-160, 160) degrees, both
at rest; the target at angle U(0, 2 pi) and radius U(0.05, 0.20) m (capped at the reach minus 0.015 m).
Observation (6): the two joint angles, target - fingertip (m), the two joint speeds. Reward per step: 1 while the
fingertip centre is within the target radius (0.04 m easy, 0.025 m hard), else 0; score = clip(R / 200, 0, 1).

var1 and var2 are listed in MMBench's tasks.json but not built by its code (75def92). Here (this project's own
definitions) they keep the easy target and the 0.22 m reach and change the reference class's two link-length
parameters: 0.13 m + 0.09 m (var1) and 0.09 m + 0.13 m (var2).
"""

from __future__ import annotations

import numpy as np

from suites.pygame.base import AREA_SIZE, AREA_X, AREA_Y, Game, import_pygame

DT, MAX_SPEED = 0.02, 30.0
TORQUE = np.array([90, 180], dtype=np.float32)
LINEAR_DRAG = np.array([4.0, 38.0], dtype=np.float32)
QUADRATIC_DRAG = np.array([1.2, 0.05], dtype=np.float32)
ELBOW_LIMIT = np.deg2rad(160.0)
FINGER_RADIUS = 0.01
CENTRE = (AREA_X + AREA_SIZE // 2, AREA_Y + AREA_SIZE // 2)


class Reacher(Game):
    obs_dim, action_dim = 6, 2
    upper, lower = 0.11, 0.11  # link lengths (m)
    target_radius = 0.04

    def new_episode(self) -> None:
        rng = self.np_random
        self.q1 = float(rng.uniform(-np.pi, np.pi))
        self.q2 = float(rng.uniform(-ELBOW_LIMIT, ELBOW_LIMIT))
        self.w1 = self.w2 = 0.0
        angle = rng.uniform(0, 2 * np.pi)
        radius = min(float(rng.uniform(0.05, 0.20)), self.upper + self.lower - (FINGER_RADIUS + 0.005))
        self.tx, self.ty = radius * np.cos(angle), radius * np.sin(angle)
        self.trail = []

    def joints(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """Elbow and fingertip positions (m, y up) with the shoulder at the origin."""
        ex, ey = self.upper * np.cos(self.q1), self.upper * np.sin(self.q1)
        return (ex, ey), (
            ex + self.lower * np.cos(self.q1 + self.q2),
            ey + self.lower * np.sin(self.q1 + self.q2),
        )

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        speed = np.array([self.w1, self.w2], dtype=np.float32)
        accel = TORQUE * np.clip(action, -1.0, 1.0) - (
            LINEAR_DRAG * speed + QUADRATIC_DRAG * np.abs(speed) * speed
        )
        speed = np.clip(speed + DT * accel, -MAX_SPEED, MAX_SPEED)
        self.w1, self.w2 = float(speed[0]), float(speed[1])
        self.q1 += DT * self.w1
        self.q2 += DT * self.w2
        if abs(self.q2) > ELBOW_LIMIT:  # the elbow hits its stop
            self.q2, self.w2 = float(np.sign(self.q2)) * ELBOW_LIMIT, 0.0
        _, (fx, fy) = self.joints()
        return float(float(np.hypot(self.tx - fx, self.ty - fy)) <= self.target_radius), 0.0

    def observation(self) -> np.ndarray:
        _, (fx, fy) = self.joints()
        return np.array([self.q1, self.q2, self.tx - fx, self.ty - fy, self.w1, self.w2], dtype=np.float32)

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw(self, surface) -> None:
        pygame = import_pygame()
        scale = AREA_SIZE * 0.45 / (self.upper + self.lower)

        def pixels(x: float, y: float) -> tuple[int, int]:
            return int(CENTRE[0] + x * scale), int(CENTRE[1] - y * scale)

        for k in range(self.height):  # teal to purple to pink, top to bottom
            t = k / (self.height - 1)
            a, b = ((120, 160, 160), (115, 95, 165)) if t < 0.5 else ((115, 95, 165), (160, 90, 130))
            u = 2 * t if t < 0.5 else 2 * t - 1
            pygame.draw.line(
                surface,
                tuple(int(p + (q - p) * u) for p, q in zip(a, b, strict=True)),
                (0, k),
                (self.width, k),
            )
        pygame.draw.rect(
            surface, (60, 220, 255), (AREA_X, AREA_Y, AREA_SIZE, AREA_SIZE), width=2, border_radius=14
        )
        pygame.draw.rect(
            surface,
            (255, 70, 200),
            (AREA_X + 3, AREA_Y + 3, AREA_SIZE - 6, AREA_SIZE - 6),
            width=1,
            border_radius=12,
        )
        (ex, ey), (fx, fy) = self.joints()
        shoulder, elbow, finger = pixels(0.0, 0.0), pixels(ex, ey), pixels(fx, fy)
        target = pixels(self.tx, self.ty)
        pygame.draw.circle(surface, (210, 70, 60), target, max(2, int(self.target_radius * scale)))
        pygame.draw.line(surface, (180, 180, 180), shoulder, elbow, 6)
        pygame.draw.line(surface, (255, 140, 0), elbow, finger, 6)
        pygame.draw.circle(surface, (160, 160, 160), shoulder, 4)
        pygame.draw.circle(surface, (255, 200, 120), elbow, 4)
        self.trail = [*self.trail[-9:], finger]
        radius = max(2, int(FINGER_RADIUS * scale))
        layer = pygame.Surface((self.width, self.height), pygame.SRCALPHA)
        for k, point in enumerate(self.trail):
            pygame.draw.circle(layer, (220, 220, 220, 12 + 12 * k), point, radius)
        surface.blit(layer, (0, 0))
        pygame.draw.circle(surface, (230, 230, 230), finger, radius)


class Easy(Reacher):
    pass


class Hard(Reacher):
    target_radius = 0.025


class Var1(Reacher):
    upper, lower = 0.13, 0.09


class Var2(Reacher):
    upper, lower = 0.09, 0.13
