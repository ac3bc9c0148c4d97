"""The ManiSkill3 tasks that MMBench defines itself (nicklashansen/newt `tdmpc2/envs/tasks/maniskill.py`),
rebuilt from the same facts on mani-skill 3.0.1 and registered under `MMBench-*` ids.

Importing this module imports ManiSkill and SAPIEN; `suites.maniskill.Backend` imports it when it builds a
task. Each class changes no more of its ManiSkill parent than MMBench's does, and computes in the same order
(random draws, float32 arithmetic), so that a seeded reset reproduces MMBench's episodes bit for bit.

| id                               | parent (ManiSkill)    | what MMBench changes                          |
|----------------------------------|-----------------------|-----------------------------------------------|
| MMBench-Reach-v1                 | PickCube-v1           | no cube: the hand must reach the goal sphere  |
| MMBench-ReachXArm6-v1            | MMBench-Reach-v1      | xArm6 with a Robotiq gripper                  |
| MMBench-PickCubeXArm6-v1         | PickCube-v1           | xArm6 with a Robotiq gripper                  |
| MMBench-CartpoleBalanceSparse-v1 | MS-CartpoleBalance-v1 | reward 1 while the pole is near upright, or 0 |
| MMBench-CartpoleSwingUpSparse-v1 | MS-CartpoleSwingUp-v1 | the same sparse reward                        |
| MMBench-PushYCB-v1               | PushCube-v1           | one YCB object in place of the cube           |
"""

from __future__ import annotations

import sapien
import torch
from mani_skill.envs.tasks.control.cartpole import CartpoleBalanceEnv, CartpoleSwingUpEnv
from mani_skill.envs.tasks.tabletop.pick_cube import PickCubeEnv
from mani_skill.envs.tasks.tabletop.push_cube import PushCubeEnv
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.actor import Actor
from mani_skill.utils.structs.pose import Pose

XARM6 = "xarm6_robotiq"
# MMBench's sparse cartpole reward: 1 when (cos(pole angle) + 1) / 2 exceeds this (within 45.6 deg of upright)
UPRIGHT_FRACTION = 0.85


@register_env("MMBench-Reach-v1", max_episode_steps=50)
class ReachGoalEnv(PickCubeEnv):
    """PickCube's table, robot and goal sphere without the cube: the tool centre point must reach the sphere.

    Observation extras: tcp pose (7), goal position (3), goal minus tcp position (3). Success: tcp within
    `goal_thresh` of the goal. Dense reward 5 (1 + success - tanh(5 d)); the normalised dense reward
    (ManiSkill's default reward mode) is PickCube's, dense / 5.
    """

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        # a visual marker only: kinematic, no collision shape, hidden from camera observations
        self.goal_site = actors.build_sphere(
            self.scene,
            radius=self.goal_thresh,
            color=[0, 1, 0, 1],
            name="goal_site",
            body_type="kinematic",
            add_collision=False,
            initial_pose=sapien.Pose(),
        )
        self._hidden_objects.append(self.goal_site)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            num = len(env_idx)
            self.table_scene.initialize(env_idx)  # robot start pose (episode RNG)
            # goal xy uniform in the cube's spawn square, then height uniform in [0, max_goal_height) (torch)
            half = self.cube_spawn_half_size
            goal = torch.zeros((num, 3))
            goal[:, :2] = torch.rand((num, 2)) * half * 2 - half
            goal[:, 0] += self.cube_spawn_center[0]
            goal[:, 1] += self.cube_spawn_center[1]
            goal[:, 2] = torch.rand(num) * self.max_goal_height
            self.goal_site.set_pose(Pose.create_from_pq(goal))

    def _get_obs_extra(self, info: dict):
        extra = dict(tcp_pose=self.agent.tcp_pose.raw_pose, goal_pos=self.goal_site.pose.p)
        if "state" in self.obs_mode:
            extra["tcp_to_goal_pos"] = self.goal_site.pose.p - self.agent.tcp_pose.p
        return extra

    def evaluate(self):
        distance = torch.linalg.norm(self.goal_site.pose.p - self.agent.tcp_pose.p, axis=1)
        return {"success": distance <= self.goal_thresh}

    def compute_dense_reward(self, obs, action: torch.Tensor, info: dict):
        distance = torch.linalg.norm(self.goal_site.pose.p - self.agent.tcp_pose.p, axis=1)
        return 5 * (1 + info["success"].float() - torch.tanh(5 * distance))


@register_env("MMBench-ReachXArm6-v1", max_episode_steps=50)
class ReachGoalXArm6Env(ReachGoalEnv):
    """The reach task on a UFactory xArm6 with a Robotiq 2F gripper (files: ManiSkill's `xarm6` download)."""

    def __init__(self, *args, robot_uids=None, **kwargs):
        super().__init__(*args, robot_uids=XARM6, **kwargs)


@register_env("MMBench-PickCubeXArm6-v1")  # MMBench registers it without a time limit of its own
class PickCubeXArm6Env(PickCubeEnv):
    """PickCube on a UFactory xArm6 with a Robotiq 2F gripper (ManiSkill's PickCube settings for it)."""

    def __init__(self, *args, robot_uids=None, **kwargs):
        super().__init__(*args, robot_uids=XARM6, **kwargs)


def _pole_near_upright(env) -> torch.Tensor:
    return ((env.pole_angle_cosine + 1) / 2 > UPRIGHT_FRACTION).float()


@register_env("MMBench-CartpoleBalanceSparse-v1", max_episode_steps=1000)
class CartpoleBalanceSparseEnv(CartpoleBalanceEnv):
    """Cartpole balance with a 0/1 reward (normalised dense = dense: the maximum is 1)."""

    def compute_dense_reward(self, obs, action: torch.Tensor, info: dict):
        return _pole_near_upright(self)


@register_env("MMBench-CartpoleSwingUpSparse-v1", max_episode_steps=1000)
class CartpoleSwingUpSparseEnv(CartpoleSwingUpEnv):
    """Cartpole swing-up with a 0/1 reward (normalised dense = dense: the maximum is 1)."""

    def compute_dense_reward(self, obs, action: torch.Tensor, info: dict):
        return _pole_near_upright(self)


@register_env("MMBench-PushYCB-v1", max_episode_steps=50, asset_download_ids=["ycb"])
class PushYCBEnv(PushCubeEnv):
    """PushCube with one YCB object (`model_id`) in place of the cube.

    As in MMBench, PushCube's cube half size is raised to 0.04 for every object: the object is dropped from
    z = 0.04 at each reset and counts as pushed only while its centre stays below 0.045 (PushCube's "still on
    the table" test). MMBench also sets a `spawn_height` for the can and the banana, but nothing reads it, so
    it changes nothing there and is left out here.
    """

    cube_half_size = 0.04

    def __init__(self, *args, model_id: str = "037_scissors", **kwargs):
        self.model_id = model_id
        super().__init__(*args, **kwargs)

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        # the YCB object of the one scene, merged into an Actor under the name MMBench gives it, as `obj`
        builder = actors.get_actor_builder(self.scene, id=f"ycb:{self.model_id}")
        builder.initial_pose = sapien.Pose(p=[0, 0, 0])
        builder.set_scene_idxs([0])
        part = builder.build(name=f"{self.model_id}-0")
        self.remove_from_state_dict_registry(part)
        self.obj = Actor.merge([part], name="cube")
        self.add_to_state_dict_registry(self.obj)
        self.goal_region = actors.build_red_white_target(
            self.scene,
            radius=self.goal_radius,
            thickness=1e-5,
            name="goal_region",
            add_collision=False,
            body_type="kinematic",
            initial_pose=sapien.Pose(p=[0, 0, 1e-3]),
        )
