"""Landing (MMBench `pygame-landing`): a helicopter under gravity that must set down on the deck of a ship
sailing back and forth along the bottom of the screen, and stay there.

Facts (MMBench `tasks/pygame/landing.py`): helicopter box 28 x 18 px; each step the velocity gains
action * 0.6 px/step and gravity 0.2 px/step (down), moves the box, then decays by 0.96, and the box is kept
on screen. The deck is a 70 x 12 px box centred at y = 189 (the sea starts at y = 179) that sails at
1.4 + U(-0.3, 0.3) px/step in a random direction from x = 74 and turns at the screen edges. An overlapping
helicopter is pushed out of the deck along the axis of least penetration (landing on top also kills the
downward speed and brakes the horizontal one by 10 %). The skids touch the deck when the box's bottom is
within 3 px of the deck top and it overlaps the deck by more than 4 px on each side; while touching, the
horizontal speed blends 30 % towards the ship's, and once both the vertical speed and the speed relative to
the ship are below 0.2 the helicopter is latched to the deck (it rides with the ship until the skids leave
it). Reward per step: while touching, 0.1 (deck edge) to 1.0 (deck centre) by the horizontal offset of the box
centres; -0.001 * downward speed; at touchdown -min(10, 2 * downward speed before contact); -0.5 while the box
centre is below the deck top, else 0.025 * (1 - |dx| / 35) + 0.1 * (1 - |dy| / 224) for the centre offsets to
the deck's centre. Score = clip(R / 200, 0, 1). Observation (7): helicopter position / 224, velocity / 10,
deck centre / 224, ship velocity / 5. Start: position U(12, 36)^2 px, velocity U(-0.3, 0.3)^2, then the ship's
direction and speed and 40 star positions (decoration, drawn from the game's generator as in MMBench).
Arithmetic keeps MMBench's types: the velocity turns float32 with the first float32 thrust and back to float64
when the deck latch sets it to the ship's speed. MMBench's constructor plays one unseeded episode start
(mirrored: `reset_on_construction`); nothing of it survives the next reset.
"""

from __future__ import annotations

import numpy as np

from suites.pygame.base import HEIGHT, WIDTH, Game, import_pygame, rects_overlap

THRUST, DAMPING, GRAVITY = 0.6, 0.96, 0.20
HELI_W, HELI_H = 28, 18
SEA_Y = int(HEIGHT * 0.80)  # the water line; the deck rides 10 px below it
DECK_W, DECK_H, DECK_Y = 70, 12, SEA_Y + 10
DECK_TOP = int(DECK_Y - DECK_H // 2)
SHIP_START_X, SHIP_SPEED = WIDTH // 3, 1.4
SKID_TOLERANCE, SKID_INSET = (
    3,
    4,
)  # px: how close to the deck top, and how far inside its ends, the skids touch
BLEND, LATCH_SPEED = 0.30, 0.20
EDGE_REWARD, CENTRE_REWARD = 0.1, 1.0
DOWN_SPEED_COST, IMPACT_SCALE, IMPACT_CAP = 0.001, 2.0, 10.0
BELOW_DECK_COST, PROXIMITY = 0.5, 0.025
STARS = 40


class Landing(Game):
    obs_dim, action_dim = 7, 2
    reset_on_construction = True

    def new_episode(self) -> None:
        rng = self.np_random
        self.heli_x, self.heli_y = rng.uniform(12, 36), rng.uniform(12, 36)
        self.vel_x, self.vel_y = rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)
        self.ship_x = SHIP_START_X
        self.ship_dir = 1 if rng.random() < 0.5 else -1
        self.ship_speed = SHIP_SPEED + rng.uniform(-0.3, 0.3)
        self.stars = [(rng.uniform(0, WIDTH), rng.uniform(0, SEA_Y)) for _ in range(STARS)]
        self.touching = self.was_touching = self.latched = False

    def deck_box(self) -> tuple[int, int, int, int]:
        return int(self.ship_x - DECK_W // 2), DECK_TOP, DECK_W, DECK_H

    def push_out_of_deck(self, heli: tuple[int, int, int, int], deck: tuple[int, int, int, int]) -> None:
        """Moves an overlapping helicopter out of the deck along the axis it penetrates least."""
        (hx, hy, _, _), (dx, dy, _, _) = heli, deck
        depth_x = min(hx + HELI_W - dx, dx + DECK_W - hx)
        depth_y = min(hy + HELI_H - dy, dy + DECK_H - hy)
        if depth_y <= depth_x:
            if hy + HELI_H // 2 < dy + DECK_H // 2:  # from above: it lands
                self.heli_y = dy - HELI_H
                self.vel_y = min(0.0, self.vel_y)
                self.vel_x *= 0.90
            else:
                self.heli_y = dy + DECK_H
                self.vel_y = max(0.0, self.vel_y)
        elif hx + HELI_W // 2 < dx + DECK_W // 2:
            self.heli_x = dx - HELI_W
            self.vel_x = min(0.0, self.vel_x)
        else:
            self.heli_x = dx + DECK_W
            self.vel_x = max(0.0, self.vel_x)

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        action = np.clip(action, -1, 1)
        self.vel_x += action[0] * THRUST
        self.vel_y += action[1] * THRUST
        self.vel_y += GRAVITY
        self.heli_x += self.vel_x
        self.heli_y += self.vel_y
        self.vel_x *= DAMPING
        self.vel_y *= DAMPING
        self.heli_x = np.clip(self.heli_x, 0, WIDTH - HELI_W)
        self.heli_y = np.clip(self.heli_y, 0, HEIGHT - HELI_H)

        self.ship_x += self.ship_dir * self.ship_speed
        if self.ship_x - DECK_W // 2 <= 0:
            self.ship_x, self.ship_dir = DECK_W // 2, 1
        elif self.ship_x + DECK_W // 2 >= WIDTH:
            self.ship_x, self.ship_dir = WIDTH - DECK_W // 2, -1

        deck = self.deck_box()
        heli = (int(self.heli_x), int(self.heli_y), HELI_W, HELI_H)
        falling_speed = float(self.vel_y)  # before the deck stops it: the touchdown's impact
        if rects_overlap(heli, deck):
            self.push_out_of_deck(heli, deck)
            heli = (int(self.heli_x), int(self.heli_y), HELI_W, HELI_H)

        hx, hy = heli[0], heli[1]
        deck_x = deck[0]
        self.touching = (
            hx + HELI_W > deck_x + SKID_INSET
            and hx < deck_x + DECK_W - SKID_INSET
            and DECK_TOP - SKID_TOLERANCE <= hy + HELI_H <= DECK_TOP + SKID_TOLERANCE
        )
        ship_vx = self.ship_dir * self.ship_speed
        if self.touching:
            self.vel_x = (1 - BLEND) * self.vel_x + BLEND * ship_vx
            if abs(self.vel_y) < LATCH_SPEED and abs(self.vel_x - ship_vx) < LATCH_SPEED:
                self.latched = True
        else:
            self.latched = False
        if self.latched:  # rides with the ship; the reward below still sees the box before this
            self.vel_x = ship_vx
            self.vel_y = min(0.0, self.vel_y)
            self.heli_y = DECK_TOP - HELI_H

        centre_dx = abs(hx + HELI_W // 2 - (deck_x + DECK_W // 2))
        centre_y = hy + HELI_H // 2
        reward = 0.0
        if self.touching:
            off_centre = np.clip(centre_dx / (DECK_W * 0.5), 0.0, 1.0)
            reward += float(EDGE_REWARD + (CENTRE_REWARD - EDGE_REWARD) * (1.0 - off_centre))
        if self.vel_y > 0.0:
            reward -= DOWN_SPEED_COST * float(self.vel_y)
        if self.touching and not self.was_touching:
            reward -= min(IMPACT_CAP, IMPACT_SCALE * max(0.0, falling_speed))
        if centre_y > DECK_TOP:
            reward -= BELOW_DECK_COST
        else:  # guide an airborne helicopter towards the deck
            off_x = np.clip(centre_dx / (DECK_W * 0.5), 0.0, 1.0)
            off_y = np.clip(abs(centre_y - (DECK_TOP + DECK_H // 2)) / HEIGHT, 0.0, 1.0)
            reward += PROXIMITY * (1.0 - off_x)
            reward += 4 * PROXIMITY * (1.0 - off_y)
        self.was_touching = self.touching
        return reward, 0.0

    def observation(self) -> np.ndarray:
        return np.array(
            [self.heli_x / WIDTH, self.heli_y / HEIGHT, self.vel_x / 10.0, self.vel_y / 10.0,
             self.ship_x / WIDTH, DECK_Y / HEIGHT, (self.ship_dir * self.ship_speed) / 5.0],
            dtype=np.float32,
        )  # fmt: skip

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw(self, surface) -> None:
        pygame = import_pygame()
        surface.fill((150, 190, 255))
        pygame.draw.rect(surface, (50, 120, 200), (0, SEA_Y, WIDTH, HEIGHT - SEA_Y))
        for sx, sy in self.stars:
            pygame.draw.circle(surface, (240, 240, 255), (int(sx), int(sy)), 1)
        left, top, w, h = self.deck_box()
        bottom = top + h
        hull = [(left, bottom), (left + w, bottom), (left + w - 10, bottom + 16), (left + 10, bottom + 16)]
        pygame.draw.polygon(surface, (120, 120, 140), hull)
        bow_x = left + w if self.ship_dir > 0 else left
        bow_tip = bow_x + (10 if self.ship_dir > 0 else -10)
        pygame.draw.polygon(
            surface, (240, 240, 240), [(bow_x, top), (bow_tip, top + h // 2), (bow_x, bottom)]
        )
        pygame.draw.rect(surface, (240, 240, 240), (left, top, w, h))
        pygame.draw.rect(surface, (180, 180, 180), (left, top, w, h), 2)
        cabin_x = left + 6 if self.ship_dir > 0 else left + w - 24  # the cabin sits at the stern
        pygame.draw.rect(surface, (230, 230, 235), (cabin_x, top - 12, 18, 12))
        flag_x = left + w // 2  # the deck centre, where the reward peaks
        pygame.draw.line(surface, (70, 70, 70), (flag_x, top), (flag_x, top - 10), 2)
        pygame.draw.polygon(
            surface, (220, 40, 40), [(flag_x, top - 10), (flag_x + 8, top - 7), (flag_x, top - 4)]
        )
        x, y = int(self.heli_x), int(self.heli_y)
        body = [
            (x, y + HELI_H // 2),
            (x + HELI_W - 6, y),
            (x + HELI_W, y + HELI_H // 2),
            (x + HELI_W - 6, y + HELI_H),
        ]
        pygame.draw.polygon(surface, (180, 200, 220), body)
        pygame.draw.polygon(surface, (90, 120, 180), body, 2)
        pygame.draw.line(surface, (90, 120, 180), (x + 6, y + HELI_H // 2), (x - 8, y + HELI_H // 2), 2)
        pygame.draw.line(surface, (80, 80, 80), (x + 4, y + HELI_H), (x + HELI_W - 8, y + HELI_H), 3)
        pygame.draw.line(
            surface, (50, 50, 50), (x + HELI_W // 2 - 16, y - 3), (x + HELI_W // 2 + 16, y - 3), 2
        )
        if self.touching:  # a green tint while the skids touch the deck
            tint = pygame.Surface((WIDTH, HEIGHT), pygame.SRCALPHA)
            tint.fill((80, 220, 120, 40))
            surface.blit(tint, (0, 0))
