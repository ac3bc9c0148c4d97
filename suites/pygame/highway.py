"""Highway (MMBench `pygame-highway`): a car on a five-lane road that scrolls towards it, steered in two
dimensions past oncoming blue and yellow cars and green trucks; touching one drags the car along with it for a
few steps.

Facts (MMBench `tasks/pygame/highway.py`): road y = 18..206 in five 37.6 px lanes; the agent's car (28 x 18
px) starts at x = U(20, 60) centred on one of the three middle lanes with a velocity of U(+-0.2) px/step; each
step the velocity gains action * 0.65, moves the car, then decays by 0.95, and the car is kept on the road and
screen. Four car slots; at most 1 + 3 t / 499 cars (rounded down) drive at a time, so 1 at first and 4 at the
last step. A car's kind is uniform among blue, yellow and truck (56 px long, the others 28 px); it takes the
first of 8 random lanes with no car within (longer length + 18) px of its spawn x (264 + offsets for the first
at the episode start, else 244-284 px); a slot that drove off waits 4-10 steps, one whose spawn failed tries
again next step. Cars move 6 px/step; a yellow car 7.2 unless it is within its length of a car ahead, and
never closer than 1 px behind it. Touching a car (integer boxes) costs 1 and sticks the agent's car to its
front for 5 steps (or until either would leave the screen on the left), then the agent's car stops and the
other car leaves the road. Reward per step, besides the crashes: 0.01 exp(-(distance to the nearest lane
centre / 18.8)^2); +0.01 with no car ahead in the agent's lane, 0.005 with the nearest one at least 84 px
ahead, else -0.02 (1 - gap / 84); and -0.0005 |action|^2; score = clip(R / 10, 0, 1). Observation (24): the
car's x / 224 and centre y / 224, velocity / 10, the crash flag (below), the gap to the next car ahead in its
lane and in the lanes on either side (/ 224, clipped to [0, 1]; -1 when there is none), whether those side
lanes are clear for 70 px ahead (0 for a lane off the road), the offset from its lane's centre / 18.8 (clipped
to [-1, 1]), its lane / 4; then per slot the car's x / 224, centre y / 224 and truck flag, or -1s.

Deliberate deviation: MMBench counts the crash flag (3 at a crash, shown as `flag / 3`) down only while it
draws frames, so in its state rollouts (and the fixture) the flag stays 1 from an episode's first crash to its
end. Here the flag always behaves that way, and the frame's red flash keeps its own count, so a state rollout
is the same whether or not frames are drawn. MMBench's constructor plays one unseeded episode start, which
leaves nothing behind (the episode start sets every field again).
"""

from __future__ import annotations

import numpy as np

from suites.pygame.base import HEIGHT, WIDTH, Game, import_pygame, rects_overlap

THRUST, DAMPING, SCROLL = 0.65, 0.95, 6
LANES, ROAD_TOP, ROAD_BOTTOM = 5, 18, HEIGHT - 18
LANE_H = (ROAD_BOTTOM - ROAD_TOP) / LANES
LANE_CENTRES = [ROAD_TOP + (i + 0.5) * LANE_H for i in range(LANES)]
CAR_LEN, CAR_H = 28, 18  # the agent's car and the base size of the others
KINDS = (("blue", (95, 135, 212), 1.0), ("yellow", (227, 188, 34), 1.0), ("truck", (82, 140, 66), 2.0))
SLOTS, SPAWN_GAP, SPAWN_TRIES = 4, 18, 8
CLEAR_WINDOW = int(CAR_LEN * 2.5)  # "side lane clear" looks this far ahead
STICK_STEPS, CRASH_FLAG = 5, 3
LANE_BONUS, CLEAR_BONUS, CLOSE_PENALTY, CLOSE_DIST, ACTION_COST = 0.01, 0.01, 0.02, CAR_LEN * 3, 0.0005
EPISODE_STEPS = 500  # the schedule of how many cars drive at once spans MMBench's episode


class Car:
    """One of the four car slots."""

    def __init__(self, respawn: int):
        self.active, self.x, self.y, self.length, self.kind = False, 0.0, 0.0, CAR_LEN, 0
        self.lane, self.respawn, self.stick = 0, respawn, 0  # stick: steps left dragging the agent's car

    @property
    def yellow(self) -> bool:
        return KINDS[self.kind][0] == "yellow"


def cars_allowed(step: int) -> int:
    progress = np.clip(step / max(1, EPISODE_STEPS - 1), 0.0, 1.0)
    return int(np.floor(1 + (SLOTS - 1) * progress + 1e-9))


class Highway(Game):
    obs_dim, action_dim = 24, 2

    def new_episode(self) -> None:
        rng = self.np_random
        self.x = rng.uniform(20, 60)
        self.y = LANE_CENTRES[rng.integers(1, LANES - 1)] - CAR_H / 2
        self.vx, self.vy = rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2)
        self.crash_flag, self.crashes, self.stuck_to = 0, 0, None
        self.cars = [Car(int(rng.integers(0, 7))) for _ in range(SLOTS)]
        spawned, offset = 0, 0.0
        while spawned < cars_allowed(0):  # the first cars enter in a row just right of the screen
            if self.spawn(self.cars[spawned], WIDTH + 40 + offset):
                spawned, offset = spawned + 1, offset + CAR_LEN * 2.5
            else:
                offset += CAR_LEN * 1.0

    def spawn(self, car: Car, x: float | None = None) -> bool:
        rng = self.np_random
        kind = int(rng.integers(0, len(KINDS)))
        length = int(CAR_LEN * KINDS[kind][2])
        for _ in range(SPAWN_TRIES):
            lane = int(rng.integers(0, LANES))
            spawn_x = x if x is not None else WIDTH + float(rng.uniform(20, 60))
            if all(
                not (o.active and o.lane == lane and abs(o.x - spawn_x) < max(length, o.length) + SPAWN_GAP)
                for o in self.cars
            ):
                car.active, car.lane, car.length, car.kind, car.x = True, lane, length, kind, spawn_x
                car.y, car.respawn, car.stick = LANE_CENTRES[lane] - CAR_H / 2, 0, 0
                return True
        return False

    def retire(self, car: Car) -> None:
        car.active, car.respawn, car.stick = False, int(self.np_random.integers(4, 11)), 0

    def nearest_ahead(self, car: Car) -> tuple[Car | None, float | None]:
        """The closest active car in front of `car` (smaller x) in its lane, and the gap between them."""
        best, best_gap = None, None
        for o in self.cars:
            if o.active and o is not car and o.lane == car.lane and o.x < car.x:
                gap = car.x - (o.x + o.length)
                if gap >= 0 and (best_gap is None or gap < best_gap):
                    best, best_gap = o, gap
        return best, best_gap

    def speed(self, car: Car) -> float:
        if not car.yellow:
            return SCROLL
        ahead, gap = self.nearest_ahead(car)
        if ahead is not None and gap <= max(car.length, ahead.length):
            return SCROLL  # it slows down behind another car
        return SCROLL * 1.2

    def drag(self) -> None:
        """The stuck car pushes the agent's car along its front; the stick ends early near the left edge."""
        car = self.cars[self.stuck_to]
        if not car.active:
            return
        speed = self.speed(car)
        car_x = car.x - speed
        limit = car_x - CAR_LEN + 1  # the agent's car stays just in front of it
        agent_x = self.x - speed
        if agent_x < 0 or limit < 0:
            self.retire(car)
            self.vx, self.vy, self.stuck_to = 0.0, 0.0, None
            return
        ahead, _ = self.nearest_ahead(car)
        if car.yellow and ahead is not None:
            car_x = max(car_x, ahead.x + ahead.length + 1)
        car.x = car_x
        car.stick -= 1
        self.x = limit if agent_x > limit else agent_x
        if car.x + car.length < 0 or car.stick <= 0:
            self.retire(car)
            self.vx, self.vy, self.stuck_to = 0.0, 0.0, None

    def lane_index(self) -> int:
        centre = self.y + CAR_H / 2
        return int(np.argmin([abs(centre - c) for c in LANE_CENTRES]))

    def gap_ahead(self, lane: int) -> float | None:
        """From the agent's front to the nearest car in `lane` ahead of it; None when there is none."""
        if not 0 <= lane < LANES:
            return None
        front, best = self.x + CAR_LEN, None
        for car in self.cars:
            if (
                car.active
                and car.lane == lane
                and car.x - front >= 0
                and (best is None or car.x - front < best)
            ):
                best = car.x - front
        return best

    def lane_clear(self, lane: int) -> float:
        if not 0 <= lane < LANES:
            return 0.0
        front = self.x + CAR_LEN
        blocked = any(c.active and c.lane == lane and 0 <= c.x - front <= CLEAR_WINDOW for c in self.cars)
        return 0.0 if blocked else 1.0

    def advance(self, action: np.ndarray) -> tuple[float, float]:
        action = np.clip(action, -1.0, 1.0)
        self.vx += action[0] * THRUST
        self.vy += action[1] * THRUST
        self.x += self.vx
        self.y += self.vy
        self.vx *= DAMPING
        self.vy *= DAMPING
        self.x = np.clip(self.x, 0, WIDTH - CAR_LEN)
        self.y = np.clip(self.y, ROAD_TOP, ROAD_BOTTOM - CAR_H)
        reward, allowed = 0.0, cars_allowed(self.steps)
        if self.stuck_to is not None:
            self.drag()
        agent = (int(self.x), int(self.y), CAR_LEN, CAR_H)
        driving = 0
        for i, car in enumerate(self.cars):
            if not car.active:
                car.respawn = max(car.respawn - 1, 0)
                if car.respawn == 0 and driving < allowed:
                    if self.spawn(car):
                        driving += 1
                    else:
                        car.respawn = 1  # try again next step
                continue
            driving += 1
            if i == self.stuck_to:
                continue  # moved by the drag
            new_x = car.x - self.speed(car)
            ahead, _ = self.nearest_ahead(car)
            if car.yellow and ahead is not None:
                new_x = max(new_x, ahead.x + ahead.length + 1)  # keep a 1 px gap
            car.x = new_x
            if self.stuck_to is None and rects_overlap(
                agent, (int(car.x), int(car.y), int(car.length), CAR_H)
            ):
                car.stick, self.stuck_to, self.crash_flag = STICK_STEPS, i, CRASH_FLAG
                self.crashes += 1
                reward -= 1.0
            if car.stick == 0 and car.x + car.length < 0:
                self.retire(car)

        centre = self.y + CAR_H / 2
        off_centre = min(abs(centre - c) for c in LANE_CENTRES) / (0.5 * LANE_H)
        lane_bonus = LANE_BONUS * float(np.exp(-off_centre * off_centre))
        gap = self.gap_ahead(self.lane_index())
        if gap is None:
            clear = CLEAR_BONUS
        elif gap < CLOSE_DIST:
            clear = -CLOSE_PENALTY * (1.0 - gap / CLOSE_DIST)
        else:
            clear = 0.5 * CLEAR_BONUS
        smooth = -ACTION_COST * float(np.dot(action, action))
        reward += lane_bonus + clear + smooth
        return reward, 0.0

    def observation(self) -> np.ndarray:
        lane = self.lane_index()
        offset = float(np.clip((self.y + CAR_H / 2 - LANE_CENTRES[lane]) / (0.5 * LANE_H), -1.0, 1.0))

        def scaled(gap):
            return -1.0 if gap is None else float(np.clip(gap / WIDTH, 0.0, 1.0))

        side_gaps = [scaled(self.gap_ahead(lane - 1)), scaled(self.gap_ahead(lane + 1))]
        obs = [self.x / WIDTH, (self.y + CAR_H / 2) / HEIGHT, self.vx / 10.0, self.vy / 10.0]
        obs += [self.crash_flag / CRASH_FLAG, scaled(self.gap_ahead(lane))]
        obs += [self.lane_clear(lane - 1), self.lane_clear(lane + 1), *side_gaps, offset, lane / (LANES - 1)]
        for car in self.cars:
            truck = 1.0 if KINDS[car.kind][2] > 1.0 else 0.0
            obs += [car.x / WIDTH, (car.y + CAR_H / 2) / HEIGHT, truck] if car.active else [-1.0, -1.0, -1.0]
        return np.array(obs, dtype=np.float32)

    # ---- rendering --------------------------------------------------------------------------------------------
    def draw_car(self, surface, box, color, edge) -> None:
        pygame = import_pygame()
        pygame.draw.rect(surface, color, box)
        pygame.draw.rect(surface, edge, box, 2)
        x, y, w, h = box
        for wx in (x + int(w * 0.22), x + w - int(w * 0.22)):
            for wy in (y + 2, y + h - 2):
                pygame.draw.circle(surface, (20, 20, 20), (wx, wy), max(2, int(h * 0.12)))

    def draw(self, surface) -> None:
        pygame = import_pygame()
        surface.fill((97, 133, 80))
        pygame.draw.rect(surface, (60, 60, 60), (0, ROAD_TOP, WIDTH, ROAD_BOTTOM - ROAD_TOP))
        dash, gap = 14, 10
        for k in range(1, LANES):
            y = int(ROAD_TOP + k * LANE_H)
            for x in range(-((self.steps * SCROLL) % (dash + gap)), WIDTH, dash + gap):
                pygame.draw.line(surface, (220, 220, 220), (x, y), (x + dash, y), 2)
        for y in (ROAD_TOP, ROAD_BOTTOM):
            pygame.draw.line(surface, (200, 200, 200), (0, y), (WIDTH, y), 2)
        for car in self.cars:
            if car.active:
                box = (int(car.x), int(car.y), int(car.length), CAR_H)
                self.draw_car(surface, box, KINDS[car.kind][1], (40, 40, 40))
        box = (int(self.x), int(self.y), CAR_LEN, CAR_H)
        self.draw_car(surface, box, (220, 60, 60), (120, 20, 20))
        layer = pygame.Surface((WIDTH, HEIGHT), pygame.SRCALPHA)
        front, mid = box[0] + CAR_LEN + 4, box[1] + CAR_H // 2  # a see-through arrow ahead of the car
        pygame.draw.polygon(layer, (220, 60, 60, 128), [(front + 8, mid), (front, mid - 4), (front, mid + 4)])
        surface.blit(layer, (0, 0))
        if self.crashes != getattr(self, "flash_seen", 0):  # a new crash: flash the next few frames
            self.flash_seen, self.flash_frames = self.crashes, CRASH_FLAG
        if getattr(self, "flash_frames", 0) > 0:
            self.flash_frames -= 1
            tint = pygame.Surface((WIDTH, HEIGHT), pygame.SRCALPHA)
            tint.fill((220, 60, 60, 50))
            surface.blit(tint, (0, 0))
