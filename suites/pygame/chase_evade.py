"""Chase-evade (MMBench `pygame-chase-evade`): tag in a round arena with three orbiting pillars. The agent
either flees from or hunts a computer opponent; a catch swaps the roles, after which the new pursuer walks
back to the centre and the new evader runs outwards before play resumes.

Facts (MMBench `tasks/pygame/chase_evade.py`): arena radius 90 px centred at (112, 118); characters radius 8,
kept 4 px inside the wall; pillars radius 12 on a 40 px orbit, 120 degrees apart from a random phase, turning
0.01 rad/step in a random direction. Speeds: the pursuer 3.5 px/step, the evader 0.95 of that; the agent moves
action * its speed (float32, as MMBench's product with the float32 action). A character overlapping a pillar
is pushed out along the normal plus 0.5 px and its velocity into the pillar is reflected. The pursuing
opponent heads for the agent, steered away from pillars within 36 px (weight 1 - d / 36); the evading opponent
runs straight away from the agent, turns back from the wall beyond 72 px from the centre (0.5), leans towards
any pillar lying between the two (0.02 * offset) and zig-zags sideways by 0.2 with random signs when the agent
is within 36 px. A catch (centres within 16 px) swaps the roles; during the swap (at least 5 steps, until the
pursuer is within 2 px of the centre) the pursuer walks to the centre and the evader outwards to 15 px inside
the wall, and actions are ignored. Reward per step: 0.1 * distance / 90 while the agent evades, minus that
while it pursues; score = clip((R + 50) / 100, 0, 1). Observation (15): agent position / 224 and
velocity / 3.5, the same for the opponent, 1 if the agent evades, the pillars' positions / 224 (as they were
at the start of the step). Start: the agent at a random angle 75 px from the centre, the opponent at the
centre, a random role.
"""

from __future__ import annotations

import numpy as np

from suites.pygame.base import HEIGHT, WIDTH, Game, import_pygame

RADIUS, CENTRE_X, CENTRE_Y = 90, WIDTH // 2, HEIGHT // 2 + 6
CHAR_R, WALL_MARGIN, EVADER_OFFSET = 8, 4, 15  # the swap sends the evader to 15 px inside the wall
SPEED, EVADER_SCALE = 3.5, 0.95
PILLARS, PILLAR_R, ORBIT, SPIN = 3, 12, int(RADIUS * 0.45), 0.01
SWAP_MIN_STEPS = 5
AGENT_COLOUR, OPPONENT_COLOUR = (255, 140, 0), (70, 160, 70)


def keep_in_arena(x, y, margin):
    """Pulls a character back inside the arena, `margin` px from the wall."""
    dx, dy = x - CENTRE_X, y - CENTRE_Y
    d = np.hypot(dx, dy)
    limit = RADIUS - CHAR_R - margin
    if d > limit:
        scale = limit / (d + 1e-8)
        return CENTRE_X + dx * scale, CENTRE_Y + dy * scale
    return x, y


class ChaseEvade(Game):
    obs_dim, action_dim = 15, 2

    def new_episode(self) -> None:
        rng = self.np_random
        angle = rng.uniform(0, 2 * np.pi)
        self.agent_x = CENTRE_X + (RADIUS - EVADER_OFFSET) * np.cos(angle)
        self.agent_y = CENTRE_Y + (RADIUS - EVADER_OFFSET) * np.sin(angle)
        self.opp_x, self.opp_y = CENTRE_X, CENTRE_Y
        self.agent_vx = self.agent_vy = self.opp_vx = self.opp_vy = 0.0
        self.agent_evades = bool(rng.integers(0, 2))
        self.swapping, self.swap_steps, self.agent_pursues_in_swap = False, 0, False
        phase = rng.uniform(0, 2 * np.pi)
        self.direction = rng.choice([-1, 1])
        self.pillar_angles = [phase + 2 * np.pi * i / PILLARS for i in range(PILLARS)]
        self.place_pillars(0)
        self.flash = None  # (x, y, colour, frames left) of the last catch, for the frames only

    def place_pillars(self, steps: int) -> None:
        turn = self.direction * SPIN * steps
        self.pillars = [
            (CENTRE_X + ORBIT * np.cos(a + turn), CENTRE_Y + ORBIT * np.sin(a + turn))
            for a in self.pillar_angles
        ]

    def bounce_off_pillars(self, x, y, vx, vy):
        for px, py in self.pillars:
            dx, dy = px - x, py - y
            dist = np.hypot(dx, dy)
            overlap = CHAR_R + PILLAR_R - dist
            if overlap > 0:
                nx, ny = dx / (dist + 1e-8), dy / (dist + 1e-8)
                x -= nx * (overlap + 0.5)
                y -= ny * (overlap + 0.5)
                into = vx * nx + vy * ny
                if into > 0:
                    vx -= 2 * into * nx
                    vy -= 2 * into * ny
        return x, y, vx, vy

    def pursue(self, speed: float) -> tuple[float, float]:
        """The opponent's heading towards the agent, bent away from nearby pillars."""
        dx, dy = self.agent_x - self.opp_x, self.agent_y - self.opp_y
        dist = np.hypot(dx, dy)
        ux, uy = (dx / dist, dy / dist) if dist > 1e-5 else (0.0, 0.0)
        away_x, away_y = 0.0, 0.0
        for px, py in self.pillars:
            d = np.hypot(self.opp_x - px, self.opp_y - py)
            if d < PILLAR_R * 3:
                push = max(0, (PILLAR_R * 3 - d) / (PILLAR_R * 3))
                away_x += (self.opp_x - px) / (d + 1e-8) * push
                away_y += (self.opp_y - py) / (d + 1e-8) * push
        return self.scaled(ux + away_x, uy + away_y, speed)

    def evade(self, speed: float) -> tuple[float, float]:
        """The opponent's heading away from the agent, off the wall, towards cover, zig-zagging when close."""
        dx, dy = self.opp_x - self.agent_x, self.opp_y - self.agent_y
        dist = np.hypot(dx, dy)
        ux, uy = (dx / dist, dy / dist) if dist > 1e-5 else (0.0, 0.0)
        out_x, out_y = self.opp_x - CENTRE_X, self.opp_y - CENTRE_Y
        from_centre = np.hypot(out_x, out_y)
        if from_centre > RADIUS * 0.8:
            ux -= out_x / (from_centre + 1e-8) * 0.5
            uy -= out_y / (from_centre + 1e-8) * 0.5
        for px, py in self.pillars:
            if (self.agent_x - px) * (self.opp_x - px) + (self.agent_y - py) * (self.opp_y - py) < 0:
                ux += (px - self.opp_x) * 0.02  # the pillar lies between them: hide behind it
                uy += (py - self.opp_y) * 0.02
        if dist < RADIUS * 0.4:
            sideways = np.array([-dy, dx])
            sideways = sideways / (np.linalg.norm(sideways) + 1e-8)
            ux += sideways[0] * self.np_random.choice([-1, 1]) * 0.2
            uy += sideways[1] * self.np_random.choice([-1, 1]) * 0.2
        return self.scaled(ux, uy, speed)

    @staticmethod
    def scaled(ux, uy, speed: float):
        norm = np.hypot(ux, uy)
        if norm > 1e-8:
            ux, uy = ux / norm, uy / norm
        return ux * speed, uy * speed

    def swap_step(self) -> None:
        """One step of the role swap: the pursuer walks to the centre, the evader outwards."""
        self.swap_steps += 1
        if self.agent_pursues_in_swap:
            self.agent_x, self.agent_y = self.walk_to_centre(self.agent_x, self.agent_y)
        else:
            self.opp_x, self.opp_y = self.walk_to_centre(self.opp_x, self.opp_y)
        if self.agent_evades:
            self.agent_x, self.agent_y = self.walk_outwards(self.agent_x, self.agent_y)
        else:
            self.opp_x, self.opp_y = self.walk_outwards(self.opp_x, self.opp_y)
        pursuer = (self.agent_x, self.agent_y) if self.agent_pursues_in_swap else (self.opp_x, self.opp_y)
        if self.swap_steps >= SWAP_MIN_STEPS and np.hypot(pursuer[0] - CENTRE_X, pursuer[1] - CENTRE_Y) < 2.0:
            self.swapping = False

    @staticmethod
    def walk_to_centre(x, y):
        dx, dy = CENTRE_X - x, CENTRE_Y - y
        dist = np.hypot(dx, dy)
        if dist > 1.5:
            x, y = x + dx / dist * SPEED, y + dy / dist * SPEED
        return x, y

    @staticmethod
    def walk_outwards(x, y):
        dx, dy = x - CENTRE_X, y - CENTRE_Y
        dist = np.hypot(dx, dy)
        if dist > 1e-2:
            speed = SPEED * EVADER_SCALE
            x, y = keep_in_arena(x + dx / dist * speed, y + dy / dist * speed, EVADER_OFFSET)
        return x, y

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        action = np.clip(action, -1.0, 1.0)
        self.place_pillars(self.steps)
        if self.swapping:
            self.swap_step()
        else:
            agent_speed = SPEED * (EVADER_SCALE if self.agent_evades else 1.0)
            opp_speed = SPEED * (EVADER_SCALE if not self.agent_evades else 1.0)
            self.agent_vx, self.agent_vy = action[0] * agent_speed, action[1] * agent_speed
            x, y = keep_in_arena(self.agent_x + self.agent_vx, self.agent_y + self.agent_vy, WALL_MARGIN)
            self.agent_x, self.agent_y, self.agent_vx, self.agent_vy = self.bounce_off_pillars(
                x, y, self.agent_vx, self.agent_vy
            )
            self.opp_vx, self.opp_vy = self.pursue(opp_speed) if self.agent_evades else self.evade(opp_speed)
            x, y = keep_in_arena(self.opp_x + self.opp_vx, self.opp_y + self.opp_vy, WALL_MARGIN)
            self.opp_x, self.opp_y, self.opp_vx, self.opp_vy = self.bounce_off_pillars(
                x, y, self.opp_vx, self.opp_vy
            )
            if np.hypot(self.agent_x - self.opp_x, self.agent_y - self.opp_y) < 2 * CHAR_R:  # a catch
                colour = AGENT_COLOUR if self.agent_evades else OPPONENT_COLOUR  # the one caught
                self.agent_evades = not self.agent_evades
                self.swapping, self.swap_steps = True, 0
                self.agent_pursues_in_swap = not self.agent_evades
                self.flash = ((self.agent_x + self.opp_x) / 2, (self.agent_y + self.opp_y) / 2, colour, 12)
        dist = np.hypot(self.agent_x - self.opp_x, self.agent_y - self.opp_y)
        return ((dist / RADIUS) if self.agent_evades else -(dist / RADIUS)) * 0.1, 0.0

    def observation(self) -> np.ndarray:
        obs = [self.agent_x / WIDTH, self.agent_y / HEIGHT, self.agent_vx / SPEED, self.agent_vy / SPEED,
               self.opp_x / WIDTH, self.opp_y / HEIGHT, self.opp_vx / SPEED, self.opp_vy / SPEED,
               float(self.agent_evades)]  # fmt: skip
        for px, py in self.pillars:
            obs += [px / WIDTH, py / HEIGHT]
        return np.array(obs, dtype=np.float32)

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw(self, surface) -> None:
        pygame = import_pygame()
        tint = AGENT_COLOUR if self.agent_evades else OPPONENT_COLOUR  # the sky takes the evader's colour
        for i in range(HEIGHT):
            t = i / HEIGHT
            base = (130 - 50 * t, 185 - 15 * t, 180.0)
            pygame.draw.line(
                surface,
                [int(b * 0.75 + c * 0.25) for b, c in zip(base, tint, strict=True)],
                (0, i),
                (WIDTH, i),
            )
        pygame.draw.circle(surface, (40, 40, 45), (CENTRE_X, CENTRE_Y), RADIUS)
        pygame.draw.circle(surface, (220, 220, 220), (CENTRE_X, CENTRE_Y), RADIUS, 2)
        for px, py in self.pillars:
            pygame.draw.rect(surface, (90, 90, 95), (int(px - PILLAR_R), int(py), 2 * PILLAR_R, 4))
            pygame.draw.circle(surface, (130, 130, 130), (int(px), int(py)), PILLAR_R)
        for x, y, colour in (
            (self.agent_x, self.agent_y, AGENT_COLOUR),
            (self.opp_x, self.opp_y, OPPONENT_COLOUR),
        ):
            cx, cy = int(x), int(y)
            pygame.draw.ellipse(surface, (220, 220, 220), (cx - 6, cy - 10, 12, 18))
            pygame.draw.rect(surface, colour, (cx - 6, cy - 3, 12, 6))
            pygame.draw.polygon(surface, colour, [(cx, cy - 14), (cx - 6, cy - 10), (cx + 6, cy - 10)])
        if self.flash is not None and self.flash[3] > 0:  # a ring that grows and shrinks over 12 frames
            x, y, colour, left = self.flash
            grow = (12 - left) / 6 if left > 6 else left / 6
            ring = pygame.Surface((WIDTH, HEIGHT), pygame.SRCALPHA)
            pygame.draw.circle(ring, (*colour, int(255 * grow)), (int(x), int(y)), int(10 + 40 * grow), 3)
            surface.blit(ring, (0, 0))
            self.flash = (x, y, colour, left - 1)
