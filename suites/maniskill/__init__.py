"""ManiSkill3 tasks as MMBench runs them (nicklashansen/newt `tdmpc2/envs/maniskill.py` and its custom
tasks `tdmpc2/envs/tasks/maniskill.py`), on mani-skill 3.0.1 + sapien 3.0.3 (MMBench pins a 2025 nightly).

- Construction: `gym.make(env_id, obs_mode="state", control_mode=<MMBench's>, num_envs=1,
  reconfiguration_freq=None)` on the PhysX CPU simulator, then ManiSkill's
  `CPUGymWrapper(ignore_terminations=True)` (numpy, unbatched; ManiSkill's success/fail never ends an
  episode). Control modes (`TASKS`): the env's default for the control tasks, end-effector position or pose
  deltas for the Panda and the xArm6, joint-position deltas for SO100 and ANYmal. Reward mode: ManiSkill's
  default, `normalized_dense`.
- MMBench's own tasks (reach on the Panda and the xArm6, PickCube on the xArm6, the sparse cartpoles, PushYCB)
  are rebuilt in `custom_tasks.py` and registered as `MMBench-*`.
- Observation: ManiSkill's flat float32 `state` vector (agent qpos and qvel, then the task's extras in its
  own key order), 10 to 114 entries. Action: ManiSkill's normalised box, [-1, 1] for every task, as float32.
- Step: action repeat 2 (rewards summed; the loop stops early only if ManiSkill's own time limit, at 2T base
  steps, truncates); T agent steps per episode (25 for most arm tasks, 50 pull-cube-tool, 100 anymal-reach,
  250 hopper, 500 ant and cartpole). PickSingleYCB (the `ms-pick-<object>` tasks) rebuilds its scene at
  every reset with one env (ManiSkill's default), as in MMBench, from an object list narrowed to the task's
  YCB model.
- Score (MMBench's `_extract_info`): R / 1000 for the cartpole tasks, R / 600 for the hopper tasks (at most
  500 / 600: the per-step reward is in [0, 2]), and the success flag of the step for every other task,
  including ant, whose ManiSkill task has no success notion: ms-ant-* score 0 always, in MMBench and here.
  Success: ManiSkill's `evaluate()` flag for the arm and ANYmal tasks, 0 otherwise. Discounts: hopper 0.99
  (tasks.json), the others MMBench's heuristic.

Seeding: a reset with seed s is ManiSkill's `reset(seed=s)` (main and episode RNGs seeded with s, the task's
torch draws made under `torch.manual_seed(s)` in a forked RNG), which reproduces MMBench's episode for seed s
independently of any global RNG. MMBench itself never passes a seed: its unseeded resets draw from the global
torch RNG, which couples all envs of a process. Here the first reset without a seed uses the constructor's
seed and later ones seeds drawn from a generator seeded by it: each env's episodes are reproducible and
independent of the others, and no global RNG is touched.

Fidelity: 12 of the 20 offline tasks reproduce MMBench's rollouts bit for bit. The 8 end-effector pose tasks
run ManiSkill's float32 torch IK, whose `sqrt`/`solve` go through MKL; its results follow the code path MKL
picks for the CPU, and the reference CPU took another one than an AVX-512 Intel machine does (there, finger
joint velocities differ by up to 3e-3 for a step, joint positions by 1.2e-4, rewards by 1e-5).

Beyond pip: SAPIEN needs a Vulkan driver even for state observations (on a CPU-only machine lavapipe, from
`mesa-vulkan-drivers`); state envs render nothing (`render_backend="none"`), pixel envs and
`render_mode="rgb_array"` build MMBench's 224 x 224 human-view camera (`RENDERS_ON_REQUEST`). 16 of the 36
tasks and all 11 held-out tasks need files that ManiSkill downloads on first use (the YCB objects of the
`ms-pick-<object>` and `ms-push-<object>` tasks, the xArm6 and ANYmal-C robots); a missing pack stops the task
before anything is built, naming the download command. The held-out tasks of MMBench's tasks.json form the suite
`maniskill-heldout` (`ms-pick-wood-block`, in MMBench's wrapper table but not in tasks.json, is left out).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from suites import NotAvailableError, TaskSpec, heuristic_discount, require

SUITE = "maniskill"
HELDOUT = "maniskill-heldout"
ACTION_REPEAT = 2
PIP = "mani-skill==3.0.1 sapien==3.0.3"
HOPPER_DISCOUNT = 0.99  # tasks.json

BODIES = {
    "ant": "A four-legged ant on flat ground, driving the hip and knee joints of its legs (8 actuators).",
    "cartpole": "A cart on a rail carrying a freely hinged pole, pushed left or right by one force.",
    "hopper": "A planar one-legged hopper whose hip, knee, ankle and foot joints are driven (4 actuators).",
    "panda-ee-pos": (
        "A Franka Panda arm with a two-finger gripper at a table, moved by end-effector position steps "
        "plus a gripper command."
    ),
    "panda-ee-pose": (
        "A Franka Panda arm with a two-finger gripper at a table, moved by end-effector position and "
        "rotation steps plus a gripper command."
    ),
    "so100": "A small SO-100 arm with a two-finger gripper at a table, moved by joint-angle steps.",
    "xarm6": (
        "A UFactory xArm6 with a Robotiq two-finger gripper at a table, moved by end-effector position steps "
        "plus a gripper command."
    ),
    "anymal": "An ANYmal-C quadruped on flat ground, moved by position steps of its 12 leg joints.",
}


@dataclass(frozen=True)
class ManiSkillTask:
    name: str
    body: str
    goal: str
    env_id: str  # ManiSkill id (MMBench's own tasks: the `MMBench-*` ids of custom_tasks.py)
    control_mode: str | None
    episode_length: int
    obs_dim: int  # measured (offline tasks) or counted from ManiSkill's observation code (the others)
    action_dim: int
    model_id: str | None = None  # YCB object of the pick/push tasks
    assets: tuple[str, ...] = ()  # ManiSkill data sources (download ids) the task needs beyond the wheel
    heldout: bool = False


_EE_POS, _EE_POSE, _JOINT = "pd_ee_delta_pos", "pd_ee_delta_pose", "pd_joint_delta_pos"
_PICK = "Grasp the red cube and carry it to the green goal point, then hold still."
_REACH = "Bring the gripper onto the green goal point above the table."
# MMBench TASK_SET order: (name, body, ManiSkill id, control mode, T, obs dim, action dim, downloads, goal);
# rows of body "ycb" are filled in by _ycb_task (PickSingleYCB-v1, pose control, T 25, obs 45, action 7)
_ROWS = [
    ("ms-ant-walk", "ant", "MS-AntWalk-v1", None, 500, 114, 8, (),
     "Walk forward along the x-axis at about 0.5 m/s."),
    ("ms-ant-run", "ant", "MS-AntRun-v1", None, 500, 114, 8, (),
     "Run forward along the x-axis at about 4 m/s."),
    ("ms-cartpole-balance", "cartpole", "MS-CartpoleBalance-v1", None, 500, 10, 1, (),
     "Keep the pole upright with the cart near the middle of the rail."),
    ("ms-cartpole-swingup", "cartpole", "MS-CartpoleSwingUp-v1", None, 500, 10, 1, (),
     "Swing the hanging pole up and keep it balanced upright."),
    ("ms-hopper-stand", "hopper", "MS-HopperStand-v1", None, 250, 15, 4, (),
     "Stand up and keep the torso high and upright."),
    ("ms-hopper-hop", "hopper", "MS-HopperHop-v1", None, 250, 15, 4, (),
     "Hop forward quickly without falling over."),
    ("ms-pick-cube", "panda-ee-pos", "PickCube-v1", _EE_POS, 25, 42, 4, (), _PICK),
    ("ms-pick-cube-eepose", "panda-ee-pose", "PickCube-v1", _EE_POSE, 25, 42, 7, (), _PICK),
    ("ms-pick-cube-so", "so100", "PickCubeSO100-v1", _JOINT, 25, 36, 6, (), _PICK),
    ("ms-poke-cube", "panda-ee-pose", "PokeCube-v1", _EE_POSE, 25, 54, 7, (),
     "Grasp the peg and poke the cube with it until the cube sits on the goal."),
    ("ms-push-cube", "panda-ee-pose", "PushCube-v1", _EE_POSE, 25, 35, 7, (),
     "Push the cube forward across the table into the round target."),
    ("ms-pull-cube", "panda-ee-pose", "PullCube-v1", _EE_POSE, 25, 35, 7, (),
     "Pull the cube back towards the robot into the round target."),
    ("ms-pull-cube-tool", "panda-ee-pose", "PullCubeTool-v1", _EE_POSE, 50, 39, 7, (),
     "Pick up the hooked stick and drag the out-of-reach cube towards the robot with it."),
    ("ms-stack-cube", "panda-ee-pose", "StackCube-v1", _EE_POSE, 25, 48, 7, (),
     "Pick up the red cube and set it stably on top of the green cube."),
    ("ms-place-sphere", "panda-ee-pos", "PlaceSphere-v1", _EE_POS, 25, 39, 4, (),
     "Pick up the small ball and drop it into the shallow bin."),
    ("ms-lift-peg", "panda-ee-pose", "LiftPegUpright-v1", _EE_POSE, 25, 32, 7, (),
     "Raise the peg lying on the table so that it stands upright."),
    *[(f"ms-pick-{name}", "ycb", "", None, 0, 0, 0, (), "")
      for name in "apple banana can hammer fork knife mug orange screwdriver spoon tennis-ball baseball"
      .split()],
    ("ms-pick-cube-xarm6", "xarm6", "MMBench-PickCubeXArm6-v1", _EE_POS, 25, 48, 4, ("xarm6",), _PICK),
    ("ms-pick-sponge", "ycb", "", None, 0, 0, 0, (), ""),
    ("ms-anymal-reach", "anymal", "AnymalC-Reach-v1", _JOINT, 100, 35, 12, ("anymal_c",),
     "Walk to the goal marked on the ground ahead."),
    ("ms-reach", "panda-ee-pos", "MMBench-Reach-v1", _EE_POS, 25, 31, 4, (), _REACH),
    ("ms-reach-eepose", "panda-ee-pose", "MMBench-Reach-v1", _EE_POSE, 25, 31, 7, (), _REACH),
    ("ms-reach-xarm6", "xarm6", "MMBench-ReachXArm6-v1", _EE_POS, 25, 37, 4, ("xarm6",), _REACH),
    ("ms-cartpole-balance-sparse", "cartpole", "MMBench-CartpoleBalanceSparse-v1", None, 500, 10, 1, (),
     "Keep the pole close to upright for as long as possible."),
    ("ms-cartpole-swingup-sparse", "cartpole", "MMBench-CartpoleSwingUpSparse-v1", None, 500, 10, 1, (),
     "Swing the pole up and keep it close to upright for as long as possible."),
]  # fmt: skip
# MMBench's held-out tasks, in tasks.json order: PushYCB (push, obs 35) and PickSingleYCB (pick), YCB objects
_HELDOUT = [f"ms-push-{n}" for n in "apple pear rubiks-cube can sponge banana screwdriver".split()] + [
    f"ms-pick-{n}" for n in "rubiks-cube cup golf-ball soccer-ball".split()
]
# YCB object of each ms-pick-*/ms-push-* name: (model id, what the goal calls it)
YCB_MODELS = {
    "apple": ("013_apple", "apple"),
    "banana": ("011_banana", "banana"),
    "can": ("005_tomato_soup_can", "soup can"),
    "hammer": ("048_hammer", "hammer"),
    "fork": ("030_fork", "fork"),
    "knife": ("032_knife", "knife"),
    "mug": ("025_mug", "mug"),
    "orange": ("017_orange", "orange"),
    "screwdriver": ("044_flat_screwdriver", "flat screwdriver"),
    "spoon": ("031_spoon", "spoon"),
    "tennis-ball": ("056_tennis_ball", "tennis ball"),
    "baseball": ("055_baseball", "baseball"),
    "sponge": ("026_sponge", "sponge"),
    "pear": ("016_pear", "pear"),
    "rubiks-cube": ("077_rubiks_cube", "Rubik's cube"),
    "cup": ("065-a_cups", "cup"),
    "golf-ball": ("058_golf_ball", "golf ball"),
    "soccer-ball": ("053_mini_soccer_ball", "mini soccer ball"),
}


def _ycb_task(name: str, heldout: bool) -> ManiSkillTask:
    verb, obj = name.removeprefix("ms-").split("-", 1)
    model_id, what = YCB_MODELS[obj]
    if verb == "push":
        goal, env_id, obs_dim = (
            f"Push the {what} across the table into the round target.",
            "MMBench-PushYCB-v1",
            35,
        )
    else:
        goal, env_id, obs_dim = (
            f"Grasp the {what} and carry it to the goal point, then hold still.",
            "PickSingleYCB-v1",
            45,
        )
    return ManiSkillTask(
        name, "panda-ee-pose", goal, env_id, _EE_POSE, 25, obs_dim, 7, model_id, ("ycb",), heldout
    )


TASKS = [
    _ycb_task(name, heldout=False)
    if body == "ycb"
    else ManiSkillTask(name, body, goal, env_id, control, length, obs_dim, action_dim, assets=assets)
    for name, body, env_id, control, length, obs_dim, action_dim, assets, goal in _ROWS
] + [_ycb_task(name, heldout=True) for name in _HELDOUT]
TASK_TABLE = {task.name: task for task in TASKS}


def _score_range(name: str) -> tuple[float, float] | None:
    """MMBench's rule: return / 1000 for cartpole, / 600 for hopper, the success flag for everything else."""
    if "cartpole" in name:
        return (0.0, 1000.0)
    if "hopper" in name:
        return (0.0, 600.0)
    return None


def specs() -> list[TaskSpec]:
    return [
        TaskSpec(
            name=task.name,
            suite=HELDOUT if task.heldout else SUITE,
            body=BODIES[task.body],
            goal=task.goal,
            obs_dim=task.obs_dim,
            action_dim=task.action_dim,
            episode_length=task.episode_length,
            action_repeat=ACTION_REPEAT,
            discount=HOPPER_DISCOUNT if "hopper" in task.name else heuristic_discount(task.episode_length),
            score_range=_score_range(task.name),
            native_id=task.env_id,
            # ManiSkill's evaluate() of the ant, cartpole and hopper tasks reports no success
            has_success=task.body not in ("ant", "cartpole", "hopper"),
        )
        for task in TASKS
    ]


def missing_assets(task: ManiSkillTask) -> list[str]:
    """The task's ManiSkill data sources whose folder is absent (ManiSkill's own test of a download)."""
    from mani_skill.utils.assets import data

    return [uid for uid in task.assets if not data.is_data_source_downloaded(uid)]


def _require_assets(task: ManiSkillTask) -> None:
    missing = missing_assets(task)
    if missing:
        from mani_skill import ASSET_DIR

        command = " && ".join(f"python -m mani_skill.utils.download_asset {uid} -y" for uid in missing)
        raise NotAvailableError(
            f"{task.name} needs ManiSkill's downloadable asset pack(s) {', '.join(missing)}, not found under "
            f"{ASSET_DIR}: run `{command}` (needs internet; set MS_ASSET_DIR to keep the assets elsewhere)"
        )


def _require_vulkan() -> None:
    """SAPIEN creates render materials for every actor, even without cameras: no Vulkan device, no env."""
    sapien = require("sapien", PIP)
    try:
        sapien.render.get_device_summary()
    except RuntimeError as exc:
        raise NotAvailableError(
            f"ManiSkill needs a Vulkan driver even for state observations and SAPIEN found no device "
            f"({exc}): install one, e.g. `apt-get install mesa-vulkan-drivers` (lavapipe, CPU) or the GPU "
            "vendor's driver"
        ) from None


# the env builds its camera only when `render_size` asks for one (envs.MMBenchEnv with a render_mode)
RENDERS_ON_REQUEST = True


class Backend:
    """One ManiSkill task on the CPU simulator behind CPUGymWrapper, stepped with MMBench's action repeat."""

    def __init__(self, spec: TaskSpec, seed: int, render_size: int | None = None):
        task = TASK_TABLE[spec.name]
        require("mani_skill", PIP)
        _require_assets(task)  # before anything is built: ManiSkill would otherwise prompt on stdin or crash
        _require_vulkan()
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers ManiSkill's tasks)
        from mani_skill.utils import logging_utils
        from mani_skill.utils.wrappers import CPUGymWrapper

        from suites.maniskill import custom_tasks  # noqa: F401  (registers MMBench's own tasks)

        logging_utils.logger.setLevel("ERROR")  # its build-time notes ("no initial pose set for ...") per env
        kwargs = {"model_id": task.model_id} if task.env_id == "MMBench-PushYCB-v1" else {}
        if render_size is None:  # state only: no cameras or render targets (results are identical)
            kwargs.update(render_mode=None, render_backend="none")
        else:  # MMBench's view (nicklashansen/newt `tdmpc2/envs/maniskill.py`), on SAPIEN's default renderer
            kwargs.update(
                render_mode="rgb_array",
                human_render_camera_configs=dict(width=render_size, height=render_size),
            )
        self.render_size = render_size
        with warnings.catch_warnings():  # the cartpole's float64 action bounds, cast to float32 by gymnasium
            warnings.filterwarnings("ignore", message=".*precision lowered by casting to float32")
            env = gym.make(
                task.env_id,
                obs_mode="state",
                control_mode=task.control_mode,
                num_envs=1,
                reconfiguration_freq=None,
                sim_backend="physx_cpu",
                **kwargs,
            )
        self.env = CPUGymWrapper(env, ignore_terminations=True)
        if task.env_id == "PickSingleYCB-v1":  # MMBench narrows the object list, then rebuilds the scene
            self.env.unwrapped.all_model_ids = np.array([task.model_id])
            self.env.reset(options=dict(reconfigure=True))
        self.repeat = spec.action_repeat
        self.first_seed = seed  # the first reset without a seed uses the constructor's seed
        self.episode_seeds = np.random.default_rng(seed)

    def reset(self, seed: int | None) -> np.ndarray:
        if seed is None:
            seed = self.first_seed
        self.first_seed = None
        if seed is None:
            seed = int(self.episode_seeds.integers(2**31))
        else:  # an explicit seed restarts the env's stream of episode seeds
            self.episode_seeds = np.random.default_rng(seed)
        obs, _ = self.env.reset(seed=int(seed))
        return np.asarray(obs, dtype=np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, float]:
        action = action.astype(np.float32)
        reward = 0.0
        for _ in range(self.repeat):
            obs, r, terminated, truncated, info = self.env.step(action)
            reward += r
            if terminated or truncated:
                break
        return np.asarray(obs, dtype=np.float32), float(reward), float(info.get("success", False))

    def render(self, size: int = 224) -> np.ndarray:
        """The human-view camera's frame, where the env was built with one of `size` x `size` (see __init__)."""
        if self.render_size != size:
            raise NotAvailableError(
                "ManiSkill tasks render only when built with their camera, at 224 x 224 (obs='rgb', or "
                f"gymnasium.make(..., render_mode='rgb_array')); asked for {size} x {size}"
            )
        return np.asarray(self.env.render(), dtype=np.uint8).reshape(size, size, 3)

    def close(self) -> None:
        self.env.close()
