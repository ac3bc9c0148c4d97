"""Pong (MMBench `pygame-pong`): the agent's paddle on the left against a computer paddle on the right that waits a
random reaction time once the ball enters its side, then follows the ball's height.

Facts (MMBench `tasks/pygame/pong.py`): paddles 6 x 40 px at x = 30 and x = 188 in the 184 px court, moving
8.5 px per step (agent: action * 8.5); ball 7 px, served from the centre at 8 px/step towards a random side, at an
angle U(-pi/2, pi/2). The opponent reacts once the ball is past 30 % of the court: a delay of 6-9 steps for slow
balls down to 2-6 for fast ones (interpolated on the speed between 3 and 8 px/step), then it moves towards the
ball's height at 0.5-0.85 of the paddle speed (faster as the ball comes closer). Walls reflect the ball at 7 px
from the top and bottom; a paddle reflects it when their integer boxes overlap and the ball is moving towards it.
Reward: +1 when the ball leaves on the right, -1 on the left (then a new serve); score = clip((R + 3) / 6, 0, 1).
Observation (6): ball position / 224, ball velocity / 8, both paddles' top edges / 224.
The opponent's reaction state is set once at construction and carried across episodes, as in MMBench.
"""

from __future__ import annotations

import numpy as np

from suites.pygame.base import AREA_SIZE, AREA_X, AREA_Y, HEIGHT, WIDTH, Game, import_pygame, rects_overlap

PADDLE_W, PADDLE_H, PADDLE_SPEED = 6, 40, 8.5
AGENT_X, OPPONENT_X = AREA_X + 10, AREA_X + AREA_SIZE - 10 - PADDLE_W
PADDLE_START = HEIGHT // 2 - PADDLE_H // 2
PADDLE_TOP, PADDLE_BOTTOM = AREA_Y, AREA_Y + AREA_SIZE - PADDLE_H
BALL, BALL_SPEED = 7, 8.0


class Pong(Game):
    obs_dim, action_dim = 6, 1

    def __init__(self, seed: int | None = None):
        self.reaction_delay, self.reacting = 0, False  # never reset between episodes (MMBench)
        super().__init__(seed)

    def serve(self) -> None:
        self.ball_x, self.ball_y = WIDTH // 2, HEIGHT // 2
        angle = self.np_random.uniform(-0.5, 0.5) * np.pi
        direction = self.np_random.choice([-1, 1])
        self.ball_vx, self.ball_vy = direction * BALL_SPEED * np.cos(angle), BALL_SPEED * np.sin(angle)

    def new_episode(self) -> None:
        self.agent_y = self.opponent_y = PADDLE_START
        self.serve()
        self.agent_score = self.opponent_score = 0

    def move_opponent(self) -> None:
        progress = (
            self.ball_x - AREA_X
        ) / AREA_SIZE  # 0 at the agent's end of the court, 1 at the opponent's
        if progress <= 0.3:
            self.reacting = False
            return
        if not self.reacting:  # the ball just crossed into the opponent's zone: draw a reaction time
            fast = np.clip((np.hypot(self.ball_vx, self.ball_vy) - 3.0) / (8.0 - 3.0), 0.0, 1.0)
            shortest, longest = int(6 + (2 - 6) * fast), int(9 + (6 - 9) * fast)
            self.reaction_delay = self.np_random.integers(shortest, longest + 1)
            self.reacting = True
        if self.reaction_delay > 0:
            self.reaction_delay -= 1
            return
        step = PADDLE_SPEED * (0.5 + 0.35 * np.clip((progress - 0.3) / 0.65, 0.0, 1.0))
        self.opponent_y += step if self.ball_y - PADDLE_H / 2 > self.opponent_y else -step

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        self.agent_y = np.clip(
            self.agent_y + float(np.clip(action[0], -1, 1)) * PADDLE_SPEED, PADDLE_TOP, PADDLE_BOTTOM
        )
        self.move_opponent()
        self.opponent_y = np.clip(self.opponent_y, PADDLE_TOP, PADDLE_BOTTOM)
        self.ball_x += self.ball_vx
        self.ball_y += self.ball_vy
        if self.ball_y - BALL < AREA_Y or self.ball_y + BALL > AREA_Y + AREA_SIZE:
            self.ball_vy *= -1
        ball = (int(self.ball_x - BALL / 2), int(self.ball_y - BALL / 2), BALL, BALL)
        if rects_overlap(ball, (AGENT_X, int(self.agent_y), PADDLE_W, PADDLE_H)) and self.ball_vx < 0:
            self.ball_vx *= -1
        if rects_overlap(ball, (OPPONENT_X, int(self.opponent_y), PADDLE_W, PADDLE_H)) and self.ball_vx > 0:
            self.ball_vx *= -1
        reward = 0.0
        if self.ball_x < AREA_X:
            reward, self.opponent_score = -1.0, self.opponent_score + 1
            self.serve()
        elif self.ball_x > AREA_X + AREA_SIZE:
            reward, self.agent_score = 1.0, self.agent_score + 1
            self.serve()
        return reward, 0.0

    def observation(self) -> np.ndarray:
        return np.array(
            [self.ball_x / WIDTH, self.ball_y / HEIGHT, self.ball_vx / BALL_SPEED, self.ball_vy / BALL_SPEED,
             self.agent_y / HEIGHT, self.opponent_y / HEIGHT],
            dtype=np.float32,
        )  # fmt: skip

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw(self, surface) -> None:
        pygame = import_pygame()
        surface.fill((0, 0, 0))
        pygame.draw.rect(surface, (255, 255, 255), (AREA_X, AREA_Y, AREA_SIZE, AREA_SIZE), 2)
        pygame.draw.rect(surface, (255, 140, 0), (AGENT_X, int(self.agent_y), PADDLE_W, PADDLE_H))
        pygame.draw.rect(surface, (180, 180, 180), (OPPONENT_X, int(self.opponent_y), PADDLE_W, PADDLE_H))
        ball = (int(self.ball_x - BALL / 2), int(self.ball_y - BALL / 2), BALL, BALL)
        pygame.draw.rect(surface, (255, 255, 255), ball)
        if getattr(self, "font", None) is None:
            pygame.font.init()
            self.font = pygame.font.Font(None, 26)  # pygame's bundled font: no system font lookup
        font = self.font
        mine = font.render(str(self.agent_score), True, (255, 140, 0))
        theirs = font.render(str(self.opponent_score), True, (180, 180, 180))
        surface.blit(mine, (AGENT_X + PADDLE_W, AREA_Y - 22))
        surface.blit(theirs, (OPPONENT_X - theirs.get_width(), AREA_Y - 22))
