"""Atari 2600 games as MMBench runs them (nicklashansen/newt `tdmpc2/envs/atari.py`), on ale-py 0.12.1,
whose wheel ships the ROMs.

- Observation: the console's 128 bytes of RAM divided by 255 (float32), not pixels.
- Action: ALE's continuous mode, 3-d (radius, angle, fire). Our action in [-1, 1]^3 is mapped affinely onto
  ALE's box [0, -pi, 0]..[1, pi, 1] in float32, as MMBench's wrapper does; ALE thresholds the x and y of the
  polar stick and the fire value at 0.5 to pick a joystick event.
- Dynamics: the v5 games with sticky actions off (`repeat_action_probability=0`) and ALE's frame skip of 4
  (the action repeat in the table), so a rollout is a function of the actions alone; the seed changes nothing.
- Episodes: 1000 agent steps. Game over is not an episode end: MMBench forces `terminated=False`, and the
  finished game keeps stepping with zero reward until the time limit.
- Reward: the raw change of the game score, unclipped. Score = clip((R - lo) / (hi - lo), 0, 1) with
  MMBench's per-game (lo, hi) below (its own table, not the random/human normalisation of the Atari
  literature); no success notion. Discount 0.99 (tasks.json).

MMBench's atari table has 35 games; its task list uses 27. The other eight (berzerk, bowling, enduro,
fishing-derby, gravitar, riverraid, tennis, wizard-of-wor) are in no MMBench task list and are not registered.
"""

from __future__ import annotations

import numpy as np

from suites import TaskSpec, require

SUITE = "atari"
EPISODE_LENGTH, FRAME_SKIP, OBS_DIM, ACTION_DIM, DISCOUNT = 1000, 4, 128, 3, 0.99

BODIES = {
    "atari": (
        "An Atari 2600 game seen through the console's 128 bytes of RAM, played with a joystick given as a "
        "push strength, a direction angle and a fire button."
    ),
}

# MMBench TASK_SET order: (name without "atari-", ALE game id, min return, max return, goal)
TASKS = [
    ("alien", "Alien", 0, 1000, "Clear the corridors of eggs while escaping the aliens that hunt you."),
    (
        "assault",
        "Assault",
        0,
        1000,
        "Shoot down the attackers launched by the mother ship without overheating.",
    ),
    ("asterix", "Asterix", 0, 5000, "Grab the passing objects while dodging the harmful ones."),
    ("atlantis", "Atlantis", 0, 50000, "Fire the city's cannons at the ships flying overhead."),
    ("bank-heist", "BankHeist", 0, 1000, "Drive through the city robbing banks while evading police cars."),
    ("battle-zone", "BattleZone", 0, 15000, "Hunt down and destroy enemy tanks from inside your own tank."),
    ("beamrider", "BeamRider", 0, 2000, "Fly along the beams and shoot the enemy saucers."),
    ("boxing", "Boxing", -100, 100, "Land more punches on the opponent than he lands on you."),
    (
        "chopper-command",
        "ChopperCommand",
        0,
        1000,
        "Fly the helicopter and shoot the planes attacking the trucks.",
    ),
    ("crazy-climber", "CrazyClimber", 0, 20000, "Climb the building wall while avoiding falling objects."),
    ("double-dunk", "DoubleDunk", 0, 25, "Outscore the other team in two-on-two street basketball."),
    ("gopher", "Gopher", 0, 2000, "Fill the tunnels and bonk the gopher before it eats the carrots."),
    ("ice-hockey", "IceHockey", -15, 15, "Score more goals than the other team in two-on-two ice hockey."),
    ("jamesbond", "Jamesbond", 0, 1000, "Steer the spy car past hazards and shoot the enemy targets."),
    ("kangaroo", "Kangaroo", 0, 10000, "Climb the ladders to the baby kangaroo while punching the monkeys."),
    ("krull", "Krull", 0, 10000, "Fight the slayers and ride on to rescue the captured bride."),
    ("ms-pacman", "MsPacman", 0, 5000, "Eat every dot in the maze without getting caught by a ghost."),
    ("name-this-game", "NameThisGame", 0, 3000, "Guard the sunken treasure from the octopus and the shark."),
    ("phoenix", "Phoenix", 0, 1000, "Shoot the waves of attacking birds and then the alien ship."),
    ("pong", "Pong", -21, 21, "Return the ball past the computer's paddle to win the rally."),
    ("road-runner", "RoadRunner", 0, 50000, "Run down the road eating seeds, staying ahead of the coyote."),
    ("robotank", "Robotank", 0, 50, "Command a tank and destroy the enemy robot tanks squadron by squadron."),
    ("seaquest", "Seaquest", 0, 5000, "Steer the submarine to shoot sea creatures and pick up divers."),
    ("space-invaders", "SpaceInvaders", 0, 2000, "Shoot the descending rows of invaders before they land."),
    ("tutankham", "Tutankham", 0, 100, "Explore the tomb for treasure while shooting its creatures."),
    ("upndown", "UpNDown", 0, 5000, "Drive the winding road, jumping onto other cars to collect flags."),
    ("yars-revenge", "YarsRevenge", 0, 20000, "Eat through the shield and blast the Qotile with the cannon."),
]


def specs() -> list[TaskSpec]:
    return [
        TaskSpec(
            name=f"atari-{name}",
            suite=SUITE,
            body=BODIES["atari"],
            goal=goal,
            obs_dim=OBS_DIM,
            action_dim=ACTION_DIM,
            episode_length=EPISODE_LENGTH,
            action_repeat=FRAME_SKIP,
            discount=DISCOUNT,
            score_range=(float(lo), float(hi)),
            native_id=f"ALE/{game}-v5",
        )
        for name, game, lo, hi, goal in TASKS
    ]


class Backend:
    """One ALE game with RAM observations and continuous actions; an agent step is one ALE step (4 frames)."""

    def __init__(self, spec: TaskSpec, seed: int):
        ale_py = require("ale_py", "ale-py==0.12.1")
        import gymnasium as gym

        ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)  # no version banner for every env built
        gym.register_envs(ale_py)
        self.env = gym.make(
            spec.native_id,
            obs_type="ram",
            continuous=True,
            repeat_action_probability=0.0,
            frameskip=spec.action_repeat,
        )
        # the affine map from [-1, 1] onto ALE's box, in float32 as MMBench computes it
        low, high = self.env.action_space.low, self.env.action_space.high
        self.action_scale, self.action_offset = (high - low) / 2, (high + low) / 2
        self.seed = seed

    def reset(self, seed: int | None) -> np.ndarray:
        ram, _ = self.env.reset(seed=self.seed if seed is None else seed)
        self.seed = None  # only the first reset is seeded by the construction seed
        return ram.astype(np.float32) / 255.0

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, float]:
        ale_action = action.astype(np.float32) * self.action_scale + self.action_offset
        # a finished game is not an episode end (MMBench): ALE keeps returning the final RAM and zero reward
        ram, reward, _, _, _ = self.env.step(ale_action)
        return ram.astype(np.float32) / 255.0, float(reward), 0.0

    def render(self, size: int = 224) -> np.ndarray:
        """A (size, size, 3) uint8 frame as MMBench makes it (nicklashansen/newt `tdmpc2/envs/atari.py`): ALE's
        210 x 160 RGB screen centred on a black size x size canvas (resized to fit when size < 210)."""
        from suites import shrink_to_fit

        return shrink_to_fit(self.env.unwrapped.ale.getScreenRGB(), size)
