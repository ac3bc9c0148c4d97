"""Box2D tasks as MMBench runs them (nicklashansen/newt `tdmpc2/envs/box2d.py`, `tasks/bipedal_walker.py`,
`tasks/lunarlander.py`, commit 75def92), on gymnasium 1.4.0 with Box2D 2.3.10 (`gymnasium[box2d]`).

| task                     | env                                    | obs | act | sub-step reward    | score |
|--------------------------|----------------------------------------|-----|-----|--------------------|-------|
| bipedal-walker-<terrain> | gymnasium's BipedalWalker, own terrain | 24  | 4   | clip(r, -1, 10)    | R/250 |
| lunarlander-land         | MMBench's LunarLander (below)          | 8   | 2   | clip(r, -5, 10)/20 | R/500 |
| lunarlander-hover        | ... with a goal point above the pad    | 10  | 2   | r in [0, 1]        | R/500 |
| lunarlander-takeoff      | ... start on the pad, goal in the sky  | 10  | 2   | r in [0, 1]        | R/500 |

Every task: 250 agent steps of action repeat 2 (the shaped sub-step rewards are summed), score clipped to
[0, 1], discount 0.99 (tasks.json), no success notion. Neither a fallen walker nor a crashed or resting lander
ends the episode: MMBench drops `terminated`, and the body keeps stepping until the time limit (a fallen
walker earns -1 per sub-step: gymnasium's -100, clipped).

Walker. MMBench subclasses gymnasium's BipedalWalker (never hardcore) and replaces its terrain with one of
five: flat; uneven and rugged (gymnasium's random walk of the ground height with MMBench's damping, pull and
noise, clamped to [1, 5.5]); hills (a sine wave of random offset, amplitude and wavelength); obstacles (the
random walk between stumps and pits of MMBench's sizes). At import it also sets gymnasium's module globals
SCALE = 15 and VIEWPORT_W = VIEWPORT_H = 224. Constants gymnasium derived from them at its own import (terrain
step, lidar range, body shapes) keep their SCALE = 30 values, but whatever reads SCALE at run time sees 15:
the forward reward 130 x / SCALE doubles, the observed hull velocity is scaled by 224 / 15 (not 600 / 30 and
400 / 30) and the terrain noise is divided by 15. Patching gymnasium's module would change its own
BipedalWalker for everyone in the process, so only our subclass sees those values: its `step` and
`_generate_clouds` are gymnasium's own functions run against a copy of the module's namespace holding
MMBench's three values (`_with_constants`). gymnasium's module stays untouched. The terrains are written here
from MMBench's rules.

Lander. MMBench's LunarLander is its own edit of gymnasium's (continuous actions only): a 400 x 400 viewport
(not 600 x 400), 7 or 9 terrain chunks (not 11), a start 20% lower with +-5% noise on x and y, an initial push
of up to 600 (not 1000). Here it subclasses gymnasium's LunarLander: terrain and lander are built from those
rules; engines, world step and the 8-d observation are gymnasium's `step` run with MMBench's viewport (as
above); the rewards are MMBench's, computed from that float32 observation (land: gymnasium's shaping and fuel
cost, -100 on a crash or leaving the screen, +100 at rest; hover and takeoff: 1 - |lander - goal| / 6 minus
fuel, 0 at or below pad height, clipped to [0, 1]). Hover draws the goal within +-1 of a point above the pad;
takeoff starts on the pad, pushed down, lets the lander settle for 5 steps and draws the goal in the upper
sky; both append the goal's offset (scaled like the position) to the observation. A reset ends, as in
gymnasium, with one zero-action step whose observation is the first one.

Randomness. Terrain, start push, lander noise, goals and engine dispersion come from the env's generator
(`reset(seed)`). MMBench draws its random colours (sky, ground, lander; only ever rendered) and the hills'
offset, amplitude and wavelength from numpy's *global* legacy RNG. Here each env owns a
`np.random.RandomState` for those draws (the same calls in the same order), seeded with the env's seed, again
on `reset(seed=s)`. A fresh `RandomState(s)` is the stream `np.random.seed(s)` gives, so the fixture protocol
(global seed s, then `reset(seed=s)`) reproduces MMBench's numbers, envs of one vector env draw distinct
reproducible streams, and the caller's global RNG is never touched. `reset()` continues both streams (the
first reset of a new env uses the construction seed).

Deliberate deviations (none changes an observation, reward or score): envs are built with `render_mode=None`,
so the lander makes no exhaust particles (decoration in their own Box2D islands, which MMBench's rgb_array
mode creates and, never rendering in state runs, never removes) and no frame is ever drawn (no pygame display;
MMBench's recoloured 224 x 224 frames are not reproduced). MMBench pins gymnasium 0.29.1, whose Box2D envs
differ from 1.4.0's only in typing and comments; the fixture (tests/data/mmbench_box2d_reference_rollouts.*)
was recorded on 1.4.0.
"""

from __future__ import annotations

import functools
import types

import numpy as np

from suites import TaskSpec, require

SUITE = "box2d"
PIP = "gymnasium[box2d]==1.4.0"
EPISODE_LENGTH, ACTION_REPEAT, DISCOUNT = 250, 2, 0.99
WALKER_SCALE, WALKER_VIEWPORT = 15.0, 224  # the values MMBench writes into gymnasium's bipedal_walker module
LANDER_VIEWPORT = 400  # MMBench's LunarLander is 400 x 400 (gymnasium's 600 x 400)
LANDER_INITIAL_PUSH = 600.0  # bound of the random initial force (gymnasium: 1000)
TAKEOFF_SETTLE_STEPS = 5

BODIES = {
    "walker": (
        "A planar two-legged walker with a hull and motorised hip and knee joints on both legs, sensing its "
        "hull motion, joint states, foot contacts and ten lidar ranges ahead of it."
    ),
    "lander": (
        "A planar lunar lander with a throttled main engine and two side thrusters, sensing its position, "
        "velocity, tilt and whether each leg touches the ground."
    ),
}

# MMBench TASK_SET order: (name, native_id = "<body>/<variant>", goal, obs_dim, action_dim, score divisor)
TASKS = [
    ("bipedal-walker-flat", "walker/flat",
     "Walk forward as fast as possible across flat ground.", 24, 4, 250),
    ("bipedal-walker-uneven", "walker/uneven",
     "Walk forward as fast as possible over gently uneven ground.", 24, 4, 250),
    ("bipedal-walker-rugged", "walker/rugged",
     "Walk forward as fast as possible over steep, rugged ground.", 24, 4, 250),
    ("bipedal-walker-hills", "walker/hills",
     "Walk forward as fast as possible over rolling hills.", 24, 4, 250),
    ("bipedal-walker-obstacles", "walker/obstacles",
     "Walk forward as fast as possible past stumps and pits.", 24, 4, 250),
    ("lunarlander-land", "lander/land",
     "Touch down gently on the landing pad between the two flags.", 8, 2, 500),
    ("lunarlander-hover", "lander/hover",
     "Fly to a target point above the landing pad and hold position there.", 10, 2, 500),
    ("lunarlander-takeoff", "lander/takeoff",
     "Lift off from the landing pad and fly to a target point high in the sky.", 10, 2, 500),
]  # fmt: skip

# per sub-step reward shaping of MMBench's Box2D wrapper: (low, high, divisor) of clip(r, low, high) / divisor
REWARD_SHAPING = {"walker": (-1.0, 10.0, 1.0), "land": (-5.0, 10.0, 20.0)}

# MMBench's ground colours (one is drawn per reset). Only the green channel matters here: it is the low bound
# of a global-RNG draw per terrain edge, and so decides where MMBench's stream stands after a reset
GROUND_PALETTE = np.array([
    [102, 153, 76], [94, 163, 60], [80, 120, 58], [119, 125, 58], [181, 149, 101], [194, 160, 134],
    [181, 130, 91], [122, 176, 114], [128, 191, 128], [143, 194, 143], [155, 166, 123], [125, 87, 57],
    [133, 111, 94], [145, 120, 120], [184, 165, 128], [200, 180, 150], [96, 158, 102],
])  # fmt: skip
GROUND_COLOUR_SPREAD = 15


def specs() -> list[TaskSpec]:
    return [
        TaskSpec(
            name,
            SUITE,
            BODIES[native_id.split("/")[0]],
            goal,
            obs_dim,
            action_dim,
            EPISODE_LENGTH,
            ACTION_REPEAT,
            DISCOUNT,
            (0.0, float(divisor)),
            native_id,
        )
        for name, native_id, goal, obs_dim, action_dim, divisor in TASKS
    ]


def _with_constants(function, module, **constants):
    """`function` (a method of `module`'s env) running against a copy of `module`'s globals with `constants`
    replaced: it sees what it would see after MMBench's assignment to the module globals, while the module
    itself, and every other user of it, keeps its own values."""
    namespace = dict(vars(module), **constants)
    rebound = types.FunctionType(
        function.__code__, namespace, function.__name__, function.__defaults__, function.__closure__
    )
    rebound.__kwdefaults__ = function.__kwdefaults__
    return rebound


@functools.cache
def _walker_classes() -> dict[str, type]:
    import gymnasium.envs.box2d.bipedal_walker as stock

    # gymnasium's import-time constants, which MMBench's patch does not reach
    terrain_step, terrain_length, terrain_height = (
        stock.TERRAIN_STEP,
        stock.TERRAIN_LENGTH,
        stock.TERRAIN_HEIGHT,
    )
    mmbench_view = {"SCALE": WALKER_SCALE, "VIEWPORT_W": WALKER_VIEWPORT, "VIEWPORT_H": WALKER_VIEWPORT}

    class MMBenchWalker(stock.BipedalWalker):
        """gymnasium's walker on an MMBench terrain, seeing SCALE and the viewport as MMBench set them."""

        step = _with_constants(stock.BipedalWalker.step, stock, **mmbench_view)
        render_frame = _with_constants(stock.BipedalWalker.render, stock, **mmbench_view)
        _generate_clouds = _with_constants(stock.BipedalWalker._generate_clouds, stock, **mmbench_view)

        def __init__(self, global_rng: np.random.RandomState):
            super().__init__(render_mode=None, hardcore=False)
            self.global_rng = global_rng  # stands in for numpy's global RNG, which MMBench draws from

        def reset(self, *, seed=None, options=None):
            rng = self.global_rng  # sky and cloud tints come first, before gymnasium's reset
            sky = rng.randint(-7, 7, size=3) + rng.randint(-7, 7, size=1)
            cloud = rng.randint(-4, 4, size=3) + rng.randint(-4, 4, size=1) + (0.5 * sky).astype(int)
            self.sky_color = np.clip(np.array([215, 215, 252]) + sky, 0, 255)
            self.cloud_color = np.clip(np.array([247, 247, 247]) + cloud, 0, 255)
            return super().reset(seed=seed, options=options)

        def _generate_terrain(self, hardcore):
            self.terrain_x = [i * terrain_step for i in range(terrain_length)]
            self.terrain_y = self._ground_heights()
            self._add_ground_edges()

        def _ground_heights(self) -> list[float]:
            raise NotImplementedError

        def _random_walk(self, damping: float, pull: float, noise: float, floor: float, start_pad: int):
            """gymnasium's ground: a damped velocity pulled back to the start height, kicked by uniform noise
            after the start pad; one height per terrain point, clamped to [floor, 5.5]."""
            velocity, y, heights = 0.0, terrain_height, []
            for i in range(terrain_length):
                velocity = damping * velocity + pull * np.sign(terrain_height - y)
                if i > start_pad:
                    velocity += noise * self.np_random.uniform(-1, 1) / WALKER_SCALE
                y = max(floor, min(y + velocity, 5.5))
                heights.append(y)
            return heights

        def _add_ground_edges(self):
            """A static edge per pair of terrain points, in MMBench's order, with drifting ground colours."""
            rng, self.terrain_poly = self.global_rng, []
            base = GROUND_PALETTE[rng.randint(len(GROUND_PALETTE))]
            ground = base.copy()
            for i in range(terrain_length - 1):
                edge = [
                    (self.terrain_x[i], self.terrain_y[i]),
                    (self.terrain_x[i + 1], self.terrain_y[i + 1]),
                ]
                self.fd_edge.shape.vertices = edge
                ground = np.clip(
                    ground + rng.randint(-1, 1, size=3),
                    base - GROUND_COLOUR_SPREAD,
                    base + GROUND_COLOUR_SPREAD,
                )
                grass = (ground[0] - 20, rng.randint(ground[1], 255), ground[2])
                body = self.world.CreateStaticBody(fixtures=self.fd_edge)
                body.color1, body.color2 = grass, tuple(ground)
                self.terrain.append(body)
                self.terrain_poly.append((edge + [(edge[1][0], 0), (edge[0][0], 0)], ground.tolist()))
            self.terrain.reverse()

    class Flat(MMBenchWalker):
        def _ground_heights(self):
            return [terrain_height] * terrain_length

    class Uneven(MMBenchWalker):
        def _ground_heights(self):
            return self._random_walk(0.8, 0.011, 1.0, 1.0, stock.TERRAIN_STARTPAD)

    class Rugged(MMBenchWalker):
        def _ground_heights(self):
            return self._random_walk(0.75, 0.015, 2.25, 1.0, stock.TERRAIN_STARTPAD)

    class Hills(MMBenchWalker):
        def _ground_heights(self):
            rng = self.global_rng  # MMBench draws the hills from numpy's global RNG, not the env's
            start = terrain_height + rng.uniform(-1, -0.8)
            amplitude, wavelength = rng.uniform(0.4, 0.8), rng.uniform(7, 14)
            waves = (start + amplitude * np.sin(2 * np.pi * x * (1 / wavelength)) for x in self.terrain_x)
            return [max(1, min(y, 5.5)) for y in waves]

    class Obstacles(MMBenchWalker):
        def _ground_heights(self):
            """The random walk (floor 1.5) with grass stretches of 5-9 points between obstacles: a stump 2-3
            points wide and 0.75 as high, or a pit 3 points deep with walls 2-3 points apart."""
            grass, stump, pit = 0, 1, 2
            state, oneshot, counter = grass, False, stock.TERRAIN_STARTPAD
            velocity, y, pit_rim, heights = 0.0, terrain_height, 0.0, []
            for i, x in enumerate(self.terrain_x):
                if state == grass and not oneshot:
                    velocity = 0.8 * velocity + 0.01 * np.sign(terrain_height - y)
                    if i > stock.TERRAIN_STARTPAD:
                        velocity += self.np_random.uniform(-1, 1) / WALKER_SCALE
                    y = max(1.5, min(y + velocity, 5.5))
                elif state == pit and oneshot:
                    counter = self.np_random.integers(2, 4)
                    wall = [(x, y), (x + terrain_step, y), (x + terrain_step, y - 3 * terrain_step),
                            (x, y - 3 * terrain_step)]  # fmt: skip
                    self._add_block(wall)
                    self._add_block([(px + terrain_step * counter, py) for px, py in wall])
                    counter += 2
                    pit_rim = y
                elif state == pit and not oneshot:
                    y = pit_rim - (3 * terrain_step if counter > 1 else 0)
                elif state == stump and oneshot:
                    counter = self.np_random.integers(2, 4)
                    width, height = counter * terrain_step, counter * 0.75 * terrain_step
                    self._add_block([(x, y), (x + width, y), (x + width, y + height), (x, y + height)])
                oneshot = False
                heights.append(y)
                counter -= 1
                if counter == 0:
                    counter = self.np_random.integers(stock.TERRAIN_GRASS // 2, stock.TERRAIN_GRASS)
                    state = self.np_random.integers(1, 3) if state == grass else grass
                    oneshot = True
            return heights

        def _add_block(self, vertices):
            self.fd_polygon.shape.vertices = vertices
            body = self.world.CreateStaticBody(fixtures=self.fd_polygon)
            body.color1, body.color2 = (255, 255, 255), (153, 153, 153)
            self.terrain.append(body)

    return {"flat": Flat, "uneven": Uneven, "rugged": Rugged, "hills": Hills, "obstacles": Obstacles}


def _engine_throttles(action: np.ndarray) -> tuple[float, float]:
    """gymnasium's continuous throttles: main 0.5-1 when action[0] > 0, side 0.5-1 when |action[1]| > 0.5."""
    main = (np.clip(action[0], 0.0, 1.0) + 1.0) * 0.5 if action[0] > 0.0 else 0.0
    side = np.clip(np.abs(action[1]), 0.5, 1.0) if np.abs(action[1]) > 0.5 else 0.0
    return main, side


@functools.cache
def _lander_classes() -> dict[str, type]:
    import Box2D
    import gymnasium as gym
    import gymnasium.envs.box2d.lunar_lander as stock
    from Box2D.b2 import edgeShape, fixtureDef, polygonShape, revoluteJointDef

    scale, leg_away, leg_down = stock.SCALE, stock.LEG_AWAY, stock.LEG_DOWN
    width = height = LANDER_VIEWPORT / scale  # the world's extent in metres
    pad_clearance = leg_down / scale  # lander centre above the pad when its legs stand on it

    class MMBenchLander(stock.LunarLander):
        """MMBench's lander: its terrain, start and rewards; gymnasium's engines and observation."""

        # engines, world step and the 8-d observation, with MMBench's 400 x 400 viewport
        _stock_step = _with_constants(
            stock.LunarLander.step, stock, VIEWPORT_W=LANDER_VIEWPORT, VIEWPORT_H=LANDER_VIEWPORT
        )
        render_frame = _with_constants(
            stock.LunarLander.render, stock, VIEWPORT_W=LANDER_VIEWPORT, VIEWPORT_H=LANDER_VIEWPORT
        )
        obs_dim, settle_steps = 8, 0

        def __init__(self, global_rng: np.random.RandomState):
            super().__init__(render_mode=None, continuous=True)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32)
            self.global_rng = global_rng  # stands in for numpy's global RNG, which MMBench draws from
            self.goal, self.last_shaping = None, None

        def reset(self, *, seed=None, options=None):
            gym.Env.reset(self, seed=seed)  # seeds self.np_random
            self._build_world()
            self._place_goal()
            for _ in range(self.settle_steps):
                self.step(np.array([0, 0]))
            return self.step(np.array([0, 0]))[0], {}

        def _build_world(self):
            """A fresh world (gymnasium's fix for its issue 728), MMBench's terrain, colours and lander."""
            self._destroy()
            self.world = Box2D.b2World(gravity=(0, self.gravity))
            self.world.contactListener_keepref = stock.ContactDetector(self)
            self.world.contactListener = self.world.contactListener_keepref
            # gymnasium's step keeps its own (float64) shaping in prev_shaping; MMBench's reward: last_shaping
            self.game_over, self.prev_shaping, self.last_shaping = False, None, None
            chunks = self.np_random.choice([7, 9])
            heights = self.np_random.uniform(0, height / 2, size=(chunks + 1,))
            chunk_x = [width / (chunks - 1) * i for i in range(chunks)]
            self.helipad_x1, self.helipad_x2 = chunk_x[chunks // 2 - 1], chunk_x[chunks // 2 + 1]
            self.helipad_y = height / 4
            pad = slice(chunks // 2 - 2, chunks // 2 + 3)  # the flat pad and two chunks either side of it
            heights[pad] = self.helipad_y
            smooth_y = [0.33 * (heights[i - 1] + heights[i] + heights[i + 1]) for i in range(chunks)]
            self.moon = self.world.CreateStaticBody(shapes=edgeShape(vertices=[(0, 0), (width, 0)]))
            self.sky_polys = []
            for i in range(chunks - 1):
                p1, p2 = (chunk_x[i], smooth_y[i]), (chunk_x[i + 1], smooth_y[i + 1])
                self.moon.CreateEdgeFixture(vertices=[p1, p2], density=0, friction=0.1)
                self.sky_polys.append([p1, p2, (p2[0], height), (p1[0], height)])
            self.moon.color1 = self.moon.color2 = (0.0, 0.0, 0.0)
            self.sky_color = self._tint([20, 10, 15], 10, 5)
            self.surf_color = self._tint([230, 215, 220], 15, 10)
            self.flag_color = self._tint([204, 204, 0], 15, 5)
            self._place_lander()

        def _tint(self, colour, shared: int, each: int) -> np.ndarray:
            """MMBench's colour jitter: one shared and one per-channel offset from the global RNG."""
            rng = self.global_rng
            return np.clip(
                np.array(colour) + rng.randint(-shared, shared) + rng.randint(-each, each, size=3), 0, 255
            )

        def _place_lander(self):
            y_noise, x_noise = self.np_random.uniform(0.95, 1.05), self.np_random.uniform(0.95, 1.05)
            y, x = 0.8 * LANDER_VIEWPORT * y_noise / scale, LANDER_VIEWPORT * x_noise / scale / 2
            self._add_lander(x, y)
            push = LANDER_INITIAL_PUSH
            self.lander.ApplyForceToCenter(
                (self.np_random.uniform(-push, push), self.np_random.uniform(-push, push)), True
            )
            self._add_legs(x, y)

        def _add_lander(self, x: float, y: float):
            self.lander = self.world.CreateDynamicBody(
                position=(x, y),
                angle=0.0,
                fixtures=fixtureDef(
                    shape=polygonShape(vertices=[(px / scale, py / scale) for px, py in stock.LANDER_POLY]),
                    density=5.0,
                    friction=0.1,
                    categoryBits=0x0010,
                    maskBits=0x001,  # collides with the ground only
                    restitution=0.0,
                ),
            )
            rng = self.global_rng
            colour = np.array([128, 102, 230]) + rng.randint(-10, 10) + rng.randint(-5, 5, size=(3,))
            self.lander.color1, self.lander.color2 = colour.tolist(), (77, 77, 128)

        def _add_legs(self, x: float, y: float):
            """gymnasium's two spring-loaded legs, hinged below the hull."""
            self.legs = []
            for side in (-1, +1):
                leg = self.world.CreateDynamicBody(
                    position=(x - side * leg_away / scale, y),
                    angle=side * 0.05,
                    fixtures=fixtureDef(
                        shape=polygonShape(box=(stock.LEG_W / scale, stock.LEG_H / scale)),
                        density=1.0,
                        restitution=0.0,
                        categoryBits=0x0020,
                        maskBits=0x001,
                    ),
                )
                leg.ground_contact = False
                leg.color1, leg.color2 = self.lander.color1, self.lander.color2
                hinge = revoluteJointDef(
                    bodyA=self.lander,
                    bodyB=leg,
                    localAnchorA=(0, 0),
                    localAnchorB=(side * leg_away / scale, leg_down / scale),
                    enableMotor=True,
                    enableLimit=True,
                    maxMotorTorque=stock.LEG_SPRING_TORQUE,
                    motorSpeed=0.3 * side,
                )
                # gymnasium's angle limits: each leg swings through 0.5 rad on its own side
                hinge.lowerAngle, hinge.upperAngle = (0.4, 0.9) if side == -1 else (-0.9, -0.4)
                leg.joint = self.world.CreateJoint(hinge)
                self.legs.append(leg)
            self.drawlist = [self.lander] + self.legs

        def _place_goal(self):
            pass

        def step(self, action):
            state = self._stock_step(action)[0]
            main, side = _engine_throttles(np.clip(action, -1, 1).astype(np.float64))
            reward, terminated = self._reward(state, main, side)
            return self._observation(state), reward, terminated, False, {}

        def _observation(self, state: np.ndarray) -> np.ndarray:
            return state

        def _reward(self, s: np.ndarray, main: float, side: float):
            """gymnasium's landing reward, computed (as MMBench does) from the float32 observation."""
            shaping = (
                -100 * np.sqrt(s[0] * s[0] + s[1] * s[1])
                - 100 * np.sqrt(s[2] * s[2] + s[3] * s[3])
                - 100 * abs(s[4])
                + 10 * s[6]
                + 10 * s[7]
            )
            reward = 0 if self.last_shaping is None else shaping - self.last_shaping
            self.last_shaping = shaping
            reward = reward - main * 0.30 - side * 0.03
            terminated = bool(self.game_over or abs(s[0]) >= 1.0)
            if terminated:
                reward = -100
            if not self.lander.awake:
                terminated, reward = True, +100
            return reward, terminated

    class Hover(MMBenchLander):
        obs_dim = 10  # + the goal's offset from the lander

        def _place_goal(self):
            above_pad = np.array(
                [(self.helipad_x1 + self.helipad_x2) / 2, 2 * self.helipad_y], dtype=np.float32
            )
            self.goal = above_pad + self.np_random.uniform(-1, 1, size=(2,))

        def _observation(self, state):
            (x, y), (goal_x, goal_y) = self.lander.position, self.goal
            offset = [(goal_x - x) / (width / 2), (goal_y - y) / (height / 2)]
            return np.concatenate([state, offset]).astype(np.float32)

        def _reward(self, s, main, side):
            (x, y), (goal_x, goal_y) = self.lander.position, self.goal
            reward = 1 - np.sqrt((x - goal_x) ** 2 + (y - goal_y) ** 2) / 6
            reward = reward - main * 0.03 - side * 0.003
            if y < self.helipad_y + pad_clearance:  # on or below the pad pays nothing
                reward = 0
            return np.clip(reward, 0, 1), self.game_over

    class Takeoff(Hover):
        settle_steps = TAKEOFF_SETTLE_STEPS

        def _place_lander(self):
            pad = self.helipad_x2 - self.helipad_x1
            y = self.helipad_y + pad_clearance
            x = self.np_random.uniform(self.helipad_x1 + 0.25 * pad, self.helipad_x2 - 0.25 * pad)
            self._add_lander(x, y)
            push = 0.5 * self.np_random.uniform(-LANDER_INITIAL_PUSH, LANDER_INITIAL_PUSH)
            self.lander.ApplyForceToCenter((push, -2 * LANDER_INITIAL_PUSH), True)
            self._add_legs(x, y)

        def _place_goal(self):
            goal_x = self.np_random.uniform(0.2 * LANDER_VIEWPORT, 0.8 * LANDER_VIEWPORT) / scale
            goal_y = self.np_random.uniform(0.6 * LANDER_VIEWPORT, 0.8 * LANDER_VIEWPORT) / scale
            self.goal = np.array([goal_x, goal_y], dtype=np.float32)

    return {"land": MMBenchLander, "hover": Hover, "takeoff": Takeoff}


class Backend:
    """One Box2D task under MMBench's wrapper: action repeat 2, per-sub-step reward shaping, no ending."""

    def __init__(self, spec: TaskSpec, seed: int):
        require("Box2D", PIP)
        import gymnasium  # noqa: F401  (first: it hides pygame's import banner)

        require("pygame", PIP)  # gymnasium's box2d package imports it (pygame-ce provides it)
        body, variant = spec.native_id.split("/")
        classes = _walker_classes() if body == "walker" else _lander_classes()
        self.env = classes[variant](np.random.RandomState(seed))
        self.shaping = REWARD_SHAPING.get("walker" if body == "walker" else variant)
        self.repeat, self.seed = spec.action_repeat, seed

    def reset(self, seed: int | None) -> np.ndarray:
        seed = self.seed if seed is None else seed  # the first reset of a new env uses the construction seed
        self.seed = None
        if seed is not None:
            self.env.global_rng = np.random.RandomState(seed)
        obs, _ = self.env.reset(seed=seed)
        return obs.astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, float]:
        # MMBench's trainer hands its envs float32 actions (the walker's torque cost is float32 arithmetic)
        action, reward = action.astype(np.float32), 0.0
        for _ in range(self.repeat):
            obs, sub_reward, _, _, _ = self.env.step(action)
            if self.shaping is not None:
                low, high, divisor = self.shaping
                sub_reward = np.clip(sub_reward, low, high) / divisor
            reward += sub_reward
        return obs.astype(np.float32), float(reward), 0.0

    def render(self, size: int = 224) -> np.ndarray:
        """A (size, size, 3) uint8 frame: gymnasium's own drawing with MMBench's viewport and scale (walker
        224 x 224 at SCALE 15, lander 400 x 400), shrunk to size x size when larger, as MMBench does
        (nicklashansen/newt `tdmpc2/envs/box2d.py`). MMBench's recoloured drawing (random sky, ground and
        lander colours) is not reproduced, and the lander shows no exhaust particles (see the module docstring).
        The env stays in `render_mode=None` between frames, so stepping never depends on rendering."""
        from suites import shrink_to_fit
        from suites.pygame.base import import_pygame

        import_pygame()  # headless SDL (dummy video and audio drivers) before gymnasium's drawing imports pygame
        self.env.render_mode = "rgb_array"
        try:
            frame = self.env.render_frame()
        finally:
            self.env.render_mode = None
        return shrink_to_fit(frame, size)
