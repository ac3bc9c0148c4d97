"""Pixels: offscreen rendering per suite, the batched vector render, the frozen DINOv2 encoder (a tiny random
one saved to a folder and loaded through the real path), feature stacking, MP4 videos and `bench --obs rgb`."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import envs
from conftest import ROOT

SIZE = 64  # small frames keep software GL fast; the default 224 is covered by one task

# one task per suite that renders; build failures for a missing package or asset skip that suite
RENDER_TASKS = {
    "dmcontrol": "cartpole-swingup",
    "dmcontrol-ext": "spinner-spin",
    "dmcontrol-heldout": "walker-walk-incline",
    "mujoco": "mujoco-reacher",
    "metaworld": "mw-reach",
    "atari": "atari-pong",
    "box2d": "lunarlander-land",
    "pygame": "pygame-cowboy",
    "ogbench": "og-point-arena",
    "robodesk": "rd-push-red",
}


def _make(task: str):
    try:
        return envs.make_env(task, seed=0)
    except envs.NotAvailableError as exc:
        pytest.skip(f"{task}: {exc}")


@pytest.mark.parametrize("suite", list(RENDER_TASKS))
def test_render_shape_and_dtype(suite):
    env = _make(RENDER_TASKS[suite])
    env.reset()
    env.step(np.zeros(env.spec_.action_dim))
    frame = env.render_rgb(SIZE)
    assert frame.shape == (SIZE, SIZE, 3) and frame.dtype == np.uint8
    assert frame.std() > 0, "a blank frame"
    env.close()


def test_render_default_size_and_state_unchanged():
    """224 x 224 by default, and rendering never changes a rollout."""
    a, b = envs.make_env("cartpole-swingup", 0), envs.make_env("cartpole-swingup", 0)
    a.reset(), b.reset()
    assert a.render_rgb().shape == (224, 224, 3)
    for t in range(3):
        action = np.full(1, 0.3 * t)
        obs_a, *_ = a.step(action)
        a.render_rgb(SIZE)
        obs_b, *_ = b.step(action)
        np.testing.assert_array_equal(obs_a, obs_b)


def test_maniskill_renders_only_when_built_with_its_camera():
    try:
        env = envs.make_env("ms-push-cube", 0)
    except envs.NotAvailableError as exc:
        pytest.skip(f"ManiSkill does not build here: {exc}")
    with pytest.raises(envs.NotAvailableError, match="only when built with their camera"):
        env.render_rgb(envs.RENDER_SIZE)  # state envs allocate no render target
    env.close()
    env = envs.make_env("ms-push-cube", 0, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render_rgb(envs.RENDER_SIZE)
    assert frame.shape == (envs.RENDER_SIZE, envs.RENDER_SIZE, 3) and frame.std() > 0  # a scene, not a blank
    with pytest.raises(envs.NotAvailableError, match="asked for 64 x 64"):
        env.render_rgb(64)
    env.close()


def test_vector_render_batched_and_final_frames():
    tasks = ["pygame-landing", "atari-pong"]  # 200 and 1000 steps per episode
    vec = envs.make_multitask_env(tasks, 0, mode="sync", encoder="onehot", render_size=SIZE)
    obs, info = vec.reset(seed=0)
    assert info["rgb"].shape == (2, SIZE, SIZE, 3) and info["rgb"].dtype == np.uint8
    frames = vec.render_rgb(SIZE)
    assert frames.shape == (2, SIZE, SIZE, 3) and frames.dtype == np.uint8
    np.testing.assert_array_equal(frames, info["rgb"])  # on demand == rendered inside reset
    assert vec.render_rgb(SIZE, env_ids=[1]).shape == (1, SIZE, SIZE, 3)
    zero = np.zeros((2, envs.MAX_ACTION_DIM), np.float32)
    for _ in range(int(vec.episode_lengths[0])):  # the landing game's episode ends first
        obs, _, _, truncated, info = vec.step(zero)
    assert truncated[0] and not truncated[1]
    assert info["final_rgb"].shape == (2, SIZE, SIZE, 3)
    np.testing.assert_array_equal(vec.render_rgb(SIZE), info["rgb"])  # obs frames: the new episode's first
    vec.close()


def test_vector_render_async():
    vec = envs.make_multitask_env(["pygame-cowboy", "pygame-pong"], 0, mode="async", encoder="onehot")
    vec.reset(seed=0)
    assert vec.render_rgb(SIZE).shape == (2, SIZE, SIZE, 3)
    assert vec.render_rgb(SIZE, env_ids=[1]).shape == (1, SIZE, SIZE, 3)
    vec.close()


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    return envs.make_tiny_dinov2(tmp_path_factory.mktemp("tiny_dinov2"), image_size=56)


def test_encoder_shapes_and_properties(tiny_model):
    encoder = envs.VisionEncoder(str(tiny_model), device="cpu")
    frames = torch.randint(0, 256, (5, 56, 56, 3), dtype=torch.uint8)
    features = encoder.encode(frames, chunk_size=2)
    assert features.shape == (5, encoder.feature_dim) == (5, 32) and features.dtype == torch.float32
    assert not features.requires_grad
    assert encoder.num_parameters == sum(p.numel() for p in encoder.model.parameters()) > 0
    assert encoder.name == str(tiny_model)
    # chunking changes nothing; a numpy batch works too; a size off the patch grid is resized
    torch.testing.assert_close(features, encoder.encode(frames.numpy(), chunk_size=16))
    assert encoder.encode(torch.zeros((1, 60, 60, 3), dtype=torch.uint8)).shape == (1, 32)
    with pytest.raises(ValueError):
        encoder.encode(frames.float())
    with pytest.raises(ValueError, match="CUDA only"):
        envs.VisionEncoder(str(tiny_model), device="cpu", dtype=torch.bfloat16)


def test_encoder_normalisation_by_hand(tiny_model):
    """[0, 1] scaling, ImageNet mean/std, CLS token of the last hidden state, computed here for one frame."""
    encoder = envs.VisionEncoder(str(tiny_model), device="cpu")
    frame = torch.randint(0, 256, (1, 56, 56, 3), dtype=torch.uint8)
    x = frame.permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        expected = encoder.model(pixel_values=(x - mean) / std).last_hidden_state[:, 0]
    torch.testing.assert_close(encoder.encode(frame), expected)


def test_encoder_frozen_under_a_downstream_step(tiny_model):
    encoder = envs.VisionEncoder(str(tiny_model), device="cpu")
    encoder.train()
    assert not encoder.model.training
    assert all(not p.requires_grad for p in encoder.parameters())
    before = [p.clone() for p in encoder.model.parameters()]
    head = torch.nn.Linear(encoder.feature_dim, 1)
    optimizer = torch.optim.Adam(list(head.parameters()) + list(encoder.parameters()), lr=1e-1)
    loss = head(encoder.encode(torch.randint(0, 256, (4, 56, 56, 3), dtype=torch.uint8))).pow(2).mean()
    loss.backward()
    optimizer.step()
    for b, p in zip(before, encoder.model.parameters(), strict=True):
        torch.testing.assert_close(b, p, rtol=0, atol=0)
    assert head.weight.grad is not None


def test_missing_weights_one_line(tmp_path):
    with pytest.raises(envs.NotAvailableError) as info:
        envs.VisionEncoder("facebook/dinov2-nonexistent-for-test", device="cpu")
    message = str(info.value)
    assert "\n" not in message and "hf download facebook/dinov2-nonexistent-for-test" in message
    assert "snapshot_download" in message and "folder" in message
    with pytest.raises(envs.NotAvailableError, match="config.json"):
        envs.VisionEncoder(str(tmp_path), device="cpu")


def test_feature_stack():
    stack = envs.FeatureStack(num_envs=2, num_frames=3, feature_dim=2)
    first = torch.tensor([[1.0, 1.0], [2.0, 2.0]])
    out = stack.reset(first)
    assert out.shape == (2, 6) and stack.dim == 6
    torch.testing.assert_close(out[0], torch.tensor([1.0, 1, 1, 1, 1, 1]))
    out, final = stack.step(torch.tensor([[3.0, 3.0], [4.0, 4.0]]))
    assert final is None
    torch.testing.assert_close(out[0], torch.tensor([1.0, 1, 1, 1, 3, 3]))
    # env 1 finishes: its last features close its history, its new episode starts from repeated first features
    new = torch.tensor([[5.0, 5.0], [9.0, 9.0]])
    out, final = stack.step(
        new, done=torch.tensor([False, True]), final_features=torch.tensor([[0.0, 0], [6, 6]])
    )
    torch.testing.assert_close(out[0], torch.tensor([1.0, 1, 3, 3, 5, 5]))
    torch.testing.assert_close(out[1], torch.tensor([9.0, 9, 9, 9, 9, 9]))
    torch.testing.assert_close(final[1], torch.tensor([2.0, 2, 4, 4, 6, 6]))


def test_tile_frames():
    frames = np.stack([np.full((4, 6, 3), i, np.uint8) for i in range(5)])
    grid = envs.tile_frames(frames)
    assert grid.shape == (2 * 4, 3 * 6, 3)
    assert grid[0, 0, 0] == 0 and grid[0, 6, 0] == 1 and grid[4, 0, 0] == 3 and grid[4, 12, 0] == 0
    assert envs.tile_frames(frames, columns=5).shape == (4, 30, 3)


def test_write_video_roundtrip(tmp_path):
    import imageio

    rng = np.random.default_rng(0)
    frames = np.repeat(rng.integers(0, 256, (6, 1, 1, 3), dtype=np.uint8), 64, 1).repeat(48, 2)
    path = envs.write_video(tmp_path / "sub" / "episode.mp4", frames, fps=10)
    assert path.is_file() and path.stat().st_size > 0
    back = np.stack(imageio.mimread(str(path), format="FFMPEG"))
    assert back.shape == (6, 64, 48, 3) and back.dtype == np.uint8
    assert np.abs(back.astype(int) - frames.astype(int)).mean() < 12  # lossy, but the same pictures
    with pytest.raises(ValueError):
        envs.write_video(tmp_path / "bad.mp4", frames.astype(np.float32))


def test_bench_rgb_command(tiny_model):
    env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    flags = "bench --obs rgb --tasks pygame-cowboy --steps 2 --size 56 --vision-model".split()
    command = [sys.executable, "envs.py", *flags, str(tiny_model)]
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "render: 1 envs" in result.stdout and "frames/s" in result.stdout
    assert f"encode {tiny_model}:" in result.stdout
    assert "encode facebook/dinov2-base:" in result.stdout  # timed, or skipped in one line


# --------------------------------------------------------------------------------------------------------------
# make_multitask_env(obs="rgb"): [state, stacked features] tensors, and the video recorder
# --------------------------------------------------------------------------------------------------------------

# pygame games render fast; their episodes are shortened here (the protocol is the same at any length) so that
# episodes end within a few steps, alone and together (steps 12 and 18)
SHORT = {"pygame-landing": 4, "pygame-cowboy": 6, "pygame-pong": 9}


@pytest.fixture
def short_episodes(monkeypatch):
    import dataclasses

    for name, length in SHORT.items():  # async workers are forked: they see the patched table too
        monkeypatch.setitem(envs.TASKS, name, dataclasses.replace(envs.TASKS[name], episode_length=length))
    return list(SHORT)


@pytest.fixture(scope="module")
def vision(tmp_path_factory):
    return envs.VisionEncoder(str(envs.make_tiny_dinov2(tmp_path_factory.mktemp("tiny_dinov2_224"))))


def _spy_batches(monkeypatch, vision) -> list[int]:
    """The batch size of every `vision.encode` call from here on."""
    sizes, encode = [], vision.encode
    monkeypatch.setattr(vision, "encode", lambda frames: sizes.append(len(frames)) or encode(frames))
    return sizes


def _actions(seed: int, steps: int, n: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (steps, n, envs.MAX_ACTION_DIM)).astype(np.float32)


class DirectPixels:
    """The reference: a render_size vector env's frames, one `encode` of [new frames; final frames of the ended
    envs] per step (skipped with final_obs=False), FeatureStack, and the state columns in front."""

    def __init__(self, vision, vec, frame_stack: int, state_dim: int, final_obs: bool = True):
        self.vision, self.vec, self.state_dim, self.final_obs = vision, vec, state_dim, final_obs
        self.stack = envs.FeatureStack(vec.num_envs, frame_stack, vision.feature_dim)

    def _cat(self, state, features):
        return torch.cat([torch.as_tensor(state[:, : self.state_dim]), features], 1)

    def reset(self, **kwargs):
        obs, infos = self.vec.reset(**kwargs)
        return self._cat(obs, self.stack.reset(self.vision.encode(infos["rgb"]))), infos

    def step(self, action):
        obs, _, term, trunc, infos = self.vec.step(action)
        done = term | trunc
        ended = np.flatnonzero(done) if self.final_obs else []
        features = self.vision.encode(
            np.concatenate([infos["rgb"], infos["final_rgb"][ended]]) if len(ended) else infos["rgb"]
        )
        n, last = len(obs), None
        if len(ended):
            last = torch.zeros_like(features[:n])
            last[ended] = features[n:]
        stacked, last_stacked = self.stack.step(features[:n], done, last)
        final = None if last_stacked is None else self._cat(infos["final_obs"], last_stacked)
        return self._cat(obs, stacked), final, done, infos


@pytest.mark.parametrize(
    "mode, frame_stack, state_dim, rank, world_size, envs_per_task",
    [("sync", 1, 128, 0, 1, 1), ("sync", 3, 7, 0, 1, 1), ("async", 3, 7, 0, 1, 1), ("sync", 2, 5, 1, 2, 2)],
    ids=["sync-k1", "sync-k3", "async-k3", "rank1of2"],
)
def test_rgb_observations_equal_direct_computation(
    monkeypatch, short_episodes, vision, mode, frame_stack, state_dim, rank, world_size, envs_per_task
):
    shard = dict(envs_per_task=envs_per_task, encoder="onehot", rank=rank, world_size=world_size)
    vec = envs.make_multitask_env(
        short_episodes,
        3,
        mode=mode,
        obs="rgb",
        vision=vision,
        frame_stack=frame_stack,
        state_dim=state_dim,
        **shard,
    )
    reference = envs.make_multitask_env(short_episodes, 3, mode="sync", render_size=envs.RENDER_SIZE, **shard)
    direct = DirectPixels(vision, reference, frame_stack, state_dim)
    n = vec.num_envs
    assert (
        vec.feature_dim == frame_stack * vision.feature_dim and vec.obs_width == state_dim + vec.feature_dim
    )
    assert vec.single_observation_space.shape == (vec.obs_width,)
    assert vec.task_ids.tolist() == direct.vec.task_ids.tolist()
    batches = _spy_batches(monkeypatch, vision)
    try:
        obs, _ = vec.reset(seed=5)
        expected, _ = direct.reset(seed=5)
        assert obs.dtype == torch.float32 and obs.shape == (n, vec.obs_width)
        assert torch.equal(obs, expected)
        ends = 0
        for action in _actions(0, 19, n):
            obs, _, term, trunc, infos = vec.step(action)
            expected, expected_final, done, _ = direct.step(action)
            np.testing.assert_array_equal(term | trunc, done)
            assert torch.equal(obs, expected)
            if done.any():
                ends += 1
                assert (
                    isinstance(infos["final_obs"], torch.Tensor)
                    and infos["_final_obs"].tolist() == done.tolist()
                )
                assert torch.equal(infos["final_obs"][done], expected_final[done])
            else:
                assert "final_obs" not in infos
        assert ends >= 3
        # one encoder batch per reset and step: n new frames, then one final frame per ended episode
        assert batches[0::2] == batches[1::2]  # the env's call, then the reference's on the same batch
        assert len(batches) == 2 * 20 and max(batches) > n
    finally:
        vec.close()
        direct.vec.close()


def test_rgb_final_obs_false_skips_the_final_frames(monkeypatch, short_episodes, vision):
    sync = dict(mode="sync", encoder="onehot")
    vec = envs.make_multitask_env(short_episodes, 3, obs="rgb", vision=vision, final_obs=False, **sync)
    reference = envs.make_multitask_env(short_episodes, 3, render_size=envs.RENDER_SIZE, **sync)
    direct = DirectPixels(vision, reference, 1, 128, final_obs=False)
    batches = _spy_batches(monkeypatch, vision)
    obs, _ = vec.reset(seed=1)
    assert torch.equal(obs, direct.reset(seed=1)[0])
    for action in _actions(1, 12, 3):
        obs, _, term, trunc, infos = vec.step(action)
        expected, _, done, reference = direct.step(action)
        assert torch.equal(obs, expected)
        if done.any():  # the state array, as a state env gives it
            assert isinstance(infos["final_obs"], np.ndarray)
            np.testing.assert_array_equal(infos["final_obs"], reference["final_obs"])
    assert set(batches) == {3}
    vec.close()
    direct.vec.close()


def test_rgb_arguments_are_checked_in_one_line(vision):
    for kwargs, match in [
        (dict(obs="pixels"), "unknown obs 'pixels'.*valid: state, rgb"),
        (dict(obs="rgb"), "needs vision="),
        (dict(obs="rgb", vision=vision, frame_stack=0), "frame_stack must be >= 1"),
        (dict(obs="rgb", vision=vision, state_dim=129), r"state_dim must be in \[1, 128\]"),
        (dict(obs="rgb", vision=vision, render_size=64), "renders 224 x 224"),
    ]:
        with pytest.raises(ValueError, match=match) as info:
            envs.make_multitask_env(["pygame-landing"], 0, mode="sync", encoder="onehot", **kwargs)
        assert "\n" not in str(info.value)


def _raw_clips(monkeypatch):
    """The recorder's clips as their raw frames (the MP4 encoding is lossy; write_videos is tested with it)."""
    monkeypatch.setattr(envs, "_mp4_bytes", lambda frames: frames)


def test_recorder_first_episode_of_each_tasks_first_env(monkeypatch, short_episodes):
    _raw_clips(monkeypatch)
    vec = envs.make_multitask_env(short_episodes, 4, envs_per_task=2, mode="sync", encoder="onehot")
    rendered = []
    render = vec.render_rgb
    monkeypatch.setattr(
        vec, "render_rgb", lambda size, ids=None: rendered.append(list(ids)) or render(size, ids)
    )
    vec.record_videos()
    vec.reset(seed=2)
    seen = [render(envs.RENDER_SIZE)]
    for action in _actions(2, 12, vec.num_envs):
        vec.step(action)
        seen.append(render(envs.RENDER_SIZE))
    clips = vec.pop_videos()
    assert list(clips) == short_episodes  # task order; one clip per task, from its first env (0, 2, 4)
    for k, name in enumerate(short_episodes):
        frames, j = clips[name], 2 * k
        assert frames.shape == (SHORT[name], envs.RENDER_SIZE, envs.RENDER_SIZE, 3)  # one per action taken
        np.testing.assert_array_equal(frames, np.stack(seen)[: SHORT[name], j])  # the reset frame first
    # a state run renders only the recorded envs, and only while their first episode runs
    assert rendered[0] == [0, 2, 4] and rendered[SHORT["pygame-landing"]] == [2, 4] and rendered[-1] == [4]
    assert len(rendered) == max(SHORT.values())
    # pop_videos disarmed: the next evaluation records nothing unless armed again
    vec.reset(seed=2)
    for action in _actions(2, 5, vec.num_envs):
        vec.step(action)
    assert vec.pop_videos() == {} and len(rendered) == max(SHORT.values())
    vec.close()


def test_recorder_rgb_frames_are_the_state_runs(monkeypatch, short_episodes, vision):
    """Under rgb (here async) the clips are the frames the encoder saw, the same pictures a (sync) state run
    renders; under torchrun a rank records its own tasks."""
    _raw_clips(monkeypatch)
    shard = dict(envs_per_task=1, encoder="onehot", rank=0, world_size=2)
    state = envs.make_multitask_env(short_episodes, 4, mode="sync", **shard)
    rgb = envs.make_multitask_env(short_episodes, 4, mode="async", obs="rgb", vision=vision, **shard)
    clips = {}
    for name, vec in (("state", state), ("rgb", rgb)):
        vec.record_videos()
        vec.reset(seed=6)
        for action in _actions(6, 9, vec.num_envs):
            vec.step(action)
        clips[name] = vec.pop_videos()
        vec.close()
    assert list(clips["state"]) == list(clips["rgb"]) == ["pygame-landing", "pygame-pong"]  # tasks 0 and 2
    for name in clips["state"]:
        assert len(clips["rgb"][name]) == SHORT[name]
        np.testing.assert_array_equal(clips["rgb"][name], clips["state"][name])


def test_recorder_mp4s_and_write_videos(tmp_path):
    """Real episode lengths and MP4 bytes: mujoco-reacher's 50-step episode is a 50-frame video."""
    import imageio

    vec = envs.make_multitask_env(["mujoco-reacher"], 0, mode="sync", encoder="onehot")
    vec.record_videos()
    vec.reset(seed=0)
    for action in _actions(0, 50, 1):
        vec.step(action)
    clips = vec.pop_videos()
    vec.close()
    assert list(clips) == ["mujoco-reacher"] and isinstance(clips["mujoco-reacher"], bytes)
    paths = envs.write_videos(tmp_path / "videos", 1200, clips)
    assert paths == {"mujoco-reacher": tmp_path / "videos" / "mujoco-reacher" / "step_1200.mp4"}
    frames = np.stack(imageio.mimread(str(paths["mujoco-reacher"]), format="FFMPEG", memtest=False))
    assert frames.shape == (50, envs.RENDER_SIZE, envs.RENDER_SIZE, 3)
    assert envs.VIDEO_FPS == 15
