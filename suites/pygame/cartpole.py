"""Cartpole in a mine (MMBench `pygame-cartpole-*`): a cart on a rail with a pole hinged on top, the classic
Barto-Sutton-Anderson equations integrated with explicit Euler.

Facts (MMBench `tasks/pygame/cartpole.py`): gravity 9.81, cart 0.9 kg, pole 0.11 kg with half-length 0.6 m,
force = action * 11 N, time step 0.025 s; observation (x, x_dot, theta, theta_dot), theta = 0 upright and never
wrapped. Reward per step: (1 - min(|theta|, pi/2) / (pi/2)) while |x| <= 2.4, else 0; the sparse tasks pay 1 while
|theta| < 0.15 and |x| <= 2.4. The cart is not stopped at the rail ends and nothing terminates.
Start: balance draws all four state entries from U(-0.065, 0.065) (float64); swingup draws them one by one around
theta = pi and keeps the state in float32, so its whole rollout runs in float32 arithmetic, as MMBench's does.
Tremor (a balance task): every 40-80 steps at first, then every 50-90 steps, a tremor of 5-10 steps adds
+-(1.75..5) rad/s^2 to the pole's angular acceleration (from the step after the one that schedules it).

The episode start also draws the scenery (ceiling outline, rocks, lantern phases) and the tremor draws dust, from
the same generator and in the same order as MMBench, because later state draws depend on them. MMBench's frames
also draw lantern flicker from numpy's global RNG and the tremor's camera jitter from the game's generator; here
both come from `render_rng`, so a state rollout is the same whether or not frames are drawn.
"""

from __future__ import annotations

import math

import numpy as np

from suites.pygame.base import AREA_SIZE, AREA_X, AREA_Y, HEIGHT, WIDTH, Game, import_pygame

GRAVITY, CART_MASS, POLE_MASS, HALF_LENGTH, FORCE_MAG, DT = 9.81, 0.9, 0.11, 0.6, 11.0, 0.025
TOTAL_MASS = CART_MASS + POLE_MASS
POLE_MOMENT = POLE_MASS * HALF_LENGTH  # pole mass times half-length, as in the classic equations
X_LIMIT = 2.4  # the cart earns nothing beyond it
START_NOISE = 0.065
SPARSE_BAND = 0.15  # rad
CART_W, CART_H = 28, 14
CART_Y = AREA_Y + AREA_SIZE - 50
CEILING_Y = AREA_Y + 25
FLOOR_H = 32


class Cartpole(Game):
    obs_dim, action_dim = 4, 1
    swingup = False
    sparse = False

    def new_episode(self) -> None:
        rng = self.np_random
        if self.swingup:
            x, x_dot = rng.uniform(-START_NOISE, START_NOISE), rng.uniform(-START_NOISE, START_NOISE)
            theta = math.pi + rng.uniform(-START_NOISE, START_NOISE)
            theta_dot = rng.uniform(-START_NOISE, START_NOISE)
            self.state = tuple(np.array([x, x_dot, theta, theta_dot], dtype=np.float32))
        else:
            self.state = tuple(rng.uniform(-START_NOISE, START_NOISE, size=4))
        # scenery, drawn from the state's generator because the tremor's schedule follows it in the stream
        self.ceiling = [(0, CEILING_Y)]
        self.ceiling += [(int(i * (WIDTH / 11)), CEILING_Y + int(rng.integers(0, 12))) for i in range(12)]
        self.ceiling.append((WIDTH, CEILING_Y))
        self.rocks = []
        for _ in range(rng.integers(5, 8)):
            cx, cy = int(rng.integers(10, WIDTH - 10)), HEIGHT - int(rng.integers(26, 34))
            size, shade = int(rng.integers(4, 8)), int(rng.integers(70, 110))
            color = (shade, max(0, shade - 25), max(0, shade - 35))
            if rng.choice(["circle", "ellipse"]) == "circle":
                self.rocks.append((color, cx - size, cy - size, 2 * size, 2 * size))
            else:
                rx, ry = int(size * rng.uniform(1.2, 1.6)), int(size * rng.uniform(0.8, 1.2))
                self.rocks.append((color, cx - rx, cy - ry, 2 * rx, 2 * ry))
        self.lantern_phases = [float(rng.uniform(0, 2 * math.pi)), float(rng.uniform(0, 2 * math.pi))]

    def integrate(self, force: float, pole_push: float = 0.0) -> None:
        """One Euler step; `pole_push` is added to the pole's angular acceleration (the tremor).

        Evaluated in the reference's operation order, so that float32 states stay float32 as in MMBench."""
        x, x_dot, theta, theta_dot = self.state
        cos, sin = math.cos(theta), math.sin(theta)
        common = (force + POLE_MOMENT * theta_dot**2 * sin) / TOTAL_MASS
        theta_acc = (GRAVITY * sin - cos * common) / (
            HALF_LENGTH * (4.0 / 3.0 - POLE_MASS * cos**2 / TOTAL_MASS)
        )
        theta_acc = theta_acc + pole_push
        x_acc = common - POLE_MOMENT * theta_acc * cos / TOTAL_MASS
        self.state = (x + DT * x_dot, x_dot + DT * x_acc, theta + DT * theta_dot, theta_dot + DT * theta_acc)

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        self.integrate(float(np.clip(action[0], -1.0, 1.0)) * FORCE_MAG)
        return self.reward(), 0.0

    def reward(self) -> float:
        x, _, theta, _ = self.state
        on_rail = float(abs(x) <= X_LIMIT)
        if self.sparse:
            return (1.0 if abs(theta) < SPARSE_BAND else 0.0) * on_rail
        return float((1.0 - min(abs(theta), math.pi / 2) / (math.pi / 2)) * on_rail)

    def observation(self) -> np.ndarray:
        return np.array(self.state, dtype=np.float32)

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw(self, surface) -> None:
        pygame = import_pygame()
        for y in range(HEIGHT):  # lamp-lit cave: lighter at the top
            t = y / HEIGHT
            pygame.draw.line(
                surface, (int(120 - 30 * t), int(90 - 30 * t), int(50 - 15 * t)), (0, y), (WIDTH, y)
            )
        for (lx, ly), phase in zip(
            ((50, CEILING_Y + 14), (WIDTH - 70, CEILING_Y + 14)), self.lantern_phases, strict=True
        ):
            pygame.draw.rect(surface, (160, 160, 160), (lx + 4, ly - 14, 4, 14))
            pygame.draw.rect(surface, (230, 190, 90), (lx, ly, 12, 16))
            pygame.draw.rect(surface, (120, 100, 60), (lx, ly, 12, 16), 2)
            glow = (
                0.9
                + 0.35 * math.sin(2 * math.pi * self.steps / 60.0 + phase)
                + self.render_rng.normal(0, 0.08)
            )
            glow = min(1.3, max(0.4, glow))
            halo = pygame.Surface((110, 110), pygame.SRCALPHA)
            for r in range(55, 0, -3):
                alpha = int(int(90 * glow) * (1.0 - r / 55) ** 2)
                if alpha > 0:
                    pygame.draw.circle(halo, (255, 210, 120, alpha), (55, 55), r)
            surface.blit(halo, (lx + 6 - 55, ly + 8 - 55))
        pygame.draw.polygon(surface, (85, 65, 45), [(0, 0), (WIDTH, 0), *reversed(self.ceiling)])
        pygame.draw.rect(surface, (100, 75, 45), (0, HEIGHT - FLOOR_H, WIDTH, FLOOR_H))
        for color, *box in self.rocks:
            pygame.draw.ellipse(surface, color, pygame.Rect(*box))
        rail_y = CART_Y + CART_H // 2
        pygame.draw.line(surface, (125, 120, 120), (0, rail_y), (WIDTH, rail_y), 6)
        px_per_m = (AREA_SIZE - CART_W) / (2 * X_LIMIT)
        cart_x = int(round(AREA_X + AREA_SIZE / 2 + float(self.state[0]) * px_per_m))
        cart = pygame.Rect(cart_x - CART_W // 2, CART_Y - CART_H // 2, CART_W, CART_H)
        pygame.draw.rect(surface, (180, 110, 60), cart)
        pygame.draw.rect(surface, (190, 185, 185), cart, 2)
        for dx in (-CART_W // 3, CART_W // 3):
            pygame.draw.circle(surface, (200, 195, 195), (cart_x + dx, CART_Y + CART_H // 2), 5)
        pole_px, theta = int(round(2 * HALF_LENGTH * px_per_m)), float(self.state[2])
        base = (cart_x, CART_Y - CART_H // 2)
        tip = (
            base[0] + int(round(pole_px * math.sin(theta))),
            base[1] - int(round(pole_px * math.cos(theta))),
        )
        pygame.draw.line(surface, (200, 140, 80), base, tip, 4)


class Balance(Cartpole):
    pass


class Swingup(Cartpole):
    swingup = True


class BalanceSparse(Cartpole):
    sparse = True


class SwingupSparse(Cartpole):
    swingup, sparse = True, True


class Tremor(Cartpole):
    """Balance with tremors that push the pole; dust falls from the ceiling while the mine shakes."""

    def new_episode(self) -> None:
        super().new_episode()
        self.shake_left, self.shake_push, self.dust = 0, 0.0, []
        self.next_shake = int(self.np_random.integers(40, 81))

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        rng, push = self.np_random, 0.0
        if self.shake_left > 0:
            self.shake_left -= 1
            push = self.shake_push
            if rng.random() < 0.3:  # a dust grain: x, fall speed, life, radius
                x = int(rng.integers(20, WIDTH - 20))
                grain = [x, self.ceiling[0][1] + 5, rng.uniform(1.5, 4.0), int(rng.integers(18, 40))]
                self.dust.append([*grain, int(rng.integers(2, 4))])
        else:
            self.next_shake -= 1
            if self.next_shake <= 0:  # schedule a tremor: it pushes from the next step on
                self.shake_left = int(rng.integers(5, 11))
                direction = rng.choice([-1, 1])
                self.shake_push = float(rng.uniform(0.35, 1.0) * 5.0 * direction)
                self.next_shake = int(rng.integers(50, 91))
        for grain in self.dust:
            grain[1] += grain[2]
            grain[3] -= 1
        self.dust = [g for g in self.dust if g[3] > 0 and g[1] < HEIGHT - 10]
        self.integrate(float(np.clip(action[0], -1.0, 1.0)) * FORCE_MAG, push)
        return self.reward(), 0.0

    def draw(self, surface) -> None:
        pygame = import_pygame()
        scene = pygame.Surface((WIDTH, HEIGHT))
        super().draw(scene)
        for x, y, _, life, radius in self.dust:
            grain = pygame.Surface((2 * radius, 2 * radius), pygame.SRCALPHA)
            pygame.draw.circle(
                grain, (150, 120, 90, max(30, int(120 * life / 35.0))), (radius, radius), radius
            )
            scene.blit(grain, (int(x) - radius, int(y) - radius))
        surface.fill((100, 75, 45))  # the floor colour shows where the shaken frame leaves the canvas
        shift = (0, 0)
        if self.shake_left > 0:
            reach = min(5, int(abs(self.shake_push) / FORCE_MAG * 5))
            shift = tuple(int(self.render_rng.integers(-reach, reach + 1)) for _ in range(2))
        surface.blit(scene, (-shift[0], -shift[1]))
