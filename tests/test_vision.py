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


def test_maniskill_render_is_not_available():
    try:
        env = envs.make_env("ms-push-cube", 0)
    except envs.NotAvailableError as exc:
        pytest.skip(f"ManiSkill does not build here: {exc}")
    with pytest.raises(envs.NotAvailableError, match="state-only"):
        env.render_rgb(SIZE)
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
    command = [sys.executable, "envs.py", "bench", "--obs", "rgb", "--tasks", "pygame-cowboy",
               "--steps", "2", "--size", "56", "--vision-model", str(tiny_model)]  # fmt: skip
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "render: 1 envs" in result.stdout and "frames/s" in result.stdout
    assert f"encode {tiny_model}:" in result.stdout
    assert "encode facebook/dinov2-base:" in result.stdout  # timed, or skipped in one line
