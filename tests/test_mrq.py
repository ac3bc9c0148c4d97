"""Tests of mrq_multitask.py: building blocks, update mechanics, checkpoints, and subprocess smoke runs."""

from __future__ import annotations

import csv
import functools
import importlib.util
import io
import json
import os
import subprocess
import sys
import typing
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import envs  # noqa: E402
import mrq_multitask as mrq  # noqa: E402

CPU = torch.device("cpu")


def make_args(*flags: str, num_tasks: int = 2) -> mrq.Args:
    args = mrq.parse_args(["--model-size", "small", "--batch-size", "32", *flags])
    mrq.resolve_defaults(args, list(envs.TASKS)[:num_tasks])  # any tasks: their count decides
    return args


def two_task_agent(*flags: str, device: torch.device = CPU):
    """An agent for a 1-action-dim task and a 4-action-dim task, and a buffer of random episodes."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    args = make_args(*flags)
    masks = np.zeros((2, 16), np.float32)
    masks[0, :1], masks[1, :4] = 1, 1
    emb = rng.standard_normal((2, 24)).astype(np.float32)
    agent = mrq.MRQAgent(args, emb, masks, np.array([0.99, 0.95], np.float32), 20, device)
    horizon = max(args.enc_horizon, args.q_horizon)
    buf = mrq.ReplayBuffer(2, 400, horizon, np.array([0, 1]), 20, 4, args.prioritized, args.sampling, device)
    for t in range(300):
        obs = np.zeros((2, 128), np.float32)
        obs[:, :20] = rng.standard_normal((2, 20))
        act = rng.uniform(-1, 1, (2, 16)).astype(np.float32) * masks
        trunc = np.array([t % 100 == 99, t % 50 == 49])
        buf.add(obs, act, rng.random(2), np.zeros(2, bool), trunc, obs)
    return agent, buf


def state_tensors(agent) -> list[torch.Tensor]:
    """Every tensor an update reads besides the optimiser states: the networks, their targets, the scales."""
    modules = [t for n in agent.nets + agent.targets for t in (*n.parameters(), *n.buffers())]
    return modules + [agent.reward_scale, agent.target_reward_scale, agent.policy_scale]


def snapshot(obj):
    """A deep copy through torch.save, the way checkpoints are written."""
    f = io.BytesIO()
    torch.save(obj, f)
    f.seek(0)
    return torch.load(f, weights_only=False)


# ---------------------------------------------------------------------------------------------------------------
# building blocks
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("symlog_space,bins", [(True, 101), (False, 65)])
def test_two_hot_round_trip_and_cross_entropy(symlog_space, bins):
    th = mrq.TwoHot(bins, 10.0, symlog_space, CPU)
    x = torch.tensor([0.0, 0.37, -1.5, 2.0, 13.0, -250.0, 1000.0])
    enc = th.encode(x)
    assert torch.allclose(enc.sum(-1), torch.ones(len(x)))
    assert ((enc > 0).sum(-1) <= 2).all()
    decoded = th.decode(enc.clamp_min(1e-30).log())
    assert torch.allclose(decoded, x, rtol=1e-4, atol=1e-4)
    # cross-entropy is minimised by the target's own two-hot, and equals -sum p log q
    target = th.encode(torch.tensor([2.0]))
    logits = torch.randn(1, bins)
    ce = th.cross_entropy(logits, torch.tensor([2.0]))
    assert torch.allclose(ce, -(target * logits.log_softmax(-1)).sum(-1))
    assert (th.cross_entropy(target.clamp_min(1e-30).log(), torch.tensor([2.0])) < ce).all()


def test_two_hot_hand_example():
    th = mrq.TwoHot(3, 1.0, True, CPU)  # support -1, 0, 1 in symlog space
    enc = th.encode(torch.tensor([np.expm1(0.25)], dtype=torch.float32))
    assert torch.allclose(enc, torch.tensor([[0.0, 0.75, 0.25]]), atol=1e-6)


def test_multi_step_return_hand_example():
    r = torch.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    nd = torch.tensor([[1.0, 1.0, 1.0], [1.0, 0.0, 1.0]])  # the second window terminates at step 1
    gamma = torch.tensor([0.5, 0.5])
    ret, boot = mrq.multi_step_return(r, nd, gamma)
    assert torch.allclose(ret, torch.tensor([1 + 0.5 * 2 + 0.25 * 3, 1 + 0.5 * 2]))
    assert torch.allclose(boot, torch.tensor([0.125, 0.0]))


def test_lap_priorities_and_sampling_probabilities():
    td = torch.tensor([0.1, 1.0, 3.0, 10.0])
    assert torch.allclose(mrq.lap_priority(td, 1.0, 0.4), torch.tensor([1.0, 1.0, 3.0**0.4, 10.0**0.4]))
    buf = mrq.ReplayBuffer(1, 50, 2, np.zeros(1, np.int64), 128, 16, True, "windows", CPU)
    for t in range(20):
        buf.add(np.zeros((1, 128), np.float32), np.zeros((1, 16), np.float32), [1.0], [False], [t == 19], None
                if t < 19 else np.zeros((1, 128), np.float32))  # fmt: skip
    valid = buf.valid.clone()
    # truncated episode of 20 steps, horizon 2: starts 0..18 have complete windows, 19 does not
    assert valid[:19].all() and valid[19:].sum() == 0
    starts = torch.tensor([0, 1, 2, 3])
    buf.update_priority(starts, mrq.lap_priority(torch.tensor([0.5, 4.0, 9.0, 2.0]), 1.0, 0.4))
    assert torch.isclose(buf.max_priority, torch.tensor(9.0**0.4))
    torch.manual_seed(0)
    idx = buf.sample_starts(4000, 10).flatten()
    freq = torch.bincount(idx, minlength=len(buf.valid)).float() / len(idx)
    expected = buf.valid * buf.priority / (buf.valid * buf.priority).sum()
    assert freq[19:].sum() == 0
    assert torch.allclose(freq, expected, atol=0.005)
    # a new step enters with the running maximum priority
    buf.add(np.zeros((1, 128), np.float32), np.zeros((1, 16), np.float32), [1.0], [False], [False], None)
    assert torch.isclose(buf.priority[21], buf.max_priority)


def test_buffer_windows_stay_inside_episodes_and_terminations():
    buf = mrq.ReplayBuffer(1, 40, 3, np.zeros(1, np.int64), 128, 16, False, "windows", CPU)
    for t in range(10):  # episode 0 terminates after 6 steps, episode 1 is open
        obs = np.full((1, 128), float(t), np.float32)
        buf.add(
            obs, np.zeros((1, 16), np.float32), [t], [t == 5], [False], np.full((1, 128), 99.0, np.float32)
        )
    # records: 0..5 steps, 6 final obs, 7..10 steps of episode 1
    assert buf.obs[6, 0] == 99 and buf.is_step[6] == 0
    assert buf.valid[:6].tolist() == [1.0] * 6  # terminated: the last windows stay valid (masked by not_done)
    assert buf.valid[6:].sum() == 1 and buf.valid[7] == 1  # episode 1: only start 7 has 3 steps + next obs
    b = buf.gather(torch.tensor([4]), 3)
    assert b.not_done[0].tolist() == [1.0, 0.0, 1.0] and b.obs[0, 2, 0] == 99
    # past the final observation the window repeats it instead of reading episode 1's first step
    idx = buf.window(torch.tensor([4]), 3)
    assert idx[0].tolist() == [4, 5, 6, 6] and b.obs[0, 3, 0] == 99 and b.action[0, 2].abs().sum() == 0


def exact_task0_share(sampling: str, steps: int, lengths: tuple[int, int], horizon: int) -> float:
    """Task 0's share of sampled windows from first principles: each env has `steps // L` whole episodes of
    L - horizon + 1 windows and an open one with its complete windows (an episode if it has any)."""
    per_task = []
    for length in lengths:
        whole, open_steps = divmod(steps, length)
        open_windows = max(open_steps - horizon, 0)
        per_task.append(whole + (open_windows > 0) if sampling == "episodes" else
                        whole * (length - horizon + 1) + open_windows)  # fmt: skip
    return per_task[0] / sum(per_task)


@pytest.mark.parametrize("sampling", ["episodes", "windows"])
def test_task_share_of_20k_windows_matches_the_exact_value(sampling):
    steps, lengths, h = (
        430,
        (100, 25),
        5,
    )  # task 0: 4 episodes + 30 open steps; task 1: 17 + 5 (no window yet)
    buf = mrq.ReplayBuffer(2, 600, h, np.array([0, 1]), 3, 1, False, sampling, CPU)
    obs = np.zeros((2, 3), np.float32)
    for t in range(steps):
        trunc = np.array([(t + 1) % length == 0 for length in lengths])
        buf.add(obs, np.zeros((2, 1), np.float32), np.zeros(2), np.zeros(2, bool), trunc, obs)
    torch.manual_seed(0)
    start = buf.sample_starts(1000, 20).flatten()
    assert buf.valid[start].all()
    share = (start // buf.capacity == 0).float().mean().item()
    exact = exact_task0_share(sampling, steps, lengths, h)
    assert abs(share - exact) < 0.02, (
        share,
        exact,
    )  # episodes: 5/22 = 0.227 (~ 1/L); windows: 409/766 = 0.534


# 30: a ring shorter than env 0's episodes overwrites their first windows; 0.3: many short episodes (the table grows)
@pytest.mark.parametrize("capacity,p_term", [(150, 0.03), (30, 0.03), (600, 0.3)])
def test_episode_sampling_is_uniform_over_stored_episodes_then_windows(capacity, p_term):
    """Ring wrap-around, partly overwritten episodes, terminations and open episodes: every stored episode with a
    complete window is equally likely, and each of its windows within it (the test reads episode ids from obs)."""
    rng = np.random.default_rng(0)
    h, lengths = 3, np.array([40, 25])
    buf = mrq.ReplayBuffer(2, capacity, h, np.array([0, 1]), 2, 1, False, "episodes", CPU)
    episode, t = np.array([0.0, 1.0]), np.zeros(2)
    for _ in range(2 * capacity + 100):
        obs = np.stack([episode, t], 1).astype(np.float32)
        t += 1
        term = rng.random(2) < p_term
        trunc = ~term & (t >= lengths)
        final = np.stack([episode, t], 1).astype(np.float32)
        buf.add(obs, rng.uniform(-1, 1, (2, 1)), rng.random(2), term, trunc, final)
        done = term | trunc
        episode[done], t[done] = episode.max() + 1 + np.arange(done.sum()), 0
    assert buf.terminates == 1 and (buf.count == capacity).all()
    assert (buf.ep_start.shape[1] > mrq.ReplayBuffer.TABLE_START) == (p_term > 0.1)
    valid = torch.nonzero(buf.valid).squeeze(1)
    valid_ids = buf.obs[valid, 0].long()
    ids, per_episode = valid_ids.unique(return_counts=True)
    exact = torch.zeros(len(buf.valid), dtype=torch.float64)
    exact[valid] = 1.0 / (len(ids) * per_episode[torch.searchsorted(ids, valid_ids)].double())
    torch.manual_seed(1)
    start = buf.sample_starts(4000, 20).flatten()
    assert buf.valid[start].all()
    freq = torch.bincount(start, minlength=len(buf.valid)).double() / len(start)
    per_id = torch.zeros(int(ids.max()) + 1, dtype=torch.float64).index_add_(0, valid_ids, freq[valid])
    assert (per_id[ids] - 1 / len(ids)).abs().max() < 0.012, per_id[ids]
    assert set(start.tolist()) == set(valid.tolist())  # every window of every episode is reachable
    assert 0.5 * (freq - exact).abs().sum() < 0.05  # total variation to the exact distribution (noise < 0.03)


class DriftingPoint:
    """A tiny terminating task of these tests: x drifts with the action and the episode terminates once |x| > 1
    (it truncates after 40 steps); obs = [x, step / 40, episode id], reward -|x|; autoreset in the same step."""

    def __init__(self, num_envs: int, seed: int):
        self.rng = np.random.default_rng(seed)
        self.x, self.t, self.id = (
            np.zeros(num_envs),
            np.zeros(num_envs),
            np.arange(num_envs, dtype=np.float64),
        )

    def obs(self) -> np.ndarray:
        return np.stack([self.x, self.t / 40, self.id], 1).astype(np.float32)

    def step(self, action: np.ndarray):
        self.x = self.x + 0.3 * action[:, 0] + 0.05 * self.rng.standard_normal(len(self.x))
        self.t += 1
        term = np.abs(self.x) > 1
        trunc = ~term & (self.t >= 40)
        reward, final, done = -np.abs(self.x), self.obs(), term | trunc
        self.x[done], self.t[done] = 0.0, 0.0
        self.id[done] = self.id.max() + 1 + np.arange(done.sum())
        return self.obs(), reward, term, trunc, final


@pytest.mark.parametrize("flags", [(), ("--sampling", "episodes", "--no-prioritized")])
def test_hard_target_bursts_with_a_terminating_task(flags):
    """The bug: after a termination, the last windows of the episode reached slots not yet written, so the burst's
    target-latent cache was indexed past its end (last env) or into the next env's rows."""
    args = make_args("--preset", "original", "--target-update-freq", "8", *flags)
    masks = np.zeros((2, 16), np.float32)
    masks[:, 0] = 1
    torch.manual_seed(0)
    agent = mrq.MRQAgent(args, np.ones((2, 4), np.float32), masks, np.full(2, 0.99, np.float32), 3, CPU)
    buf = mrq.ReplayBuffer(2, 400, 5, np.array([0, 1]), 3, 1, args.prioritized, args.sampling, CPU)
    env, rng = DriftingPoint(2, seed=0), np.random.default_rng(1)
    obs = env.obs()
    for _ in range(2000):
        action = rng.uniform(-1, 1, (2, 1)).astype(np.float32)
        next_obs, reward, term, trunc, final = env.step(action)
        buf.add(obs, action, reward, term, trunc, final)
        obs = next_obs
        if buf.count.min() > 150 and term[1]:
            break  # the last env terminated just now: the writes end right after its final record
    assert term[1] and buf.terminates == 1
    start = torch.nonzero(buf.valid).squeeze(1)
    idx = buf.window(start, 5)
    env_of = idx // buf.capacity
    assert (env_of == (start // buf.capacity).unsqueeze(1)).all()
    assert (idx % buf.capacity < torch.as_tensor(buf.count)[env_of]).all()  # written records only
    assert (buf.obs[idx, 2] == buf.obs[start, 2].unsqueeze(1)).all()  # of the window's own episode
    b = buf.gather(start, 5, agent.burst_latents(buf))
    direct = agent.encoder_target.zs(b.obs[:, 1:6], b.task.unsqueeze(1).expand(-1, 5), agent.emb)
    assert torch.allclose(b.target_zs, direct, atol=1e-5)
    for _ in range(
        9
    ):  # a period start (copy + burst of 8 encoder updates from the cache), then a whole period
        agent.update(buf)
    assert agent.updates == 9 and all(torch.isfinite(v).all() for v in agent.metrics.values())


def test_buffer_bytes_match_the_sizing_function():
    for prioritized in (False, True):
        buf = mrq.ReplayBuffer(3, 50, 5, np.arange(3), 7, 2, prioritized, "windows", CPU)
        per_record = [
            t for t in vars(buf).values() if isinstance(t, torch.Tensor) and t.dim() and len(t) == 150
        ]
        assert (
            buf.nbytes
            == sum(t.nbytes for t in per_record)
            == 150 * mrq.ReplayBuffer.record_bytes(7, 2, prioritized)
        )


def test_replay_capacity_from_buffer_size_and_budget():
    args = make_args("--total-timesteps", "10000000", "--buffer-size", "10000000")
    dmc, mixed = (
        [envs.TASKS["walker-walk"]] * 21,
        [envs.TASKS["pygame-landing"]] + [envs.TASKS["walker-walk"]] * 20,
    )

    def capacity(specs, saved=None):  # the rings of one env (its memory always fits)
        return mrq.replay_capacity(args, specs, 1, 200, CPU, saved)

    per_env = 10_000_000 // 21  # dmcontrol: 21 envs, 500-step episodes; + each episode's last observation
    assert capacity(dmc) == per_env + per_env // 500 + 2
    args.total_timesteps = 21 * 3000  # capped at what the run fills
    assert capacity(dmc) == 3000 + 6 + 2
    # the shortest episodes (pygame-landing's 200 steps) end most often: a record for each last observation
    assert capacity(mixed) == 3000 + 15 + 2
    args.total_timesteps = 21 * 100  # but at least one whole episode (an episode never overwrites itself)
    assert capacity(dmc) == 502
    assert capacity(dmc, saved=777) == 777  # a resume keeps its checkpoint's rings
    args.buffer_size = 21 * 499
    with pytest.raises(ValueError, match="--buffer-size"):
        capacity(dmc)


def test_buffer_that_does_not_fit_fails_before_any_env_is_built(monkeypatch, capsys):
    monkeypatch.setattr(mrq.envs, "make_multitask_env", lambda *a, **k: pytest.fail("an env was built"))
    with pytest.raises(SystemExit) as e:
        mrq.main(["--tasks", "walker-walk", "--total-timesteps", str(10**13), "--buffer-size", str(10**13)])
    lines = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(lines) == 1 and "--buffer-size" in lines[0] and "free" in lines[0], lines


def test_step_checkpoint_is_a_small_fraction_of_latest(tmp_path):
    """At a fill of 21 DMC-sized envs x 20k records (1/24 of the default 10M transitions) the periodic checkpoint,
    without the buffer, is a small fraction of latest.pt; a tiny run's buffer is smaller than the networks."""
    torch.manual_seed(0)
    args = make_args(num_tasks=21)
    masks = np.zeros((21, 16), np.float32)
    masks[:, :12] = 1
    emb = np.random.default_rng(0).standard_normal((21, 512)).astype(np.float32)
    agent = mrq.MRQAgent(args, emb, masks, np.full(21, 0.99, np.float32), 78, CPU)
    buf = mrq.ReplayBuffer(21, 20_000, 5, np.arange(21), 78, 12, False, "episodes", CPU)
    for _ in range(8):
        buf.add(
            np.ones((21, 78)), np.zeros((21, 12)), np.ones(21), np.zeros(21, bool), np.zeros(21, bool), None
        )
    agent.update(buf)  # optimiser states exist, as in any checkpoint after the seeding phase
    buf.count[:] = buf.capacity  # a full ring (the contents do not change the sizes)
    args.run_dir = str(tmp_path)
    run = mrq.Run(
        args, mrq.Dist(), CPU, [f"task{i}" for i in range(21)], None, None, agent, buf, None, global_step=8
    )
    os.makedirs(tmp_path / "checkpoints")
    mrq.save(run)  # what the training loop writes
    step_state = torch.load(tmp_path / "checkpoints" / "step_8.pt", weights_only=False)
    step_bytes, latest_bytes = (
        os.path.getsize(tmp_path / "checkpoints" / f) for f in ("step_8.pt", "latest.pt")
    )
    assert "buffer" not in step_state and latest_bytes - step_bytes >= buf.nbytes
    assert step_bytes < 0.2 * latest_bytes, (step_bytes, latest_bytes)


# ---------------------------------------------------------------------------------------------------------------
# agent mechanics
# ---------------------------------------------------------------------------------------------------------------


def test_masks_zero_padded_dims_in_acting_targets_and_losses():
    agent, buf = two_task_agent()
    obs, task = torch.randn(6, 128), torch.tensor([0, 1, 0, 1, 0, 1])
    for explore in (True, False):
        a = agent.act(obs, task, explore)
        assert (a[task == 0, 1:] == 0).all() and (a[task == 1, 4:] == 0).all()
        assert (a[task == 1, :4] != 0).all()
    # target action: capture what enters the target zsa network
    seen = []
    orig = agent.encoder_target.zsa
    agent.encoder_target.zsa = lambda zs, action: seen.append(action) or orig(zs, action)
    b = buf.gather(buf.sample_starts(32)[0], 5)
    agent.value_loss(b)
    agent.encoder_target.zsa = orig
    mask = agent.masks[b.task]
    assert (seen[0] * (1 - mask) == 0).all() and (seen[0] * mask != 0).any()
    # policy loss: padded output units get no gradient (neither from Q nor from the pre-activation penalty)
    zs = agent.encoder.zs(b.obs[:, 0], b.task, agent.emb).detach()
    q, pre_penalty = agent.policy_loss(zs, b.task)
    loss = -q.mean() + pre_penalty
    last = agent.policy.net.linears[-1]
    gw, gb = torch.autograd.grad(loss, [last.weight, last.bias])
    assert (gw[4:] == 0).all() and (gb[4:] == 0).all() and (gw[:4] != 0).any()
    # replay actions are stored masked by the training loop; the buffer fixture does the same
    assert (b.action * (1 - mask.unsqueeze(1)) == 0).all()


def test_ema_target_update():
    agent, buf = two_task_agent("--target-update", "ema", "--tau", "0.1")
    agent.updates = 1  # not a period start
    before_t = [p.clone() for p in agent.target_params]
    agent.update(buf)
    for t, old, p in zip(agent.target_params, before_t, agent.online_params, strict=True):
        assert torch.allclose(t, old + 0.1 * (p.detach() - old), atol=1e-6)


def test_hard_target_update_with_encoder_burst():
    agent, buf = two_task_agent("--preset", "original", "--target-update-freq", "3")
    for p in agent.online_params:  # make online and target differ
        p.data.add_(0.01)
    online0 = [p.detach().clone() for p in agent.online_params]
    enc0 = [p.detach().clone() for p in agent.encoder.parameters()]
    agent.update(buf)  # period start: copy, then 3 encoder updates, then one RL update
    for t, p in zip(agent.target_params, online0, strict=True):
        assert torch.equal(t, p)
    assert any(not torch.equal(a, b) for a, b in zip(agent.encoder.parameters(), enc0, strict=True))
    targets1 = [p.clone() for p in agent.target_params]
    agent.update(buf)
    agent.update(buf)  # within the period: targets untouched
    assert all(torch.equal(a, b) for a, b in zip(agent.target_params, targets1, strict=True))
    agent.update(buf)  # next period start: targets = online again
    enc_online = list(agent.encoder.parameters())
    assert not all(
        torch.equal(a, b) for a, b in zip(agent.encoder_target.parameters(), enc_online, strict=True)
    )
    assert agent.updates == 4


@pytest.mark.parametrize("preset", ["mmbench", "original"])
def test_one_update_reduces_each_loss_on_a_fixed_batch(preset):
    agent, buf = two_task_agent("--preset", preset)
    torch.manual_seed(1)
    b = buf.gather(buf.sample_starts(32)[0], 5)

    def losses():
        torch.manual_seed(2)  # the same target-policy noise every time
        enc, _, _ = agent.encoder_loss(b, buf.terminates)
        val, zs, _ = agent.value_loss(b)
        q, pre_penalty = agent.policy_loss(zs, b.task)
        return enc.item(), val.item(), (-(q / agent.policy_scale).mean() + 1e-5 * pre_penalty).item()

    enc0, val0, pol0 = losses()
    agent.encoder_step(b, buf.terminates)  # a step of the hard-target burst
    assert losses()[0] < enc0
    _, val1, pol1 = losses()
    torch.manual_seed(2)
    agent.update_batch(b, buf.terminates)  # the value and policy steps (mmbench: after an encoder step)
    _, val2, pol2 = losses()
    assert val2 < val1 and pol2 < pol1


@pytest.mark.parametrize("flags", [("--prioritized",), ("--sampling", "episodes", "--no-prioritized")])
def test_checkpoint_resume_reproduces_actions_and_losses(flags):
    agent, buf = two_task_agent("--preset", "original", "--target-update-freq", "2", *flags)
    for _ in range(3):
        agent.update(buf)
    obs, task = torch.randn(4, 128), torch.tensor([0, 1, 0, 1])
    state = snapshot(dict(agent=agent.state_dict(), buffer=buf.state_dict(), rng=torch.get_rng_state()))

    def continue_run(a, b):
        rng, out = np.random.default_rng(5), []
        for _ in range(3):
            out.append(a.act(obs, task, explore=True))
            for t in range(40):  # new steps wrap the rings (capacity 400): the restored bookkeeping is used
                trunc = np.array([t == 39, t % 20 == 19])
                b.add(rng.standard_normal((2, 20)), rng.uniform(-1, 1, (2, 4)), rng.random(2), np.zeros(2, bool),
                      trunc, rng.standard_normal((2, 20)))  # fmt: skip
            a.update(b)
            out += [a.metrics[k].clone() for k in ("encoder_loss", "value_loss", "policy_loss")]
        return out

    first = continue_run(agent, buf)
    agent2, buf2 = two_task_agent("--preset", "original", "--target-update-freq", "2", *flags)
    agent2.load_state_dict(state["agent"])
    buf2.load_state_dict(state["buffer"])
    torch.set_rng_state(state["rng"])
    second = continue_run(agent2, buf2)
    for x, y in zip(first, second, strict=True):
        assert torch.equal(x, y)
    assert (buf2.count == buf2.capacity).all()


def test_q_ensemble_is_one_batched_computation():
    agent, _ = two_task_agent()
    x = torch.randn(7, agent.dims["zs_dim"])
    out = agent.value(x)
    assert out.shape == (agent.value.num_q, 7, 101)
    # member k equals a plain MLP with member k's weights
    k, v, h = 1, agent.value, x
    for i, (w, bias) in enumerate(zip(v.weights, v.biases, strict=True)):
        h = h @ w[k] + bias[k]
        if i < len(v.weights) - 1:
            h = v.act(torch.nn.functional.layer_norm(h, h.shape[-1:]) * v.ln_w[i][k] + v.ln_b[i][k])
    assert torch.allclose(out[k], h, atol=1e-5)


def mrq_reference_param_counts(obs_dim: int, action_dim: int) -> dict:
    """facebookresearch/MRQ models.py at its defaults (hidden 512, zs 512, za 256, 65 reward bins), counted from
    its layer list: BaseMLP(i, o) = Linear(i, 512), Linear(512, 512), Linear(512, o). Running its constructors for
    obs 5 / action 1 gives 1,744,450 / 1,576,962 / 525,825."""

    def linear(i, o):
        return i * o + o

    def base_mlp(i, o):
        return linear(i, 512) + linear(512, 512) + linear(512, o)

    encoder = (
        base_mlp(obs_dim, 512)
        + linear(action_dim, 256)
        + base_mlp(512 + 256, 512)
        + linear(512, 1 + 512 + 65)
    )
    return dict(
        encoder=encoder, value=2 * (base_mlp(512, 512) + linear(512, 1)), policy=base_mlp(512, action_dim)
    )


def test_single_task_original_preset_has_mrq_own_networks():
    args = make_args("--preset", "original", "--model-size", "base", num_tasks=1)
    assert args.native_shapes
    mask = np.zeros((1, 16), np.float32)
    mask[0, :1] = 1  # cartpole-balance: obs 5, action 1
    agent = mrq.MRQAgent(args, np.zeros((1, 0), np.float32), mask, np.full(1, 0.99, np.float32), 5, CPU)
    assert agent.io == dict(obs=5, action=1, task=0)
    assert agent.param_counts() == mrq_reference_param_counts(5, 1)
    a = agent.act(torch.randn(3, 128), torch.zeros(3, dtype=torch.long), explore=True)
    assert a.shape == (3, 1) and (a.abs() <= 1).all()
    # a multitask run under the same preset keeps the padded, task-conditioned networks
    multi = make_args("--preset", "original", "--model-size", "base", num_tasks=2)
    assert not multi.native_shapes
    with pytest.raises(ValueError, match="one task"):
        make_args("--native-shapes", "True", num_tasks=2)


def test_embedding_choices_are_the_envs_encoders():
    assert typing.get_args(typing.get_type_hints(mrq.Args)["embedding"]) == envs.EMBEDDING_ENCODERS
    assert mrq.Args().embedding == "mmbench"


# ---------------------------------------------------------------------------------------------------------------
# representation metrics
# ---------------------------------------------------------------------------------------------------------------


def orthonormal(n: int, k: int, seed: int) -> torch.Tensor:
    return torch.linalg.qr(
        torch.randn(n, k, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    )[0]


def test_srank_known_rank_and_spectrum():
    g = torch.Generator().manual_seed(0)
    assert mrq.srank(torch.randn(200, 5, generator=g) @ torch.randn(5, 64, generator=g)) == 5
    x = (
        orthonormal(100, 4, 1)
        @ torch.diag(torch.tensor([8.0, 1.0, 0.5, 0.5], dtype=torch.float64))
        @ orthonormal(32, 4, 2).T
    )
    # cumulative shares of the sum 10: 0.8, 0.9, 0.95, 1.0
    assert mrq.srank(x) == 4  # delta 0.01: 0.99 is reached only by all four
    assert mrq.srank(x, delta=0.15) == 2 and mrq.srank(x, delta=0.25) == 1


def test_pca_dim_known_variances():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(20_000, 4, generator=g) * torch.tensor([10.0, 3.0, 1.0, 0.1]) + 5.0
    # variances 100, 9, 1, 0.01 of 110.01: cumulative 0.909, 0.991, 0.9999, 1
    assert mrq.pca_dim(x) == 2 and mrq.pca_dim(x, share=0.9) == 1 and mrq.pca_dim(x, share=0.995) == 3


def plant_dead(weight: torch.Tensor, bias: torch.Tensor, units):
    """Zero scale and a large negative shift just before the activation: the units' output is ~0."""
    with torch.no_grad():
        weight[..., units], bias[..., units] = 0.0, -50.0


# ELU is left out: a unit pushed far negative outputs -1 (saturated), which |h| does not count as dormant
@pytest.mark.parametrize("act", ["mish", "relu"])
def test_dormant_fraction_of_planted_dead_units(act):
    torch.manual_seed(0)
    mlp = mrq.MLP(8, [32, 32], 4, act, True, "trunc_normal")
    x = torch.randn(512, 8)
    fresh = mrq.dormant_fractions(mlp, lambda: mlp(x))
    assert fresh[0.0] == 0 and fresh[0.025] < 0.02
    plant_dead(mlp.norms[0].weight, mlp.norms[0].bias, [0, 5, 7])
    plant_dead(mlp.norms[1].weight, mlp.norms[1].bias, [3, 31])
    got = mrq.dormant_fractions([mlp.act], lambda: mlp(x))
    if act == "mish":
        assert got[0.025] == pytest.approx(5 / 64) and got[0.0] == 0  # mish(-50) ~ -1e-20, not exactly 0
    else:  # exactly zero output; this seed's ReLU net also has one live unit with a score below 0.025
        assert got[0.0] == pytest.approx(5 / 64) and got[0.025] >= 5 / 64


def test_dormant_fraction_of_ensemble_counts_member_units():
    torch.manual_seed(0)
    q = mrq.QEnsemble(3, 16, 32, 2, 1, "mish", True, "trunc_normal")
    x = torch.randn(256, 16)
    assert mrq.dormant_fractions([q.act], lambda: q(x))[0.025] < 0.02
    plant_dead(q.ln_w[0][1, 0], q.ln_b[0][1, 0], [2, 4])  # member 1 only
    assert mrq.dormant_fractions([q.act], lambda: q(x))[0.025] == pytest.approx(2 / (3 * 2 * 32))


def test_probe_draw_and_metrics():
    agent, buf = two_task_agent()
    probe = mrq.draw_probe(buf, 50, seed=0)
    assert probe["obs"].shape == (100, 20) and probe["task"].tolist() == [0] * 50 + [1] * 50
    again = mrq.draw_probe(buf, 50, seed=0)
    assert torch.equal(probe["obs"], again["obs"])
    assert mrq.draw_probe(buf, 10_000, seed=0)["obs"].shape[0] == int(buf.count.sum())  # takes what it has
    rng = torch.get_rng_state()
    metrics, zs = mrq.probe_metrics(agent, probe)
    assert torch.equal(rng, torch.get_rng_state())
    assert set(metrics) == set(mrq.REPR_METRICS) and zs.shape == (100, agent.dims["zs_dim"])
    assert 1 <= metrics["srank_zs"] <= 100 and all(0 <= metrics[k] <= 1 for k in metrics if "dormant" in k)
    empty = mrq.ReplayBuffer(2, 50, 5, np.array([0, 1]), 20, 4, False, "episodes", CPU)
    assert mrq.draw_probe(empty, 50, seed=0) is None


def test_task_linear_equals_linear_on_concatenation():
    mlp = mrq.MLP(10, [16], 8, "mish", True, "trunc_normal", task_dim=6)
    x, emb, task = torch.randn(5, 10), torch.randn(3, 6), torch.tensor([0, 2, 1, 1, 0])
    first = mlp.linears[0]
    ref = first(torch.cat([x, emb[task]], -1))
    got = (
        torch.nn.functional.linear(x, first.weight[:, :10])
        + torch.nn.functional.linear(emb, first.weight[:, 10:], first.bias)[task]
    )
    assert torch.allclose(ref, got, atol=1e-6)


# ---------------------------------------------------------------------------------------------------------------
# subprocess runs
# ---------------------------------------------------------------------------------------------------------------


def run_script(*flags: str, timeout: int = 600, env: dict | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL="egl", OMP_NUM_THREADS="1", **(env or {}))
    return subprocess.run([sys.executable, str(ROOT / "mrq_multitask.py"), *flags], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


def read_csv(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


SMOKE_TASKS = ["cartpole-balance", "walker-walk", "mw-reach"]
TINY = ["--model-size", "small", "--batch-size", "32", "--eval-episodes", "1", "--log-every", "600"]


def test_smoke_multitask_run_and_resume(tmp_path, capsys):
    run = tmp_path / "run"
    flags = ["--tasks", *SMOKE_TASKS, *TINY, "--learning-starts", "1200", "--utd", "0.05", "--run-dir", str(run),
             "--seed", "3"]  # fmt: skip
    p = run_script(
        *flags, "--total-timesteps", "2400", "--eval-every", "1200", "--probe-size", "64", "--save-features"
    )
    assert p.returncode == 0, p.stderr[-3000:]
    last = p.stdout.strip().splitlines()[-1]
    assert last.startswith("final: step=2400 avg_score=")
    assert "task embedding: mmbench (512-d)" in p.stdout and "replay buffer: 3 envs x" in p.stdout
    rows = read_csv(run / "eval.csv")
    assert [r["step"] for r in rows] == ["0"] * 3 + ["1200"] * 3 + ["2400"] * 3
    assert [r["task"] for r in rows[:3]] == SMOKE_TASKS
    assert rows[0]["success"] == "" and rows[2]["success"] in ("0.0", "1.0")
    assert abs(np.mean([float(r["score"]) for r in rows[-3:]]) - float(last.split("avg_score=")[1])) < 1e-3
    train = read_csv(run / "train.csv")
    assert all(r["updates"] != "" for r in train) and list(train[0]) == mrq.Logs.FIELDS["train"]
    assert float(train[-1]["updates"]) > 0 and np.isfinite(float(train[-1]["value_loss"]))
    # representation metrics: repr.csv, a row per evaluation once the probe exists (not at step 0, before seeding)
    repr_rows = read_csv(run / "repr.csv")
    assert [r["step"] for r in repr_rows] == ["1200", "2400"] and list(repr_rows[0]) == mrq.Logs.FIELDS[
        "repr"
    ]
    for r in repr_rows:
        vals = {k: float(r[k]) for k in mrq.REPR_METRICS}
        assert all(np.isfinite(v) for v in vals.values()) and vals["srank_zs"] >= 1 and vals["pca95_zs"] >= 1
        assert all(0 <= v <= 1 for k, v in vals.items() if k.startswith("dormant"))
    feats = np.load(run / "features.npz")
    assert feats["zs"].dtype == np.float32 and feats["zs"].shape == (3 * 64, 384)
    assert feats["task_ids"].dtype == np.int64 and np.bincount(feats["task_ids"]).tolist() == [64] * 3
    assert feats["task_names"].tolist() == SMOKE_TASKS
    assert (run / "checkpoints" / "latest.pt").exists() and (run / "checkpoints" / "step_2400.pt").exists()
    config = json.loads((run / "config.json").read_text())
    assert config["args"]["preset"] == "mmbench" and config["args"]["target_update"] == "ema"
    assert config["args"]["num_q"] == 3 and config["tasks"] == SMOKE_TASKS
    assert config["args"]["embedding"] == "mmbench" and not config["args"]["native_shapes"]
    assert config["network_io"] == {"obs": 128, "action": 16, "task": 512}
    assert config["args"]["sampling"] == "episodes" and config["args"]["device"] == "cpu"  # auto, resolved
    record = 4 * (39 + 6 + 1) + 3  # the widest obs and action, the reward, 3 flags
    assert config["replay_bytes"] == 3 * config["records_per_env"] * record
    # the replay buffer is in latest.pt only; step_N.pt has everything else
    latest, step = (
        torch.load(run / "checkpoints" / f, weights_only=False) for f in ("latest.pt", "step_2400.pt")
    )
    assert "buffer" not in step and step.keys() == latest.keys() - {"buffer"}
    buffer_bytes = sum(v.nbytes for v in latest["buffer"].values() if isinstance(v, torch.Tensor))
    sizes = {f: os.path.getsize(run / "checkpoints" / f) for f in ("latest.pt", "step_2400.pt")}
    assert sizes["latest.pt"] - sizes["step_2400.pt"] >= buffer_bytes > 0, sizes
    with pytest.raises(SystemExit) as e:  # a step_N.pt cannot resume (no buffer): one line naming latest.pt
        mrq.main(["--checkpoint", str(run / "checkpoints" / "step_2400.pt"), *TINY])
    lines = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(lines) == 1 and "latest.pt" in lines[0], lines
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(run))
    # resume: continues the counter, appends to the same CSVs in the checkpoint's run dir
    p = run_script("--checkpoint", str(run / "checkpoints" / "latest.pt"), *flags[len(SMOKE_TASKS) + 1 :],
                   "--total-timesteps", "3000", "--eval-every", "0")  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.strip().splitlines()[-1].startswith("final: step=3000")
    assert [r["step"] for r in read_csv(run / "eval.csv")][-4:] == ["2400"] + ["3000"] * 3
    ckpt = torch.load(run / "checkpoints" / "latest.pt", weights_only=False)
    assert ckpt["counters"]["global_step"] == 3000 and 88 <= ckpt["agent"]["updates"] <= 91  # 0.05 x 1800
    first_probe = torch.load(run / "checkpoints" / "step_2400.pt", weights_only=False)["probe"]
    assert torch.equal(ckpt["probe"]["obs"], first_probe["obs"])  # the resumed run kept its probe set
    assert [r["step"] for r in read_csv(run / "repr.csv")] == ["1200", "2400", "3000"]
    # eval-only from a step checkpoint, finetune on another task from latest.pt (either file works for both)
    p = run_script("--checkpoint", str(run / "checkpoints" / "step_2400.pt"), "--eval-only", *TINY,
                   "--run-dir", str(tmp_path / "ev"))  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    assert len(read_csv(tmp_path / "ev" / "eval.csv")) == 3
    p = run_script("--checkpoint", str(run / "checkpoints" / "latest.pt"), "--finetune", "--tasks", "pendulum-swingup",
                   *TINY, "--total-timesteps", "600", "--learning-starts", "300", "--utd", "0.05", "--eval-every", "0",
                   "--run-dir", str(tmp_path / "ft"))  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    assert [r["task"] for r in read_csv(tmp_path / "ft" / "eval.csv")] == ["pendulum-swingup"]


def test_original_preset_values_in_config(tmp_path):
    p = run_script("--tasks", "cartpole-balance", "--preset", "original", *TINY, "--batch-size", "16",
                   "--total-timesteps", "400", "--learning-starts", "300", "--target-update-freq", "10",
                   "--eval-every", "0", "--run-dir", str(tmp_path))  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    assert "task embedding: none (0-d)" in p.stdout
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["network_io"] == {"obs": 5, "action": 1, "task": 0}
    a = config["args"]
    expected = dict(mrq.PRESETS["original"], batch_size=16, learning_starts=300, target_update_freq=10,
                    total_timesteps=400)  # fmt: skip
    for k, v in expected.items():
        assert a[k] == v, k
    assert a["num_q"] == 2 and a["arch"] == "mrq" and a["prioritized"] is True and a["native_shapes"] is True


@pytest.mark.parametrize(
    "flags,needle",
    [
        (["--tasks", "walker-wlak"], "walker-wlak"),
        (["--model-size", "huge"], "small, base, large, xlarge"),
        (["--preset", "fast"], "mmbench, original"),
        (["--suite", "nosuchsuite"], "nosuchsuite"),
        (["--tasks", "cartpole-balance", "--total-timesteps", "-5"], "total-timesteps"),
        (["--eval-only"], "--checkpoint"),
        (["--embedding", "bert"], "mmbench, minilm, clip, onehot"),
        (["--sampling", "slices"], "episodes, windows"),
        (
            ["--tasks", "cartpole-balance", "--prioritized"],
            "--sampling windows",
        ),  # LAP goes with windows only
        (["--tasks", "walker-walk", "--buffer-size", "400"], "less than one episode"),
        (["--obs", "pixels"], "state, rgb"),
        (["--tasks", "cartpole-balance", "--obs", "rgb", "--native-shapes", "True"], "--native-shapes False"),
        (["--tasks", "cartpole-balance", "--frame-stack", "0"], "--frame-stack"),
        (
            ["--tasks", "cartpole-balance", "--cudagraphs", "--device", "cpu"],
            "on CPU or under torchrun use --compile",
        ),
        (["--tasks", "cartpole-balance", "--seed", "abc"], "--seed takes an integer, got 'abc'"),
    ],
)
def test_bad_inputs_exit_2_with_one_line(flags, needle, capsys):
    with pytest.raises(SystemExit) as e:
        mrq.main(flags)
    assert e.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines


# where tyro's error box held the whole help text
NARROW_PLAIN_TERMINAL = dict(PYTHON_TYRO_UTF8_BOXES="False", COLUMNS="40")


@pytest.mark.parametrize(
    "flags,line",
    [
        (["--utdd", "2"], "error: unknown flag --utdd; did you mean --utd? (see --help)"),
        (["--sampling=slices"], "error: invalid --sampling 'slices'; valid: episodes, windows"),
        (["--lr", "fast"], "error: --lr takes a number, got 'fast'"),
        (["--native-shapes", "yes"], "error: invalid --native-shapes 'yes'; valid: True, False"),
    ],
)
def test_command_line_errors_are_one_line_on_a_narrow_plain_terminal(flags, line, monkeypatch, capsys):
    for k, v in NARROW_PLAIN_TERMINAL.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(SystemExit) as e:
        mrq.main(["--tasks", "cartpole-balance", *flags])
    assert e.value.code == 2 and capsys.readouterr().err.strip().splitlines() == [line]


def test_unknown_flag_in_a_real_process_is_one_line_on_a_narrow_plain_terminal():
    p = run_script("--tasks", "cartpole-balance", "--eval-evry", "5", env=NARROW_PLAIN_TERMINAL)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and lines == [
        "error: unknown flag --eval-evry; did you mean --eval-every? (see --help)"
    ]


def test_device_cuda_without_cuda_is_one_line(monkeypatch, capsys):
    monkeypatch.setattr(mrq.torch.cuda, "is_available", lambda: False)  # also on a machine that has CUDA
    with pytest.raises(SystemExit) as e:
        mrq.main(["--tasks", "cartpole-balance", "--device", "cuda"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert (
        e.value.code == 2 and len(lines) == 1 and "--device cuda" in lines[0] and "auto, cpu" in lines[0]
    ), lines


@pytest.mark.skipif(importlib.util.find_spec("transformers") is None, reason="transformers not installed")
def test_clip_embedding_without_weights_is_one_line(tmp_path):
    """As a new user without the CLIP weights: an empty Hugging Face cache, no network (offline)."""
    env = dict(HF_HOME=str(tmp_path / "hf"), HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    p = run_script(
        "--tasks", "cartpole-balance", "--embedding", "clip", "--run-dir", str(tmp_path / "run"), env=env
    )
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "CLIP" in lines[0] and "minilm" in lines[0], p.stderr[
        -2000:
    ]
    assert not (tmp_path / "run").exists()  # it failed before the run started


def test_bad_input_in_a_real_process_has_no_traceback():
    p = run_script("--tasks", "cartpole-balance", "nosuchtask")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "nosuchtask" in p.stderr


def test_mismatched_checkpoint_exits_2(tmp_path, capsys):
    ckpt = tmp_path / "fake.pt"
    args = vars(make_args("--tasks", "cartpole-balance", num_tasks=1))
    agent = dict(io=dict(obs=128, action=16, task=512))
    ok = dict(format=mrq.CHECKPOINT_FORMAT, args=args, tasks=["cartpole-balance"], world_size=1, agent=agent)
    ok |= dict(buffer={"capacity": 600})
    cases = [
        (dict(ok, args=args | {"model_size": "large"}), "--model-size large"),
        (dict(ok, tasks=["walker-walk"]), "walker-walk"),
        (
            dict(ok, args=args | {"embedding": "minilm"}),
            "--embedding minilm",
        ),  # made before mmbench was the default
        (dict(ok, args=args | {"envs_per_task": 2}), "--envs-per-task 2"),
        (dict(ok, agent=dict(io=dict(agent["io"], task=384))), "'task': 384"),  # an encoder of another width
        (dict(ok, format=2), "no checkpoint of this version"),  # written by an older mrq_multitask.py
        ({k: v for k, v in ok.items() if k != "buffer"}, "latest.pt"),  # a step_N.pt cannot resume
        (dict(ok, world_size=2), "torchrun --nproc-per-node 2"),
    ]
    for saved, needle in cases:
        torch.save(saved, ckpt)
        with pytest.raises(SystemExit) as e:
            mrq.main(["--tasks", "cartpole-balance", "--model-size", "small", "--checkpoint", str(ckpt)])
        lines = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(lines) == 1 and needle in lines[0], (needle, lines)


@pytest.mark.slow
def test_learning_cartpole_balance_original(tmp_path):
    env = dict(os.environ, MUJOCO_GL="egl", OMP_NUM_THREADS="2")
    p = subprocess.run([sys.executable, str(ROOT / "mrq_multitask.py"), "--tasks", "cartpole-balance", "--preset",
                        "original", "--total-timesteps", "20000", "--eval-every", "5000", "--eval-episodes", "5",
                        "--run-dir", str(tmp_path)], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=4 * 3600)  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    scores = [float(r["score"]) for r in read_csv(tmp_path / "eval.csv")]
    assert max(scores) >= 0.8, scores  # reached within the budget (evaluations every 5k steps)


@pytest.mark.slow  # 20,000 batch-256 updates on one thread: 2.2 h beside other runs here (5 env steps/s alone)
def test_learning_cartpole_balance_mmbench(tmp_path):
    """The paper's agent (--preset mmbench: NormedLinear + Mish, SimNorm, two-hot Q ensemble, EMA targets,
    running policy scale, episode-uniform replay, MMBench's task vector) at MR.Q's update budget: UTD 1, batch
    256, 10k seeding steps, small networks. Published range (facebookresearch/MRQ results/dmc_results.txt, MR.Q's
    own preset, 10 seeds): cartpole-balance scores 0.64-1.00 (median 0.81) at 15k steps, 0.77-1.00 (median 0.99)
    at 20k. Measured here (seed 1, these flags, 2.2 h on a machine shared with other runs): 0.24-0.25 untrained
    (0-7.5k), 0.36 / 0.58 / 0.78 at 12.5k / 15k / 17.5k, then 0.67, 0.57, 0.56, 0.74, 0.75 from 20k to 30k: it
    learns, but below MR.Q's published range at 20k and not to its ~0.99; the threshold (0.6) leaves 0.15 of margin
    under the measured best, well above the untrained 0.25. One seed so far: the margin is not yet from a spread."""
    env = dict(os.environ, MUJOCO_GL="egl", OMP_NUM_THREADS="1")
    flags = ["--tasks", "cartpole-balance", "--model-size", "small", "--utd", "1", "--batch-size", "256",
             "--learning-starts", "10000", "--total-timesteps", "30000", "--eval-every", "2500",
             "--eval-episodes", "5", "--torch-threads", "1", "--seed", "1", "--device", "cpu"]  # fmt: skip
    p = subprocess.run([sys.executable, str(ROOT / "mrq_multitask.py"), *flags, "--run-dir", str(tmp_path)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=4 * 3600)  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    scores = {int(r["step"]): float(r["score"]) for r in read_csv(tmp_path / "eval.csv")}
    assert scores[0] < 0.4, scores  # the untrained policy does not balance
    assert max(s for step, s in scores.items() if step >= 20_000) >= 0.6, scores


def test_burst_target_latent_cache_matches_direct_encoding():
    agent, buf = two_task_agent("--preset", "original")
    cache = agent.burst_latents(buf)
    assert cache is not None
    b = buf.gather(buf.sample_starts(16)[0], 5, cache)
    direct = agent.encoder_target.zs(b.obs[:, 1:6], b.task.unsqueeze(1).expand(-1, 5), agent.emb)
    assert torch.allclose(b.target_zs, direct, atol=1e-5)


def test_q_ensemble_members_subset():
    agent, _ = two_task_agent()
    x = torch.randn(7, agent.dims["zs_dim"])
    pair = torch.tensor([2, 0])
    assert torch.allclose(agent.value(x, pair), agent.value(x)[pair], atol=1e-6)


# ---------------------------------------------------------------------------------------------------------------
# several processes (torchrun)
# ---------------------------------------------------------------------------------------------------------------

DDP_TASKS = ["cartpole-balance", "pendulum-swingup"]


def run_torchrun(*flags: str, nproc: int = 2, timeout: int = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL="egl", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}",
           str(ROOT / "mrq_multitask.py"), "--device", "cpu", *flags]  # fmt: skip
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def assert_same_state(a, b):
    """Two agent state dicts equal bit for bit (tensors, nested dicts and lists, numbers)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same_state(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same_state(x, y)
    else:
        assert a == b


def test_torchrun_two_processes_run_resume_and_single_process_reads(tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    flags = [*TINY, "--log-every", "200", "--learning-starts", "200", "--utd", "0.1", "--run-dir", str(run),
             "--seed", "3", "--probe-size", "32"]  # fmt: skip
    p = run_torchrun("--tasks", *DDP_TASKS, *flags, "--total-timesteps", "400", "--eval-every", "400",
                     "--save-features")  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    out = p.stdout.strip().splitlines()
    assert out[-1].startswith("final: step=400")
    assert sum(line.startswith("final:") for line in out) == 1  # rank 0 alone prints
    assert any(line.startswith("replay per rank: 1 envs x") for line in out)
    rows = read_csv(run / "eval.csv")
    assert [(r["step"], r["task"]) for r in rows] == [(s, t) for s in ("0", "400") for t in DDP_TASKS]
    assert abs(np.mean([float(r["score"]) for r in rows[-2:]]) - float(out[-1].split("avg_score=")[1])) < 1e-3
    assert json.loads((run / "config.json").read_text())["world_size"] == 2
    assert sorted(f for f in os.listdir(run) if not f.startswith("events.out")) == [
        "checkpoints", "config.json", "eval.csv", "features.npz", "repr.csv", "train.csv"]  # fmt: skip
    assert len([f for f in os.listdir(run) if f.startswith("events.out")]) == 1
    train = read_csv(run / "train.csv")
    assert [r["step"] for r in read_csv(run / "repr.csv")] == ["400"]  # the probe covers both ranks' tasks
    assert float(train[-1]["updates"]) == 20  # 0.1 x (400 - 200), all ranks
    feats = np.load(run / "features.npz")
    assert np.bincount(feats["task_ids"]).tolist() == [32, 32] and feats["task_names"].tolist() == DDP_TASKS
    latest, rank1, step = (
        torch.load(run / "checkpoints" / f, weights_only=False)
        for f in ("latest.pt", "latest.rank1.pt", "step_400.pt")
    )
    assert latest["world_size"] == rank1["world_size"] == step["world_size"] == 2 and "buffer" not in step
    assert latest["buffer"]["obs"].shape[0] == rank1["buffer"]["obs"].shape[0] == 1  # one env per rank
    assert not torch.equal(latest["buffer"]["obs"], rank1["buffer"]["obs"])  # each rank's own replay
    # every rank took the same updates: the networks, optimisers and scales are the same bit for bit (the metrics
    # are each rank's own losses on its share of the batch; train.csv has their mean)
    assert latest["agent"]["metrics"]["value_loss"] != rank1["agent"]["metrics"]["value_loss"]
    assert_same_state({**latest["agent"], "metrics": None}, {**rank1["agent"], "metrics": None})
    assert_same_state(latest["agent"], step["agent"])
    # resume under 2 processes: continues the counters and appends to the same files
    p = run_torchrun("--checkpoint", str(run / "checkpoints" / "latest.pt"), *flags, "--total-timesteps", "600",
                     "--eval-every", "0")  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.strip().splitlines()[-1].startswith("final: step=600")
    assert [(r["step"], r["task"]) for r in read_csv(run / "eval.csv")][-2:] == [
        ("600", t) for t in DDP_TASKS
    ]
    assert torch.load(run / "checkpoints" / "latest.pt", weights_only=False)["agent"]["updates"] == 40
    # a single process cannot resume it: one line naming the world size and the torchrun to use
    with pytest.raises(SystemExit) as e:
        mrq.main(["--checkpoint", str(run / "checkpoints" / "latest.pt"), *TINY])
    lines = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(lines) == 1 and "torchrun --nproc-per-node 2" in lines[0], lines
    # rank 1 of a resume reads its own file, of latest.pt's step: refused in one line, before the process group
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    rank1_file, moved = run / "checkpoints" / "latest.rank1.pt", tmp_path / "latest.rank1.pt"
    os.rename(rank1_file, moved)
    for needle in ("latest.rank1.pt' does not exist", "latest.rank1.pt' is of step 400"):
        with pytest.raises(SystemExit) as e:
            mrq.main(["--checkpoint", str(run / "checkpoints" / "latest.pt"), *TINY])
        lines = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(lines) == 1 and needle in lines[0], lines
        # then a rank file of another step than latest.pt's 600
        rank1 = torch.load(moved, weights_only=False)
        torch.save(dict(rank1, counters=dict(rank1["counters"], global_step=400)), rank1_file)
    monkeypatch.delenv("RANK")
    monkeypatch.delenv("LOCAL_RANK")
    monkeypatch.delenv("WORLD_SIZE")
    # but it evaluates the distributed step_N.pt
    p = run_script("--checkpoint", str(run / "checkpoints" / "step_400.pt"), "--eval-only", *TINY,
                   "--run-dir", str(tmp_path / "ev"))  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    assert [r["task"] for r in read_csv(tmp_path / "ev" / "eval.csv")] == DDP_TASKS


def test_batch_size_must_divide_among_the_processes():
    args = make_args("--tasks", *DDP_TASKS, "--batch-size", "33")
    with pytest.raises(ValueError, match="--batch-size 33 does not divide among 2 processes"):
        mrq.validate(args, mrq.Dist(world_size=2))


def equivalence_setup(flags: tuple[str, ...], rank: int | None):
    """The same agent on every process, and the replay of two envs (task 0 small rewards and no termination,
    task 1 five times larger rewards and terminations): rank r holds env r, the single process (rank None) both.
    The fixed global batch is 16 windows of env 0 then 16 of env 1; rank r's share is env r's 16 (the starts are
    returned)."""
    torch.manual_seed(0)
    args = make_args("--target-policy-noise", "0", *flags)  # no per-sample noise: the same targets everywhere
    masks = np.zeros((2, 16), np.float32)
    masks[0, :1], masks[1, :4] = 1, 1
    emb = np.random.default_rng(0).standard_normal((2, 24)).astype(np.float32)
    dist = mrq.Dist() if rank is None else mrq.Dist(rank, 2, rank, torch.distributed.group.WORLD)
    agent = mrq.MRQAgent(args, emb, masks, np.array([0.99, 0.95], np.float32), 20, CPU, dist)
    agent.member_gen = torch.Generator().manual_seed(args.seed)  # as every rank's (a single process: None)
    # Adam's first step is lr * g / (|g| + eps), about lr * sign(g): at the default eps the float noise of a
    # near-zero gradient (another summation order) flips whole steps; a larger eps keeps the step continuous
    for opt in (agent.encoder_opt, agent.value_opt, agent.policy_opt):
        for group in opt.param_groups:
            group["eps"] = 1e-2
    with (
        torch.no_grad()
    ):  # Q values spread over several units: the running scale's P95 - P5 exceeds its floor 1
        agent.value.weights[-1].mul_(30.0)
    envs_here = [0, 1] if rank is None else [rank]
    horizon = max(args.enc_horizon, args.q_horizon)
    buf = mrq.ReplayBuffer(len(envs_here), 400, horizon, np.array(envs_here), 20, 4, args.prioritized,
                           args.sampling, CPU)  # fmt: skip
    rng = np.random.default_rng(1)
    for t in range(300):
        obs = np.zeros((2, 128), np.float32)
        obs[:, :20] = rng.standard_normal((2, 20))
        act = rng.uniform(-1, 1, (2, 16)).astype(np.float32) * masks
        reward = rng.random(2) * np.array([1.0, 5.0])
        term = np.array([False, t % 70 == 69])
        trunc = np.array([t % 100 == 99, False])
        buf.add(obs[envs_here], act[envs_here], reward[envs_here], term[envs_here], trunc[envs_here],
                obs[envs_here])  # fmt: skip
    starts = []
    for local, env in enumerate(envs_here):  # env e's windows: the same draws wherever env e is
        valid = torch.nonzero(buf.valid.view(len(envs_here), 400)[local]).squeeze(1)
        pick = valid[torch.randperm(len(valid), generator=torch.Generator().manual_seed(2 + env))[:16]]
        starts.append(pick + local * 400)
    return agent, buf, torch.cat(starts)


def equivalence_update(flags: tuple[str, ...], rank: int | None) -> dict:
    """ONE agent.update on the fixed batch (the buffer's sampling returns it): under original the period start's
    reward-scale refresh (every buffer's mean |r|), the hard copy and a burst of one encoder step, then the RL update
    (all read the termination flag of every buffer), LAP's priorities and running max; under mmbench the EMA
    update (the running scale from the Q of every rank). Returns the parameters, scales and max priority."""
    agent, buf, starts = equivalence_setup(flags, rank)
    buf.sample_starts = lambda batch_size, n=1: starts.expand(n, -1)
    agent.update(buf)
    return dict(tensors=[t.detach().clone() for t in state_tensors(agent)], max_priority=buf.max_priority)


EQUIVALENCE_CASES = {
    "mmbench": (),  # running scale from the global batch's Q percentiles, EMA targets, 3 members
    # reward scale, LAP (priority = TD error), twin Q with Huber loss
    "original": tuple(
        "--preset original --batch-size 32 --target-update-freq 1 --min-priority 0 --alpha 1".split()
    ),
}


def _equivalence_worker(rank: int, folder: str):
    torch.set_num_threads(1)
    torch.distributed.init_process_group(
        "gloo", init_method=f"file://{folder}/store", rank=rank, world_size=2
    )
    try:
        for name, flags in EQUIVALENCE_CASES.items():
            torch.save(equivalence_update(flags, rank), f"{folder}/{name}_{rank}.pt")
    finally:
        torch.distributed.destroy_process_group()


def test_distributed_update_equals_single_process_update(tmp_path):
    torch.multiprocessing.spawn(_equivalence_worker, args=(str(tmp_path),), nprocs=2, join=True)
    for name, flags in EQUIVALENCE_CASES.items():
        single = equivalence_update(flags, None)
        ranks = [torch.load(tmp_path / f"{name}_{r}.pt") for r in range(2)]
        before = state_tensors(equivalence_setup(flags, None)[0])
        assert any(
            not torch.equal(x, y) for x, y in zip(single["tensors"], before, strict=True)
        )  # it updated
        for a, b in zip(ranks[0]["tensors"], ranks[1]["tensors"], strict=True):
            assert torch.equal(a, b), name
        for a, s in zip(ranks[0]["tensors"], single["tensors"], strict=True):
            assert torch.allclose(a, s, atol=1e-6, rtol=1e-5), (name, (a - s).abs().max())
        assert all(torch.allclose(r["max_priority"], single["max_priority"]) for r in ranks), name
    # the statistics the test exercises differ per buffer: a missing reduction would change the update
    _, buf, _ = equivalence_setup(EQUIVALENCE_CASES["original"], 0)
    _, both, _ = equivalence_setup(EQUIVALENCE_CASES["original"], None)
    assert buf.terminates == 0 and both.terminates == 1
    assert not torch.isclose(buf.reward_scale(), both.reward_scale(), rtol=0.1)


# ---------------------------------------------------------------------------------------------------------------
# pixels (--obs rgb) and videos (--capture-video)
# ---------------------------------------------------------------------------------------------------------------

RGB_TASKS = ["pygame-landing", "pygame-reacher-easy"]  # fast renderers, 200-step episodes, obs 7 and 6


@pytest.fixture(scope="module")
def tiny_dinov2(tmp_path_factory):
    """A tiny random DINOv2 (32-d CLS features) saved like a Hugging Face snapshot, loaded through --vision-model."""
    pytest.importorskip("transformers")
    return envs.make_tiny_dinov2(tmp_path_factory.mktemp("tiny_dinov2"))


def test_feature_columns_equal_a_linear_on_the_padded_concatenation():
    """f's first layer on [state (the run's width), features]: the columns of the padded 128-d state, then those of
    the features, then the task embedding's, as a Linear on [state zero-padded to 128, features, e]."""
    torch.manual_seed(0)
    mlp = mrq.MLP(128 + 32, [16], 8, "mish", True, "trunc_normal", task_dim=6, feature_dim=32)
    state, feats, emb, task = (
        torch.randn(5, 7),
        torch.randn(5, 32),
        torch.randn(3, 6),
        torch.tensor([0, 2, 1, 1, 0]),
    )
    padded = torch.cat([state, torch.zeros(5, 121), feats, emb[task]], -1)
    plain = mrq.MLP(128 + 32 + 6, [16], 8, "mish", True, "trunc_normal")
    plain.load_state_dict(mlp.state_dict())
    assert torch.allclose(plain(padded), mlp(torch.cat([state, feats], -1), task, emb), atol=1e-6)
    # the whole network (no task input) equals the plain MLP on the zero-padded concatenation
    full = mrq.MLP(128 + 32, [16], 8, "mish", True, "trunc_normal", feature_dim=32)
    plain = mrq.MLP(128 + 32, [16], 8, "mish", True, "trunc_normal")
    plain.load_state_dict(full.state_dict())
    x = torch.cat([state, feats], -1)
    assert torch.allclose(full(x), plain(torch.cat([state, torch.zeros(5, 121), feats], -1)), atol=1e-6)


class FakeEncoder:
    """Features = the mean of each colour channel of a frame (3-d), to follow frames through the stacks."""

    feature_dim, device_ = 3, CPU

    def encode(self, frames):
        return torch.as_tensor(np.asarray(frames), dtype=torch.float32).mean((1, 2))


def test_replay_stores_the_rgb_observations_and_the_final_ones(monkeypatch):
    """--obs rgb: the env returns [state at the mixture's widest native width, the features of the last 2 frames]
    and the replay stores them as they come; an episode's final record is [its final state, the stack that ends in
    its final frame], a new episode's stack starts from its first frame repeated (what PixelObservations did)."""
    import dataclasses

    spec = envs.TASKS["pygame-reacher-easy"]  # obs 6; episodes shortened to 3 steps
    monkeypatch.setitem(envs.TASKS, spec.name, dataclasses.replace(spec, episode_length=3))
    encoder, rng = FakeEncoder(), np.random.default_rng(0)
    pixels = dict(obs="rgb", vision=encoder, frame_stack=2, state_dim=6)
    vec = envs.make_multitask_env([spec.name], 3, encoder="onehot", mode="sync", **pixels)
    buf = mrq.ReplayBuffer(1, 20, 1, vec.task_ids, vec.obs_width, 2, False, "windows", CPU)
    obs, infos = vec.reset(seed=[3])
    features = [encoder.encode(infos["rgb"])[0]]
    assert obs.shape == (1, 6 + 6) and torch.equal(obs[0, 6:], torch.cat([features[0]] * 2))
    for t in range(3):
        action = rng.uniform(-1, 1, (1, 16)).astype(np.float32)
        next_obs, reward, term, trunc, infos = vec.step(action)
        buf.add(obs, action[:, :2], reward, term, trunc, infos.get("final_obs"))
        assert torch.equal(buf.obs[t], obs[0])
        obs = next_obs
        features.append(encoder.encode(infos["final_rgb"] if t == 2 else infos["rgb"])[0])
    final = buf.obs[3]
    assert (
        trunc[0] and not buf.is_step[3] and torch.equal(final[:6], torch.as_tensor(infos["final_obs"][0, :6]))
    )
    assert torch.equal(final[6:], torch.cat(features[2:4])) and not torch.equal(features[2], features[3])
    assert torch.equal(
        obs[0, 6:], torch.cat([encoder.encode(infos["rgb"])[0]] * 2)
    )  # the next episode's start


def test_rgb_run_video_replay_width_and_frozen_encoder(tiny_dinov2, tmp_path, monkeypatch, capsys):
    """The real path in this process: a 2-task --obs rgb run with --capture-video through --vision-model."""
    loaded, real_encoder = [], envs.VisionEncoder
    monkeypatch.setattr(
        mrq.envs, "VisionEncoder", lambda *a, **k: loaded.append(real_encoder(*a, **k)) or loaded[-1]
    )
    run, threads = tmp_path / "run", torch.get_num_threads()
    try:
        mrq.main(["--tasks", *RGB_TASKS, "--obs", "rgb", "--vision-model", str(tiny_dinov2), *TINY, "--device", "cpu",
                  "--torch-threads", "1", "--total-timesteps", "420", "--learning-starts", "200", "--utd", "0.1",
                  "--eval-every", "0", "--capture-video", "--seed", "3", "--probe-size", "16", "--run-dir", str(run)])  # fmt: skip
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out.splitlines()
    assert out[-1].startswith("final: step=420 avg_score=")
    width = 7 + 32  # the widest state (pygame-landing) + the tiny DINOv2's 32-d features (1 frame)
    record = 4 * (width + 2 + 1) + 3
    assert any(
        line.startswith("replay buffer: 2 envs x") and f"records of {record} B" in line for line in out
    )
    assert any(line.startswith(f"vision: {tiny_dinov2} frozen (") for line in out)
    rows = read_csv(run / "eval.csv")
    assert [(r["step"], r["task"]) for r in rows] == [("420", t) for t in RGB_TASKS]
    config = json.loads((run / "config.json").read_text())
    encoder = loaded[0]
    assert config["args"]["vision_model"] == str(tiny_dinov2) and encoder.feature_dim == 32
    assert config["network_io"] == {"obs": 128, "action": 16, "task": 512, "rgb": 32}
    assert config["replay_bytes"] == 2 * config["records_per_env"] * record
    # the replay stores features, not pixels: [state, features] per record, the first one the reset frame's
    buffer = torch.load(run / "checkpoints" / "latest.pt", weights_only=False)["buffer"]
    assert buffer["obs"].shape[0] == 2 and buffer["obs"].shape[-1] == width
    vec = envs.make_multitask_env(
        RGB_TASKS, seed=3, encoder="onehot", render_size=envs.RENDER_SIZE, mode="sync"
    )
    state, infos = vec.reset(seed=mrq.env_seeds(3, vec.task_ids, 1))
    vec.close()
    first = buffer["obs"][:, 0]
    assert torch.equal(first[:, :7], torch.as_tensor(state[:, :7]))
    assert torch.allclose(first[:, 7:], encoder.encode(infos["rgb"]), atol=1e-5)
    # each env's first episode ended after 200 steps: its final record holds the last frame's features
    assert not buffer["is_step"][:, 200].any() and buffer["is_step"][:, :200].all()
    assert (buffer["obs"][:, 200, 7:].abs().sum(-1) > 0).all()
    # the frozen encoder: no gradients, eval mode, weights equal to the saved model's after the updates
    assert len(loaded) == 1 and not encoder.model.training
    assert all(not q.requires_grad for q in encoder.parameters())
    fresh = real_encoder(str(tiny_dinov2))
    for a, b in zip(encoder.model.parameters(), fresh.model.parameters(), strict=True):
        assert torch.equal(a, b)
    # one MP4 per task, of its first evaluation episode: 200 frames (reset frame first, no frame after the last
    # action), 224 x 224 RGB
    import imageio

    assert sorted(os.listdir(run / "videos")) == sorted(RGB_TASKS)
    for task in RGB_TASKS:
        assert os.listdir(run / "videos" / task) == ["step_420.mp4"]
        frames = np.stack(
            imageio.v2.mimread(run / "videos" / task / "step_420.mp4", format="FFMPEG", memtest=False)
        )
        assert frames.shape == (envs.TASKS[task].episode_length, 224, 224, 3) and frames.dtype == np.uint8
        assert frames.std() > 0
    if not mrq.tensorboard_video_ok():
        assert any(line.startswith("--capture-video: TensorBoard's add_video needs moviepy") for line in out)


def test_state_run_capture_video_every_second_evaluation(tmp_path):
    """A state run renders only the recorded episodes: evaluations 0, 1, 2 at steps 0, 100, 200 with
    --video-every 2 record at 0 and 200 (the last one always)."""
    threads = torch.get_num_threads()
    try:
        mrq.main(["--tasks", "pygame-landing", *TINY, "--device", "cpu", "--torch-threads", "1", "--total-timesteps",
                  "200", "--learning-starts", "100", "--utd", "0.05", "--eval-every", "100", "--capture-video",
                  "--video-every", "2", "--run-dir", str(tmp_path)])  # fmt: skip
    finally:
        torch.set_num_threads(threads)
    assert sorted(os.listdir(tmp_path / "videos" / "pygame-landing")) == ["step_0.mp4", "step_200.mp4"]
    assert [r["step"] for r in read_csv(tmp_path / "eval.csv")] == ["0", "100", "200"]
    config = json.loads((tmp_path / "config.json").read_text())
    record = 4 * (7 + 2 + 1) + 3  # pygame-landing's obs and action, the reward, 3 flags
    assert "rgb" not in config["network_io"] and config["replay_bytes"] == config["records_per_env"] * record
    import imageio

    frames = imageio.v2.mimread(tmp_path / "videos" / "pygame-landing" / "step_0.mp4", format="FFMPEG")
    assert len(frames) == 200 and frames[0].shape == (224, 224, 3)


def test_missing_vision_weights_exit_2_with_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(mrq.envs, "make_multitask_env", lambda *a, **k: pytest.fail("an env was built"))
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    for model, needle in [("facebook/dinov2-nonexistent-for-test", "hf download facebook/dinov2-nonexistent-for-test"),
                          (str(tmp_path), "config.json")]:  # fmt: skip
        with pytest.raises(SystemExit) as e:
            mrq.main(["--tasks", "pygame-landing", "--obs", "rgb", "--vision-model", model, "--device", "cpu",
                      "--run-dir", str(tmp_path / "run")])  # fmt: skip
        lines = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(lines) == 1 and needle in lines[0], lines
    assert not (tmp_path / "run").exists()


@pytest.mark.slow  # about a minute on 2 CPU cores: two processes each load torch, transformers and their envs
def test_torchrun_rgb_run_with_videos(tiny_dinov2, tmp_path):
    """Each rank renders and encodes its own task's frames; rank 0 writes both tasks' videos (sent as MP4 bytes)."""
    run = tmp_path / "run"
    p = run_torchrun("--tasks", *RGB_TASKS, "--obs", "rgb", "--vision-model", str(tiny_dinov2), *TINY,
                     "--total-timesteps", "420", "--learning-starts", "200", "--utd", "0.1", "--eval-every", "0",
                     "--capture-video", "--run-dir", str(run))  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.strip().splitlines()[-1].startswith("final: step=420")
    assert [r["task"] for r in read_csv(run / "eval.csv")] == RGB_TASKS
    for task in RGB_TASKS:
        assert os.listdir(run / "videos" / task) == ["step_420.mp4"]
    latest, rank1 = (
        torch.load(run / "checkpoints" / f, weights_only=False) for f in ("latest.pt", "latest.rank1.pt")
    )
    assert [c["buffer"]["obs"].shape[-1] for c in (latest, rank1)] == [
        7 + 32
    ] * 2  # every rank: the run's width
    assert_same_state({**latest["agent"], "metrics": None}, {**rank1["agent"], "metrics": None})


# ---------------------------------------------------------------------------------------------------------------
# GPU path: compiled and captured updates (the CUDA ones run only where CUDA is)
# ---------------------------------------------------------------------------------------------------------------


def update_trace(agent, buf, steps: int, seed: int = 3) -> list[dict]:
    """`steps` training steps (sampling, period starts, bursts, updates) from one RNG state: the metrics of each."""
    torch.manual_seed(seed)
    trace = []
    for _ in range(steps):
        agent.update(buf)
        trace.append({k: v.item() for k, v in agent.metrics.items()})
    return trace


def assert_same_trace(expected, got, rtol):
    for step, (e, g) in enumerate(zip(expected, got, strict=True)):
        for k in e:
            assert g[k] == pytest.approx(e[k], rel=rtol, abs=1e-6), (step, k, e[k], g[k])


def state_pointers(agent) -> dict[str, int]:
    """Addresses of every tensor the update changes: weights and targets, scales, optimiser states, metrics."""
    ptrs = {f"state {i}": t.data_ptr() for i, t in enumerate(state_tensors(agent))}
    for name in ("encoder_opt", "value_opt", "policy_opt"):
        for i, state in enumerate(getattr(agent, name).state.values()):
            ptrs |= {f"{name} {i} {k}": v.data_ptr() for k, v in state.items() if isinstance(v, torch.Tensor)}
    return ptrs | {f"metric {k}": v.data_ptr() for k, v in agent.metrics.items()}


@pytest.mark.parametrize("preset", ["mmbench", "original"])
def test_update_changes_its_state_in_place(preset):
    """What a CUDA graph needs: every tensor the update writes keeps its storage (a rebound attribute, such as
    `self.policy_scale = new`, would stay frozen in the captured graph)."""
    agent, buf = two_task_agent("--preset", preset, "--target-update-freq", "2")
    agent.update(buf)  # the optimisers create their state
    before, values = state_pointers(agent), [t.clone() for t in state_tensors(agent)]
    for _ in range(3):  # under original: a period start with its hard copy and encoder burst
        agent.update(buf)
    assert state_pointers(agent) == before
    changed = [not torch.equal(a, b) for a, b in zip(values, state_tensors(agent), strict=True)]
    assert sum(changed) > len(changed) // 2  # the updates did change them
    # the target updates ran outside autograd: the targets stay leaves with no history
    assert all(t.is_leaf and t.grad_fn is None and not t.requires_grad for t in agent.target_params)


def test_loaded_optimisers_take_this_runs_capturable_flag():
    """load_state_dict adopts the saved param groups' flags: a checkpoint of an eager run resumed under
    --cudagraphs must come out capturable (a captured step of a non-capturable optimiser fails), and back."""
    eager, buf = two_task_agent()
    eager.update(buf)
    graphed, _ = two_task_agent("--cudagraphs")  # built on the CPU: nothing is captured here
    graphed.load_state_dict(snapshot(eager.state_dict()))
    opts = ("encoder_opt", "value_opt", "policy_opt")
    assert all(g["capturable"] for k in opts for g in getattr(graphed, k).param_groups)
    eager.load_state_dict(snapshot(graphed.state_dict()))
    assert not any(g["capturable"] for k in opts for g in getattr(eager, k).param_groups)


def test_quantiles_equal_torch_quantile():
    q = torch.tensor([0.05, 0.95])
    for n in (1, 2, 7, 32, 1024):
        x = torch.randn(n)
        assert torch.equal(mrq.quantiles(x, q), torch.quantile(x, q))


@pytest.mark.parametrize(
    "backend,preset",
    [
        ("aot_eager", "mmbench"),
        pytest.param("aot_eager", "original", marks=pytest.mark.slow),
        pytest.param("inductor", "mmbench", marks=pytest.mark.slow),
    ],
)
def test_compiled_update_matches_eager_on_fixed_batches(backend, preset, monkeypatch):
    """--compile compiles the whole update (backward and optimiser steps included): the same metrics and weights
    as eager over steps that include, under original, a period start with a hard copy and an encoder burst.

    aot_eager traces what inductor compiles (dynamo's graphs, graph breaks, AOTAutograd's forward and backward)
    and runs it with eager kernels: ~30 s on 2 CPU cores, where inductor's C++ build of the same graphs takes ~5
    min (that case is `slow`, as is the original preset's, which also compiles the burst's encoder step)."""
    monkeypatch.setattr(torch, "compile", functools.partial(torch.compile, backend=backend))
    flags = ("--preset", preset, "--target-update-freq", "2", "--model-size", "small")
    eager, buf = two_task_agent(*flags)
    compiled, buf_c = two_task_agent(*flags, "--compile")
    with torch._inductor.config.patch(fallback_random=True):  # compiled RNG = eager RNG
        expected, got = update_trace(eager, buf, 3), update_trace(compiled, buf_c, 3)
    assert_same_trace(expected, got, rtol=1e-4)
    # Adam divides by the root of tiny second moments: a last-bit difference of a near-zero gradient moves its
    # weight by up to lr per step, so weights compare at lr-sized tolerance
    for a, b in zip(state_tensors(eager), state_tensors(compiled), strict=True):
        assert torch.allclose(a, b, atol=3 * eager.args.lr, rtol=1e-4)
    obs, task = torch.randn(4, 128), torch.tensor([0, 1, 0, 1])
    assert torch.allclose(eager.act(obs, task, False), compiled.act(obs, task, False), atol=1e-5)


def test_bf16_autocast_trains_in_float32_weights():
    fp32, buf = two_task_agent()
    bf16, buf_b = two_task_agent("--bf16")
    a, b = update_trace(fp32, buf, 3), update_trace(bf16, buf_b, 3)
    assert all(np.isfinite(v) for row in b for v in row.values())
    assert a[0]["encoder_loss"] != b[0]["encoder_loss"]  # the forward passes did run in bf16
    assert b[0]["encoder_loss"] == pytest.approx(a[0]["encoder_loss"], rel=0.05)
    assert all(p.dtype == torch.float32 for p in state_tensors(bf16))
    assert bf16.act(torch.randn(2, 128), torch.tensor([0, 1]), True).dtype == torch.float32


CUDA = torch.device("cuda")
GPU_MODES = {
    "compile": ("--compile",),
    "cudagraphs": ("--cudagraphs",),
    "both": ("--compile", "--cudagraphs"),
}


@pytest.mark.gpu  # the original preset's graphs (burst, hard copy) without compiling: inductor takes ~1 min a case
@pytest.mark.parametrize("preset,mode", [("mmbench", m) for m in GPU_MODES] + [("original", "cudagraphs")])
def test_cuda_compiled_and_captured_updates_match_eager(preset, mode, monkeypatch):
    """Past the 3 eager warm-up calls and the capture, the replayed graphs give eager's metrics and weights."""
    monkeypatch.setattr(torch.backends.cuda.matmul, "allow_tf32", False)
    flags = ("--preset", preset, "--target-update-freq", "4")
    eager, buf = two_task_agent(*flags, device=CUDA)
    fast, buf_f = two_task_agent(*flags, *GPU_MODES[mode], device=CUDA)
    with torch._inductor.config.patch(fallback_random=True):
        assert_same_trace(update_trace(eager, buf, 10), update_trace(fast, buf_f, 10), rtol=1e-3)
    for a, b in zip(state_tensors(eager), state_tensors(fast), strict=True):
        assert torch.allclose(a, b, atol=3 * eager.args.lr, rtol=1e-3)
    obs, task = torch.randn(4, 128, device=CUDA), torch.tensor([0, 1, 0, 1], device=CUDA)
    for _ in range(5):  # warm-up, capture, replays
        assert torch.allclose(eager.act(obs, task, False), fast.act(obs, task, False), atol=1e-4)


@pytest.mark.gpu
@pytest.mark.parametrize("preset", ["mmbench", "original"])
def test_cuda_captured_training_step_has_no_host_sync(preset):
    agent, buf = two_task_agent("--preset", preset, "--target-update-freq", "4", "--cudagraphs", device=CUDA)
    obs, task = torch.randn(2, 128, device=CUDA), torch.tensor([0, 1], device=CUDA)
    for _ in range(9):  # warm-up and capture of the update, the burst's encoder step and acting
        agent.update(buf)
        agent.act(obs, task, True)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(8):  # sampling, replays, and under original a period start with its burst
            agent.update(buf)
            agent.act(obs, task, True)
    finally:
        torch.cuda.set_sync_debug_mode(0)
    assert all(torch.isfinite(v).item() for v in agent.metrics.values())


@pytest.mark.gpu
def test_cuda_compile_cudagraphs_run_end_to_end(tmp_path):
    proc = run_script("--tasks", "cartpole-balance", "walker-walk", "--model-size", "small", "--total-timesteps",
                      "3000", "--learning-starts", "2000", "--utd", "0.5", "--eval-every", "0", "--eval-episodes",
                      "1", "--device", "cuda", "--compile", "--cudagraphs", "--run-dir", str(tmp_path / "run"))  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = read_csv(tmp_path / "run" / "train.csv")
    assert rows and all(np.isfinite(float(r["value_loss"])) for r in rows)
