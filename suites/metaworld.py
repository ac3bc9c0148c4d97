"""Meta-World tasks as MMBench runs them (nicklashansen/newt `tdmpc2/envs/metaworld.py`), on the maintained
Meta-World v3 package (MMBench pins a v2 fork): goal-observable envs whose object and goal positions are re-sampled
at every reset, one zero-action step after each reset, action repeat 2, 100 agent steps, score = success flag at
the final step.
"""

from __future__ import annotations

import numpy as np

from suites import TaskSpec, heuristic_discount, require

SUITE = "metaworld"
EPISODE_LENGTH, ACTION_REPEAT, OBS_DIM, ACTION_DIM = 100, 2, 39, 4

BODIES = {
    "sawyer": (
        "A Sawyer robot arm with a two-finger gripper, controlled by end-effector displacement and grip force."
    ),
}

# Meta-World MT50 without shelf-place, in MMBench order: (name without "mw-", goal)
TASKS = [
    ("assembly", "Pick up the nut and fit it over the peg."),
    ("basketball", "Pick up the ball and drop it through the hoop."),
    ("button-press-topdown", "Press the button down from above."),
    ("button-press-topdown-wall", "Press the button down from above, reaching past a wall."),
    ("button-press", "Press the button on the front of the box."),
    ("button-press-wall", "Press the button on the front of the box, reaching past a wall."),
    ("coffee-button", "Press the button on the coffee machine."),
    ("coffee-pull", "Pull the mug out from under the coffee machine to the target."),
    ("coffee-push", "Push the mug under the spout of the coffee machine."),
    ("dial-turn", "Rotate the dial to the target angle."),
    ("disassemble", "Lift the nut up and off the peg."),
    ("door-open", "Pull the door open on its hinge."),
    ("door-close", "Push the open door shut."),
    ("drawer-close", "Push the drawer closed."),
    ("drawer-open", "Pull the drawer open."),
    ("faucet-open", "Turn the faucet handle to open the tap."),
    ("faucet-close", "Turn the faucet handle to close the tap."),
    ("hammer", "Pick up the hammer and drive the nail into the wall."),
    ("handle-press-side", "Press the handle down, approaching it from the side."),
    ("handle-press", "Press the handle down, approaching it from the front."),
    ("handle-pull-side", "Pull the handle up, approaching it from the side."),
    ("handle-pull", "Pull the handle up, approaching it from the front."),
    ("lever-pull", "Pull the lever up to the target."),
    ("peg-insert-side", "Pick up the peg and insert it sideways into the hole."),
    ("peg-unplug-side", "Pull the peg sideways out of its hole."),
    ("pick-out-of-hole", "Pick the peg out of the hole and lift it to the target."),
    ("pick-place", "Pick up the puck and place it at the target."),
    ("pick-place-wall", "Pick up the puck and place it at the target behind a wall."),
    ("plate-slide", "Slide the plate forward into the cabinet."),
    ("plate-slide-side", "Slide the plate sideways into the cabinet."),
    ("plate-slide-back", "Slide the plate back out of the cabinet towards the robot."),
    ("plate-slide-back-side", "Slide the plate sideways back out of the cabinet."),
    ("push-back", "Push the puck backwards, towards the robot, to the target."),
    ("push", "Push the puck to the target."),
    ("push-wall", "Push the puck around a wall to the target."),
    ("reach", "Move the gripper to the target position."),
    ("reach-wall", "Move the gripper to the target position behind a wall."),
    ("soccer", "Push the ball into the goal."),
    ("stick-push", "Grasp the stick and use it to push the bottle to the target."),
    ("stick-pull", "Grasp the stick and use it to pull the bottle to the target."),
    ("sweep-into", "Sweep the puck into the hole in the table."),
    ("sweep", "Sweep the puck off the edge of the table."),
    ("window-open", "Slide the window open."),
    ("window-close", "Slide the window closed."),
    ("bin-picking", "Pick the puck out of one bin and place it in the other bin."),
    ("box-close", "Pick up the lid and place it on the box."),
    ("door-lock", "Turn the knob to lock the door."),
    ("door-unlock", "Turn the knob to unlock the door."),
    ("hand-insert", "Move the gripper down into the hole in the table."),
]


def specs() -> list[TaskSpec]:
    return [
        TaskSpec(
            f"mw-{name}",
            SUITE,
            BODIES["sawyer"],
            goal,
            OBS_DIM,
            ACTION_DIM,
            EPISODE_LENGTH,
            ACTION_REPEAT,
            heuristic_discount(EPISODE_LENGTH),
            None,
            f"{name}-v3-goal-observable",
            has_success=True,
        )  # fmt: skip
        for name, goal in TASKS
    ]


class Backend:
    """One Meta-World v3 goal-observable task with object and goal positions re-sampled at every reset."""

    def __init__(self, spec: TaskSpec, seed: int):
        metaworld = require("metaworld", "metaworld==3.1.1")
        self.env = metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[spec.native_id](seed=seed)
        self.env._freeze_rand_vec = (
            False  # goal-observable envs otherwise keep the first sampled goal forever
        )
        self.env.seeded_rand_vec = (
            True  # draw goals from the env's own seeded generator, not numpy's global one
        )
        self.repeat, self.seed = spec.action_repeat, seed
        self.frames = None  # made on the first render() only

    def reset(self, seed: int | None) -> np.ndarray:
        seed = self.seed if seed is None else seed
        if seed is not None:  # Meta-World ignores reset(seed=...); seed() re-creates its generator
            self.env.seed(int(seed))
        self.env.reset()
        self.seed = None
        # MMBench starts every episode with one zero action so that the first observation has a valid
        # previous-frame half (the 39-d observation stacks the current and the previous frame)
        obs, *_ = self.env.step(np.zeros(ACTION_DIM, dtype=np.float32))
        return obs.astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, float]:
        reward = 0.0
        for _ in range(self.repeat):
            obs, r, terminated, truncated, info = self.env.step(action.astype(np.float32))
            reward += r
            if terminated or truncated:
                break
        return obs.astype(np.float32), reward, float(info["success"])

    def render(self, size: int = 224) -> np.ndarray:
        """A (size, size, 3) uint8 frame from MMBench's view (nicklashansen/newt `tdmpc2/envs/metaworld.py`): the
        "corner2" camera moved to (0.75, 0.075, 0.7), the frame flipped upside down (MMBench flips the rows of
        what the camera gives). MMBench renders 480 x 480 and resizes to 224; this renders at `size`."""
        if self.frames is None:
            import mujoco

            from suites import GymMujocoFrames

            model = self.env.model
            camera = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "corner2")
            model.cam_pos[camera] = (0.75, 0.075, 0.7)  # a rendering-only field: the physics never reads it
            self.frames = GymMujocoFrames(self.env, camera=camera)
        return np.ascontiguousarray(self.frames(size)[::-1])

    def close(self) -> None:
        if self.frames is not None:
            self.frames.close()
