"""Air hockey (MMBench `pygame-air-hockey`): the agent's mallet in the bottom half of a rink against a
computer mallet in the top half that waits a random reaction time once the puck comes its way, then goes for
the puck.

Facts (MMBench `tasks/pygame/air_hockey.py`): rink 158 x 176 px at (33, 24) with 56 px goal mouths in the
middle of its top (the opponent's goal) and bottom edges; puck radius 6, mallets radius 10, each kept in the
rink and on its own side of the centre line (y = 112). The agent's mallet moves action * 7.5 px/step. The
opponent: once the puck is above y = 120 and moving up it draws a reaction delay of 5-10 steps for slow pucks
down to 1-4 for fast ones (interpolated on the speed between 2 and 10 px/step) and waits at its home (112,
52); then it heads for the puck's x at height min(puck y + 12, 83); otherwise it goes home. It moves up to
0.85 * 7.5 px/step with N(0, 0.25) jitter on each axis (drawn on every step it moves). The puck moves, then
bounces off each mallet it overlaps (pushed out along the normal plus 0.5 px; restitution 0.9 on the
approaching normal speed relative to the mallet, plus 0.35 of the mallet's velocity), off the side walls and
off the top and bottom walls outside the goal mouths (restitution 0.9), loses 0.2 % of its speed per step and
is capped at 12 px/step. A goal counts once the puck's centre is 10 px behind the goal line inside the mouth:
+1 at the top, -1 at the bottom, then both mallets return to their spawns and the puck is served from the
centre towards the side that conceded (at the episode start: a random side). Serve: 6 px/step at angle
U(-0.35, 0.35) * pi, x direction random, vertical speed 6 * |0.7 sin + 0.3|. Score = clip(R / 10, 0, 1).
Observation (12): puck position / 224 and velocity / 12, then each mallet's position / 224 and velocity / 7.5.
"""

from __future__ import annotations

import numpy as np

from suites.pygame.base import HEIGHT, WIDTH, Game, import_pygame

RINK_H = HEIGHT - 2 * 24  # 24 px margins above and below for the scores
RINK_W = int(RINK_H * 0.9)
RINK_X, RINK_Y = (WIDTH - RINK_W) // 2, (HEIGHT - RINK_H) // 2
CENTRE_X, CENTRE_Y = RINK_X + RINK_W / 2, RINK_Y + RINK_H / 2
GOAL_W = max(56, int(RINK_W * 0.35))
GOAL_LEFT = RINK_X + (RINK_W - GOAL_W) // 2
GOAL_RIGHT, GOAL_DEPTH = GOAL_LEFT + GOAL_W, 10
PUCK_R, MALLET_R = 6, 10
MALLET_SPEED, SERVE_SPEED, MAX_PUCK_SPEED = 7.5, 6.0, 12.0
RESTITUTION, PUCK_DRAG, HIT_BOOST = 0.9, 0.002, 0.35
MIDLINE = RINK_Y + RINK_H * 0.5
DEFENSE_LINE = RINK_Y + int(RINK_H * 0.35)  # the opponent never chases the puck below this
OPPONENT_HOME = (CENTRE_X, RINK_Y + 28)
OPPONENT_SPEED = MALLET_SPEED * 0.85


def clamp_mallet(x, y, top_half: bool):
    """Keeps a mallet inside the rink and on its own side of the centre line."""
    x = np.clip(x, RINK_X + MALLET_R, RINK_X + RINK_W - MALLET_R)
    if top_half:
        return x, np.clip(y, RINK_Y + MALLET_R, MIDLINE - MALLET_R)
    return x, np.clip(y, MIDLINE + MALLET_R, RINK_Y + RINK_H - MALLET_R)


class AirHockey(Game):
    obs_dim, action_dim = 12, 2

    def spawn_mallets(self) -> None:
        self.agent_x, self.agent_y = CENTRE_X, RINK_Y + RINK_H - 30
        self.opp_x, self.opp_y = CENTRE_X, RINK_Y + 30
        self.agent_vx = self.agent_vy = self.opp_vx = self.opp_vy = 0.0

    def serve(self, upwards) -> None:
        self.puck_x, self.puck_y = CENTRE_X, CENTRE_Y
        angle = self.np_random.uniform(-0.35, 0.35) * np.pi
        vertical = -1 if upwards else 1
        self.puck_vx = SERVE_SPEED * np.cos(angle) * self.np_random.choice([-1, 1])
        self.puck_vy = vertical * SERVE_SPEED * abs(np.sin(angle) * 0.7 + 0.3)

    def new_episode(self) -> None:
        self.agent_score = self.opp_score = 0
        self.spawn_mallets()
        self.serve(self.np_random.choice([True, False]))
        self.reaction_delay, self.reacting = 0, False

    def opponent_target(self) -> tuple[float, float]:
        if not (self.puck_y < MIDLINE + 8 and self.puck_vy < 0):  # the puck is not coming its way
            self.reacting = False
            return OPPONENT_HOME
        if not self.reacting:  # it just turned towards the opponent: draw a reaction time
            fast = np.clip((float(np.hypot(self.puck_vx, self.puck_vy)) - 2.0) / (10.0 - 2.0), 0.0, 1.0)
            shortest, longest = int(5 + (1 - 5) * fast), int(10 + (4 - 10) * fast)
            self.reaction_delay = int(self.np_random.integers(shortest, longest + 1))
            self.reacting = True
        if self.reaction_delay > 0:
            self.reaction_delay -= 1
            return OPPONENT_HOME
        return (
            np.clip(self.puck_x, RINK_X + MALLET_R, RINK_X + RINK_W - MALLET_R),
            min(self.puck_y + 12.0, DEFENSE_LINE - 2.0),
        )

    def hit_puck(self, mallet_x, mallet_y, mallet_vx, mallet_vy) -> None:
        """Pushes an overlapping puck out of a mallet; reflects its approach speed relative to the mallet."""
        dx, dy = self.puck_x - mallet_x, self.puck_y - mallet_y
        dist = np.hypot(dx, dy)
        overlap = MALLET_R + PUCK_R - dist
        if overlap <= 0:
            return
        nx, ny = dx / (dist + 1e-8), dy / (dist + 1e-8)
        self.puck_x += nx * (overlap + 0.5)
        self.puck_y += ny * (overlap + 0.5)
        approach = (self.puck_vx - mallet_vx) * nx + (self.puck_vy - mallet_vy) * ny
        if approach < 0:
            self.puck_vx = self.puck_vx - (1 + RESTITUTION) * approach * nx + HIT_BOOST * mallet_vx
            self.puck_vy = self.puck_vy - (1 + RESTITUTION) * approach * ny + HIT_BOOST * mallet_vy

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        action = np.clip(action, -1.0, 1.0)
        self.agent_vx, self.agent_vy = float(action[0]) * MALLET_SPEED, float(action[1]) * MALLET_SPEED
        self.agent_x, self.agent_y = clamp_mallet(
            self.agent_x + self.agent_vx, self.agent_y + self.agent_vy, False
        )

        target_x, target_y = self.opponent_target()
        dx, dy = target_x - self.opp_x, target_y - self.opp_y
        dist = float(np.hypot(dx, dy))
        if dist > 1e-5:
            step = min(OPPONENT_SPEED, dist)
            jitter = self.np_random.normal(0.0, 0.25, size=2)
            self.opp_vx, self.opp_vy = dx / dist * step + jitter[0], dy / dist * step + jitter[1]
        else:
            self.opp_vx = self.opp_vy = 0.0
        self.opp_x, self.opp_y = clamp_mallet(self.opp_x + self.opp_vx, self.opp_y + self.opp_vy, True)

        self.puck_x += self.puck_vx
        self.puck_y += self.puck_vy
        self.hit_puck(self.agent_x, self.agent_y, self.agent_vx, self.agent_vy)
        self.hit_puck(self.opp_x, self.opp_y, self.opp_vx, self.opp_vy)
        if self.puck_x - PUCK_R < RINK_X:
            self.puck_x, self.puck_vx = RINK_X + PUCK_R, self.puck_vx * -RESTITUTION
        elif self.puck_x + PUCK_R > RINK_X + RINK_W:
            self.puck_x, self.puck_vx = RINK_X + RINK_W - PUCK_R, self.puck_vx * -RESTITUTION
        in_mouth = GOAL_LEFT <= self.puck_x <= GOAL_RIGHT  # decided once, before a goal re-serves
        reward = 0.0
        if self.puck_y <= RINK_Y - GOAL_DEPTH and in_mouth:
            reward, self.agent_score = 1.0, self.agent_score + 1
            self.spawn_mallets()
            self.serve(upwards=True)
        elif self.puck_y - PUCK_R < RINK_Y and not in_mouth:
            self.puck_y, self.puck_vy = RINK_Y + PUCK_R, self.puck_vy * -RESTITUTION
        if self.puck_y >= RINK_Y + RINK_H + GOAL_DEPTH and in_mouth:
            reward, self.opp_score = -1.0, self.opp_score + 1
            self.spawn_mallets()
            self.serve(upwards=False)
        elif self.puck_y + PUCK_R > RINK_Y + RINK_H and not in_mouth:
            self.puck_y, self.puck_vy = RINK_Y + RINK_H - PUCK_R, self.puck_vy * -RESTITUTION
        self.puck_vx *= 1.0 - PUCK_DRAG
        self.puck_vy *= 1.0 - PUCK_DRAG
        speed = (self.puck_vx**2 + self.puck_vy**2) ** 0.5
        if speed > MAX_PUCK_SPEED:
            self.puck_vx *= MAX_PUCK_SPEED / (speed + 1e-8)
            self.puck_vy *= MAX_PUCK_SPEED / (speed + 1e-8)
        return reward, 0.0

    def observation(self) -> np.ndarray:
        return np.array(
            [self.puck_x / WIDTH, self.puck_y / HEIGHT, self.puck_vx / MAX_PUCK_SPEED,
             self.puck_vy / MAX_PUCK_SPEED, self.agent_x / WIDTH, self.agent_y / HEIGHT,
             self.agent_vx / MALLET_SPEED, self.agent_vy / MALLET_SPEED,
             self.opp_x / WIDTH, self.opp_y / HEIGHT, self.opp_vx / MALLET_SPEED, self.opp_vy / MALLET_SPEED],
            dtype=np.float32,
        )  # fmt: skip

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw(self, surface) -> None:
        pygame = import_pygame()
        surface.fill((0, 0, 0))
        pygame.draw.rect(surface, (200, 200, 200), (RINK_X, RINK_Y, RINK_W, RINK_H), 2)
        for goal_y in (RINK_Y - 2, RINK_Y + RINK_H - 2):  # open the goal mouths in the border
            pygame.draw.rect(surface, (0, 0, 0), (GOAL_LEFT, goal_y, GOAL_W, 8))
        pygame.draw.line(surface, (80, 80, 80), (RINK_X, int(MIDLINE)), (RINK_X + RINK_W, int(MIDLINE)), 2)
        pygame.draw.circle(surface, (255, 255, 255), (int(self.puck_x), int(self.puck_y)), PUCK_R)
        pygame.draw.circle(surface, (255, 140, 0), (int(self.agent_x), int(self.agent_y)), MALLET_R)
        pygame.draw.circle(surface, (180, 180, 180), (int(self.opp_x), int(self.opp_y)), MALLET_R)
        if getattr(self, "font", None) is None:
            pygame.font.init()
            self.font = pygame.font.Font(None, 24)  # pygame's bundled font: no system font lookup
        for score, colour, y in (
            (self.opp_score, (180, 180, 180), 4),
            (self.agent_score, (255, 140, 0), 204),
        ):
            text = self.font.render(str(score), True, colour)
            surface.blit(text, (WIDTH // 2 - text.get_width() // 2, y))
