"""Backends of the MMBench domains, one module per domain; `envs.py` is the one interface the agents import.

A domain module `suites/<name>.py` holds:
    SUITE                      the suite key (`atari`, ...); `HELDOUT` too where the domain has held-out tasks
    specs() -> list[TaskSpec]  its task table in MMBench order (plain Python: importing the module never
                               imports the simulator, so `envs.py list` works without the optional package)
    Backend(spec, seed)        one task: `reset(seed | None) -> obs` (float32, native size) and
                               `step(action) -> (obs, reward, success)`, action float64 in [-1, 1]^action_dim,
                               reward summed over the action repeat, success 0/1 (0 where the task has none)
The simulator package is imported inside `Backend` through `require`, so a missing package fails with one line
naming it and the pip command, for that domain only.
"""

from __future__ import annotations

import importlib
import os
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np


class NotAvailableError(ValueError):
    """A registered task or encoder that cannot be built on this installation."""


def require(module: str, pip_name: str):
    """Imports an optional package or fails with one line naming the pip command."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise NotAvailableError(
            f"this task needs the '{module}' package: pip install {pip_name} ({exc})"
        ) from None


@contextmanager
def global_rng_from(rng: np.random.RandomState):
    """Makes numpy's global legacy RNG draw from `rng` inside the block, then puts the caller's state back.

    MMBench draws some tasks' randomness from numpy's global RNG; a backend keeps its own `RandomState(seed)` and
    runs the drawing calls inside this block, so that `np.random.seed(s)` plus seed s gives MMBench's numbers,
    while every env of a vector env has its own reproducible stream and the caller's global RNG is untouched.
    """
    outside = np.random.get_state()
    np.random.set_state(rng.get_state())
    try:
        yield
    finally:
        rng.set_state(np.random.get_state())
        np.random.set_state(outside)


def heuristic_discount(episode_length: int) -> float:
    """MMBench's default discount: (f - 1) / f with f = episode_length / 5, clipped to [0.95, 0.995]."""
    frames = episode_length / 5
    return float(np.clip((frames - 1) / frames, 0.95, 0.995))


@dataclass(frozen=True)
class TaskSpec:
    name: str
    suite: str
    body: str  # what is being controlled (shared by the tasks of one body)
    goal: str  # what the task asks for
    obs_dim: int  # native flat observation size before padding
    action_dim: int
    episode_length: int  # agent steps
    action_repeat: int
    discount: float
    # score = clip((return - lo) / (hi - lo), 0, 1); None means "success flag at the final step"
    score_range: tuple[float, float] | None
    native_id: str  # how the backend finds the task (dm_control "domain/task", gymnasium id, ...)
    has_success: bool = False  # whether the task defines success (eval.csv leaves the column empty otherwise)

    @property
    def instruction(self) -> str:
        return f"{self.body} {self.goal}"

    @property
    def score_rule(self) -> str:
        if self.score_range is None:
            return "success at final step"
        lo, hi = self.score_range
        shifted = "R" if lo == 0 else f"(R + {-lo:g})"
        return f"clip({shifted} / {hi - lo:g}, 0, 1)"

    def score(self, episode_return: float, success: float) -> float:
        if self.score_range is None:
            return float(success)
        lo, hi = self.score_range
        return float(np.clip((episode_return - lo) / (hi - lo), 0.0, 1.0))


# --------------------------------------------------------------------------------------------------------------
# Rendering helpers shared by the backends: `Backend.render(size) -> (size, size, 3) uint8`, headless
# --------------------------------------------------------------------------------------------------------------


def resize_frame(frame: np.ndarray, size: int) -> np.ndarray:
    """A (size, size, 3) uint8 copy of an (H, W, 3) uint8 frame; aspect ratio not kept (as MMBench's resize).

    PIL's bilinear filter widens its kernel when it shrinks, i.e. it is antialiased, like the torchvision
    resize MMBench calls; pillow is always installed (matplotlib depends on it)."""
    frame = np.asarray(frame, dtype=np.uint8)
    if frame.shape[:2] == (size, size):
        return np.ascontiguousarray(frame)
    from PIL import Image

    return np.asarray(Image.fromarray(frame).resize((size, size), Image.BILINEAR), dtype=np.uint8)


def shrink_to_fit(frame: np.ndarray, size: int) -> np.ndarray:
    """MMBench's rule for the gymnasium-based domains: resize only a frame larger than size x size; a frame that
    is already small enough is centred on a black size x size canvas (the Atari rule; a no-op at equal size)."""
    frame = np.asarray(frame, dtype=np.uint8)
    h, w = frame.shape[:2]
    if h > size or w > size:
        return resize_frame(frame, size)
    canvas = np.zeros((size, size, 3), dtype=np.uint8)
    top, left = (size - h) // 2, (size - w) // 2
    canvas[top : top + h, left : left + w] = frame[..., :3]
    return canvas


class GymMujocoFrames:
    """Offscreen frames of a gymnasium `MujocoEnv` at any size, from the camera its own `render()` would use.

    gymnasium's env holds one renderer of a fixed size; this keeps one renderer per requested size on the same
    model and data. The camera is the env renderer's: its fixed camera where it resolved one, else its free
    camera with the env's `default_camera_config`. `camera` (an id or a name) overrides it, `free_camera` sets
    attributes (`distance`, `lookat`, ...) of the free camera after the env's config."""

    def __init__(self, env, camera: int | str | None = None, free_camera: dict | None = None):
        self.env, self.camera, self.free_camera, self.renderers = env, camera, free_camera or {}, {}

    def _renderer(self, size: int):
        if size not in self.renderers:
            import mujoco
            from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

            own = self.env.mujoco_renderer
            camera_id = own.camera_id
            if isinstance(self.camera, str):
                camera_id = mujoco.mj_name2id(self.env.model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera)
                assert camera_id >= 0, f"no camera named {self.camera}"
            elif self.camera is not None:
                camera_id = self.camera
            renderer = MujocoRenderer(
                self.env.model, self.env.data, own.default_cam_config, size, size, camera_id=camera_id
            )
            viewer = renderer._get_viewer("rgb_array")  # made now, so that the free camera can be set below
            for key, value in self.free_camera.items():
                if key == "lookat":  # the first len(value) coordinates; the others keep the env's own
                    viewer.cam.lookat[: len(value)] = value
                else:
                    setattr(viewer.cam, key, value)
            self.renderers[size] = renderer
            _close_at_exit(self)
        return self.renderers[size]

    def __call__(self, size: int) -> np.ndarray:
        return np.ascontiguousarray(self._renderer(size).render("rgb_array"), dtype=np.uint8)

    def close(self) -> None:
        for renderer in self.renderers.values():
            renderer.close()
        self.renderers = {}


def mujoco_track_camera(model) -> int:
    """The id of the model's camera named "track", or -1 (free camera).

    MMBench pins gymnasium 0.29.1, whose renderer uses a model camera named "track" when the env names none;
    gymnasium 1.x renders such envs from the free camera instead. Passing this id keeps MMBench's view."""
    import mujoco

    return int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "track"))


class CameraFrames:
    """Offscreen frames of a raw MuJoCo model and data from one camera (an id, a name or an `MjvCamera`), one
    `mujoco.Renderer` per requested size."""

    def __init__(self, model, data, camera):
        self.model, self.data, self.camera, self.renderers = model, data, camera, {}

    def __call__(self, size: int) -> np.ndarray:
        if size not in self.renderers:
            import mujoco

            self.renderers[size] = mujoco.Renderer(self.model, size, size)
            _close_at_exit(self)
        renderer = self.renderers[size]
        renderer.update_scene(self.data, camera=self.camera)
        return np.ascontiguousarray(renderer.render(), dtype=np.uint8)

    def close(self) -> None:
        for renderer in self.renderers.values():
            renderer.close()
        self.renderers = {}


def free_camera(lookat, distance: float, azimuth: float, elevation: float):
    """A free `mujoco.MjvCamera` looking at `lookat` from `distance` at the given angles (degrees)."""
    import mujoco

    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = lookat
    camera.distance, camera.azimuth, camera.elevation = distance, azimuth, elevation
    return camera


_OPEN_FRAMES: list = []


def _close_at_exit(frames) -> None:
    """Frees the GL contexts of every `GymMujocoFrames` and `CameraFrames` when the interpreter exits, before module teardown.

    At exit, gymnasium's viewers free their contexts from `__del__` after the modules they call are gone, and
    mujoco's EGL module terminates the process-wide EGL display that dm_control's contexts live on too, so both
    would print tracebacks on exit (harmless but noisy). Here the contexts go first and the display is left
    for the process exit to release."""
    import atexit
    import weakref

    if not _OPEN_FRAMES:
        if os.environ.get("MUJOCO_GL") == "egl":
            from mujoco import egl

            atexit.unregister(egl.EGL.eglTerminate)
        atexit.register(lambda: [f.close() for f in (ref() for ref in _OPEN_FRAMES) if f is not None])
    _OPEN_FRAMES.append(weakref.ref(frames))
