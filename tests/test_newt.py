"""Tests of newt_multitask.py: building blocks, MPPI on a hand-made model, update, checkpoints, CLI smoke runs."""

import contextlib
import csv
import functools
import io
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import newt_multitask as nm  # noqa: E402

A = 16


def fake_vec(num_tasks=2, action_dims=(1, 3), emb_dim=8):
    masks = np.zeros((num_tasks, A), np.float32)
    for i, d in enumerate(action_dims):
        masks[i, :d] = 1
    rng = np.random.default_rng(0)
    return SimpleNamespace(
        task_embeddings=rng.normal(size=(num_tasks, emb_dim)).astype(np.float32),
        action_masks=masks,
        discounts=np.full(num_tasks, 0.99, np.float32),
        num_envs=num_tasks,
    )


def small_args(**kw):
    return nm.Args(
        model_size="small", batch_size=32, num_samples=64, num_elites=8, num_pi_trajs=8, iterations=3, **kw
    )


class QuadraticModel:
    """Hand-made world model: the latent never changes, reward = -||a - target||^2 on the task's real dims."""

    def __init__(self, target: torch.Tensor, masks: torch.Tensor):
        self.target, self.action_mask = target, masks
        self.discount = torch.ones(len(masks))
        self.max_padded = 0.0

    def encode(self, obs, task):
        return obs[..., :4]

    def next(self, z, a, task):
        return z

    def _expand(self, table, task, like):
        return table[task].view(*task.shape, *([1] * (like.dim() - 1 - task.dim())), -1)

    def reward(self, z, a, task):
        mask = self._expand(self.action_mask, task, a)
        self.max_padded = max(self.max_padded, float((a * (1 - mask)).abs().max()))
        return -((a - self._expand(self.target, task, a)) ** 2 * mask).sum(-1, keepdim=True)

    def pi(self, z, task):
        mask = self._expand(self.action_mask, task, z)
        a = (torch.rand(*z.shape[:-1], A) * 2 - 1) * mask
        return a, torch.zeros_like(a), torch.zeros(*z.shape[:-1], 1)

    def q(self, z, a, task, reduce):
        return torch.zeros(*z.shape[:-1], 1)


def plan_cfg(**kw):
    """The MPPI settings plan() reads from Args: Newt's defaults, constrained planning off."""
    return nm.Args(**{"constrained_planning": False, **kw})


def test_simnorm_groups_sum_to_one():
    x = torch.randn(5, 7, 64) * 3
    y = nm.SimNorm(8)(x).view(5, 7, 8, 8)
    assert torch.allclose(y.sum(-1), torch.ones(5, 7, 8), atol=1e-6)
    assert (y >= 0).all()


def test_two_hot_symlog_round_trip():
    th = nm.TwoHot(101, -10.0, 10.0)
    x = torch.tensor([-500.0, -3.7, -0.01, 0.0, 0.42, 1.0, 12.5, 900.0]).unsqueeze(-1)
    target = th.encode(x)
    assert torch.allclose(target.sum(-1), torch.ones(len(x)))
    assert ((target > 0).sum(-1) <= 2).all()
    decoded = th.decode(torch.log(target.clamp_min(1e-12)))
    assert torch.allclose(decoded, x, rtol=1e-4, atol=1e-4)
    assert torch.allclose(th.symexp(th.symlog(x)), x, rtol=1e-5)
    # The cross-entropy is minimal at the target itself.
    logits = torch.log(target.clamp_min(1e-12))
    assert (th.loss(logits, x) < th.loss(logits, -x - 3.0)).all()


def test_rho_weights():
    agent = nm.Agent(small_args(horizon=3), fake_vec(), torch.device("cpu"))
    expected = torch.tensor([8, 4, 2, 1], dtype=torch.float32) / 15
    assert torch.allclose(agent.rho, expected)
    assert torch.allclose(agent.rho, torch.tensor([0.5333, 0.2667, 0.1333, 0.0667]), atol=1e-4)


def test_mppi_finds_quadratic_optimum_and_masks_every_sequence():
    torch.manual_seed(0)
    masks = torch.zeros(3, A)
    for i, d in enumerate((1, 3, 6)):
        masks[i, :d] = 1
    target = (torch.rand(3, A) * 1.2 - 0.6) * masks
    model = QuadraticModel(target, masks)
    n, h = 3, 3
    obs, task = torch.randn(n, 128), torch.arange(n)
    prev = torch.zeros(n, h, A)
    first = torch.ones(n, dtype=torch.bool)
    action, mean = nm.plan(model, obs, task, prev, first, torch.tensor(0.0), False, plan_cfg())
    assert model.max_padded == 0.0  # every evaluated sequence had its padded dims zeroed
    assert (action * (1 - masks)).abs().max() == 0 and (mean * (1 - masks[:, None])).abs().max() == 0
    assert (mean[:, 0] - target).abs().max() < 0.1  # the refitted mean converged to the optimum
    assert (action - target).abs().max() < 0.35  # the executed action is an elite drawn near it
    planned = model.reward(None, action, task).squeeze(-1)
    random_seq = torch.rand(n, 1000, A) * 2 - 1
    random_mean = model.reward(None, random_seq * masks[:, None], task).squeeze(-1).mean(1)
    assert (planned > random_mean).all()
    assert (planned > -0.05 * masks.sum(-1)).all()


def test_mppi_masks_with_world_model_and_exploration():
    torch.manual_seed(0)
    agent = nm.Agent(small_args(), fake_vec(), torch.device("cpu"))
    n = 2
    masks = torch.as_tensor(fake_vec().action_masks)
    prev = torch.randn(n, 3, A)
    for explore in (False, True):
        action, mean = agent.act(
            torch.randn(n, 128),
            torch.arange(n),
            prev,
            torch.zeros(n, dtype=torch.bool),
            torch.tensor(1.0),
            explore,
            True,
        )
        assert action.shape == (n, A) and mean.shape == (n, 3, A)
        assert (action * (1 - masks)).abs().max() == 0
        assert (mean * (1 - masks[:, None])).abs().max() == 0
        assert action.abs().max() <= 1


def test_warm_start_shifts_previous_mean():
    model = QuadraticModel(torch.zeros(2, A), torch.ones(2, A))
    model.reward = lambda z, a, task: torch.zeros(*a.shape[:-1], 1)  # flat landscape: the mean stays put
    cfg = plan_cfg(iterations=1, num_samples=32, num_elites=32, num_pi_trajs=0, min_std=1e-6, max_std=1e-6)
    prev = torch.rand(2, 3, A) * 0.8
    first = torch.tensor([False, True])
    _, mean = nm.plan(model, torch.randn(2, 128), torch.arange(2), prev, first, torch.tensor(0.0), False, cfg)
    assert torch.allclose(mean[0, :2], prev[0, 1:], atol=1e-4)  # shifted one step earlier
    assert torch.allclose(mean[0, 2], torch.zeros(A), atol=1e-4)  # zeros appended
    assert torch.allclose(mean[1], torch.zeros(3, A), atol=1e-4)  # episode start: reset to zero


def test_percentile_matches_torch_quantile():
    x = torch.randn(257)
    for p in (5, 50, 95):
        assert torch.allclose(nm.percentile(x, p), torch.quantile(x, p / 100), atol=1e-6)


def test_constrained_planning_schedule():
    agent = nm.Agent(
        small_args(constrained_start=100, constrained_final=1000), fake_vec(), torch.device("cpu")
    )
    assert agent.pi_weight(0) == 1.0 and agent.pi_weight(99) == 1.0
    assert agent.pi_weight(600) == pytest.approx(0.5) and agent.pi_weight(5000) == 0.0
    # --constrained-final 0: Newt divides by max(1, final), so the prior's weight drops to 0 right after the start
    agent = nm.Agent(small_args(constrained_start=100, constrained_final=0), fake_vec(), torch.device("cpu"))
    assert agent.pi_weight(99) == 1.0 and agent.pi_weight(100) == 1.0 and agent.pi_weight(101) == 0.0
    agent = nm.Agent(small_args(constrained_start=100, constrained_final=1), fake_vec(), torch.device("cpu"))
    assert agent.pi_weight(100) == 1.0 and agent.pi_weight(101) == 0.0


def test_constrained_initial_std_is_unbiased():
    """Newt's pi_actions.std(2): the unbiased (n - 1) std of the policy trajectories, clamped, blended by pi_weight."""
    cfg = plan_cfg(constrained_planning=True, min_std=0.01, max_std=2.0)
    n, p, h = 2, 2, 3
    pi_actions = torch.zeros(n, p, h, A)
    pi_actions[:, 0, :, 0], pi_actions[:, 1, :, 0] = 0.2, 0.6  # two trajectories: |a - b| = 0.4 on dim 0
    prev, first = torch.zeros(n, h, A), torch.ones(n, dtype=torch.bool)
    mean, std = nm.initial_distribution(prev, first, pi_actions, torch.tensor(1.0), cfg)
    assert torch.allclose(std[..., 0], torch.full((n, h), 0.4 / 2**0.5))  # the biased std would be 0.2
    assert torch.allclose(std[..., 1:], torch.full((n, h, A - 1), 0.01))  # zero spread -> min_std
    assert torch.allclose(mean[..., 0], torch.full((n, h), 0.4))
    mean, std = nm.initial_distribution(prev, first, pi_actions, torch.tensor(0.25), cfg)
    assert torch.allclose(std[..., 0], torch.full((n, h), 0.75 * 2.0 + 0.25 * 0.4 / 2**0.5))
    _, std = nm.initial_distribution(
        prev, first, pi_actions, torch.tensor(1.0), plan_cfg(constrained_planning=False)
    )
    assert (std == 2.0).all()


def test_running_scale_moves_at_tau():
    q0 = torch.arange(101, dtype=torch.float32)  # P5 = 5, P95 = 95: range 90
    for tau in (0.01, 0.25):
        agent = nm.Agent(small_args(tau=tau), fake_vec(), torch.device("cpu"))
        agent.update_scale(q0)
        assert agent.scale.item() == pytest.approx(1 + tau * (90 - 1))
    # through a whole update: tau = 0 keeps the scale (and the target ensemble) where they are
    torch.manual_seed(0)
    agent = nm.Agent(small_args(tau=0.0), fake_vec(), torch.device("cpu"))
    target_before = [p.clone() for p in agent.model.target_qs.parameters()]
    agent.update(*fixed_batch())
    assert agent.scale.item() == 1.0
    assert all(
        torch.equal(a, b) for a, b in zip(target_before, agent.model.target_qs.parameters(), strict=True)
    )


def fixed_batch(batch=32, h=3, num_tasks=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, h + 1, 128, generator=g)
    obs[..., 20:] = 0
    action = (torch.rand(batch, h, A, generator=g) * 2 - 1) * torch.as_tensor(fake_vec().action_masks)[
        torch.arange(batch) % num_tasks
    ].unsqueeze(1)
    reward = torch.rand(batch, h, generator=g) * 2
    return obs, action, reward, torch.arange(batch) % num_tasks


def test_update_lowers_total_loss_and_moves_targets():
    torch.manual_seed(0)
    agent = nm.Agent(small_args(), fake_vec(), torch.device("cpu"))
    batch = fixed_batch()
    target_before = [p.clone() for p in agent.model.target_qs.parameters()]
    first = agent.update(*batch)
    second = agent.update(*batch)
    assert set(nm.TRAIN_METRICS) <= set(first)
    assert all(torch.isfinite(v).all() for v in first.values())
    assert second["total_loss"] < first["total_loss"]
    moved = any(
        not torch.equal(a, b) for a, b in zip(target_before, agent.model.target_qs.parameters(), strict=True)
    )
    assert moved


def test_q_ensemble_matches_per_member_computation():
    torch.manual_seed(0)
    q = nm.QEnsemble(3, 10, 16, 5, 0.0)
    for w in q.weights:
        torch.nn.init.normal_(w)
    x = torch.randn(4, 7, 10)
    out = q(x)
    for k in range(3):
        h = x
        for i in range(3):
            h = h @ q.weights[i][k] + q.biases[i][k]
            if i < 2:
                h = torch.nn.functional.mish(
                    torch.nn.functional.layer_norm(h, (16,)) * q.ln_weights[i][k] + q.ln_biases[i][k]
                )
        assert torch.allclose(out[k], h, atol=1e-5)
    assert torch.allclose(q(x, members=torch.tensor([2, 0])), out[[2, 0]])


def test_task_conditioned_layers_equal_concatenated_input():
    """TaskLinear and a task-conditioned QEnsemble compute W [x, e_task] + b, values and gradients alike."""
    torch.manual_seed(0)
    emb, task = torch.randn(3, 5), torch.tensor([2, 0, 2, 1])
    x = torch.randn(4, 6, 7, requires_grad=True)
    concat = torch.cat([x, emb[task].unsqueeze(1).expand(4, 6, 5)], dim=-1)
    layer = nm.TaskLinear(7, 5, 9)
    out = layer((x, emb, task))
    assert torch.allclose(out, torch.nn.functional.linear(concat, layer.weight, layer.bias), atol=1e-6)
    (grad_x, grad_w) = torch.autograd.grad(out.square().sum(), (x, layer.weight))
    ref = torch.autograd.grad(
        torch.nn.functional.linear(concat, layer.weight, layer.bias).square().sum(), (x, layer.weight)
    )
    assert torch.allclose(grad_x, ref[0], atol=1e-5) and torch.allclose(grad_w, ref[1], atol=1e-5)
    q = nm.QEnsemble(3, 7, 16, 5, 0.0, task_dim=5)
    for w in q.weights:
        torch.nn.init.normal_(w)
    plain = nm.QEnsemble(3, 12, 16, 5, 0.0)
    plain.load_state_dict(q.state_dict())
    members = torch.tensor([2, 0])
    assert torch.allclose(q(x, emb, task), plain(concat), atol=1e-4)
    out = q(x, emb, task, members=members)
    assert torch.allclose(out, plain(concat, members=members), atol=1e-4)
    grad_q = torch.autograd.grad(out.sum(), q.weights[0])[0]
    assert torch.allclose(
        grad_q, torch.autograd.grad(plain(concat, members=members).sum(), plain.weights[0])[0], atol=1e-3
    )


def test_fast_simnorm_and_mish_match_reference():
    torch.manual_seed(0)
    x = torch.randn(64, 48) * 4
    ref = torch.softmax(x.view(64, 6, 8), dim=-1).view(64, 48)
    assert torch.allclose(nm.SimNorm(8)(x), ref, atol=1e-6)
    x = torch.cat([torch.linspace(-60, 60, 1001), torch.randn(1000) * 3])
    assert torch.allclose(nm.Mish()(x), torch.nn.functional.mish(x), rtol=1e-5, atol=1e-6)  # no-grad form
    assert torch.equal(
        nm.Mish()(x.requires_grad_()), torch.nn.functional.mish(x)
    )  # autograd: the fused kernel


def test_srank_of_known_rank_and_spectrum():
    g = torch.Generator().manual_seed(0)
    low_rank = torch.randn(200, 5, generator=g) @ torch.randn(5, 64, generator=g)
    assert nm.srank(low_rank) == 5
    u = torch.linalg.qr(torch.randn(50, 4, generator=g))[0]
    v = torch.linalg.qr(torch.randn(30, 4, generator=g))[0]
    x = u @ torch.diag(torch.tensor([8.0, 1.0, 0.5, 0.5])) @ v.T
    # cumulative shares 0.8, 0.9, 0.95, 1.0: 0.99 needs all four; 0.94 (delta 0.06) needs three
    assert nm.srank(x, delta=0.01) == 4
    assert nm.srank(x, delta=0.06) == 3


def test_pca_dim_of_known_variances():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(20000, 4, generator=g) * torch.tensor([10.0, 3.0, 1.0, 0.1]) + 5.0
    # variances 100, 9, 1, 0.01 of 110.01: cumulative shares 0.909, 0.991, 0.9999, 1
    assert nm.pca_dim(x) == 2
    assert nm.pca_dim(x, share=0.995) == 3


def test_dormant_fraction_counts_planted_dead_units():
    torch.manual_seed(0)
    net = nm.mlp(6, [32, 32], 4)
    net.apply(nm.init_linear)
    x = torch.randn(512, 6)
    assert nm.dormant_fractions([net], lambda: net(x))[0.025] < 0.05
    dead = {0: [1, 5, 9], 1: [0, 31]}
    with torch.no_grad():
        for layer, units in dead.items():
            lin, ln = net[layer][0], net[layer][1]
            lin.weight[units] = 0
            lin.bias[units] = -50.0
            ln.weight[units], ln.bias[units] = 0.0, -50.0  # the LayerNorm is the last affine map before Mish
    fracs = nm.dormant_fractions([net], lambda: net(x))
    assert fracs[0.025] == pytest.approx(5 / 64)
    # the batched Q ensemble: (member, unit) pairs are the units, normalised within each member's layer
    q = nm.QEnsemble(3, 10, 16, 5, 0.0)
    xq = torch.randn(256, 10)
    assert nm.dormant_fractions([q], lambda: q(xq))[0.025] < 0.05
    with torch.no_grad():
        q.ln_weights[0][1, 0, 3], q.ln_biases[0][1, 0, 3] = 0.0, -50.0
        q.ln_weights[1][2, 0, :2], q.ln_biases[1][2, 0, :2] = 0.0, -50.0
    assert nm.dormant_fractions([q], lambda: q(xq))[0.025] == pytest.approx(3 / (3 * 2 * 16))


def test_probe_metrics_on_replay():
    torch.manual_seed(0)
    agent = nm.Agent(small_args(), fake_vec(), torch.device("cpu"))
    task_ids, lengths = np.array([0, 1]), np.array([10, 10])
    buffer = nm.EpisodeReplay(100, task_ids, lengths, 20, 4, 3, torch.device("cpu"))
    buffer.start(np.array([[0.0], [1.0]], np.float32) * np.eye(1, nm.envs.MAX_OBS_DIM, dtype=np.float32))
    assert nm.draw_probe(buffer, task_ids, 8, 0) is None
    for t in range(10):
        obs = np.zeros((2, nm.envs.MAX_OBS_DIM), np.float32)
        obs[:, :20] = np.random.randn(2, 20)
        obs[:, 0] = [0, 1]  # which env wrote it
        buffer.add(obs, np.zeros((2, A), np.float32), np.zeros(2), np.full(2, t == 9), obs)
    obs, task = nm.draw_probe(buffer, task_ids, 8, 0)
    assert obs.shape == (16, nm.envs.MAX_OBS_DIM) and task.tolist() == [0] * 8 + [1] * 8
    assert torch.equal(obs[:, 0], task.float())  # each state comes from its task's env
    values, z = nm.probe_metrics(agent.model, obs, task)
    assert set(values) == set(nm.REPR_METRICS) and z.shape[0] == 16
    assert all(np.isfinite(v) for v in values.values()) and agent.model.training


def fill_replay(buf, lengths, steps, num_envs=2):
    """Steps `num_envs` envs of the given episode lengths; obs[0] = step in episode, obs[1] = episode id."""
    t = np.zeros(num_envs, dtype=np.int64)
    episode = np.zeros(num_envs, dtype=np.int64)
    for _ in range(steps):
        t += 1
        last = np.zeros((num_envs, 128), np.float32)
        last[:, 0], last[:, 1] = t, episode
        done = t == lengths
        episode_next = episode + done
        reset = np.zeros((num_envs, 128), np.float32)
        reset[:, 1] = episode_next
        buf.add(last, np.tile(t[:, None], (1, A)).astype(np.float32), t.astype(np.float32), done, reset)
        t[done], episode = 0, episode_next


@pytest.mark.parametrize("sampling", ["episodes", "windows"])
def test_replay_windows_stay_inside_episodes(sampling):
    task_ids = np.array([0, 1])
    lengths = np.array([5, 8])
    buf = nm.EpisodeReplay(40, task_ids, lengths, 128, A, 3, torch.device("cpu"))
    buf.start(np.zeros((2, 128), np.float32))
    assert not buf.ready
    fill_replay(buf, lengths, 40)
    obs_b, act_b, rew_b, task_b = buf.sample(512, sampling)
    assert obs_b.shape == (512, 4, 128) and act_b.shape == (512, 3, A) and rew_b.shape == (512, 3)
    assert (obs_b[:, :, 1] == obs_b[:, :1, 1]).all()  # one episode per window
    assert (obs_b[:, 1:, 0] - obs_b[:, :-1, 0] == 1).all()  # consecutive records
    assert (act_b[:, :, 0] == obs_b[:, 1:, 0]).all() and (
        rew_b == obs_b[:, 1:, 0]
    ).all()  # a_t leads to obs_{t+1}
    length = torch.as_tensor(lengths)[task_b]
    assert (obs_b[:, -1, 0] <= length).all() and (obs_b[:, -1, 0] == length).any()  # final records are used
    assert set(task_b.tolist()) == {0, 1}


@pytest.mark.parametrize("capacity", [10_000, 200])  # nothing overwritten / both rings wrapped
def test_replay_task_shares_follow_the_sampling_rule(capacity):
    """SliceSampler's rule (episode uniformly, then a window in it) vs uniform windows, on episodes of 10 and 30
    steps, the episode being written counting as one more: the measured task share of 20k windows is within 2
    points of the exact value, and an open episode is sampled only up to its last written record."""
    lengths, horizon = np.array([10, 30]), 3
    for sampling in ("episodes", "windows"):
        torch.manual_seed(0)
        buf = nm.EpisodeReplay(capacity, np.array([0, 1]), lengths, 2, A, horizon, torch.device("cpu"))
        buf.start(np.zeros((2, 128), np.float32))
        fill_replay(buf, lengths, horizon - 1)
        assert not buf.ready  # no window yet: the open episodes hold H - 1 steps
        fill_replay(buf, lengths, 1)
        assert buf.ready  # the open episodes' first windows
        buf = nm.EpisodeReplay(capacity, np.array([0, 1]), lengths, 2, A, horizon, torch.device("cpu"))
        buf.start(np.zeros((2, 128), np.float32))
        fill_replay(buf, lengths, 305)  # 30 and 10 finished episodes, and 5 steps of the ones in progress
        finished, open_steps = np.array([30, 10]), 5
        stored = np.minimum(finished, buf.slots - 1)
        assert capacity > 1000 or (stored < finished).all()
        open_windows = open_steps - horizon + 1
        if sampling == "episodes":
            weights = stored + 1
        else:
            weights = stored * (lengths - horizon + 1) + open_windows
        expected = weights[0] / weights.sum()  # 0.756 / 0.727 (episodes), 0.463 / 0.420 (windows)
        obs, _, _, task = buf.sample(20_000, sampling)
        assert abs((task == 0).float().mean().item() - expected) < 0.02, (sampling, capacity, expected)
        episode = obs[:, 0, 1].long()
        finished_t, stored_t = torch.as_tensor(finished)[task], torch.as_tensor(stored)[task]
        assert (episode <= finished_t).all() and (
            episode >= finished_t - stored_t
        ).all()  # the ring's episodes
        in_open = episode == finished_t
        share_open = in_open[task == 0].float().mean().item()  # open episode's share inside task 0
        exact_open = 1 / weights[0] if sampling == "episodes" else open_windows / weights[0]
        assert abs(share_open - exact_open) < 0.02, (sampling, capacity, share_open, exact_open)
        assert (obs[in_open, -1, 0] <= open_steps).all()  # never past the open episode's last record
        assert (obs[in_open, -1, 0] == open_steps).any()


def test_replay_stores_native_dims_pads_at_sampling_and_round_trips():
    lengths, obs_dim, action_dim = np.array([6, 9]), 5, 2
    buf = nm.EpisodeReplay(100, np.array([0, 1]), lengths, obs_dim, action_dim, 3, torch.device("cpu"))
    assert buf.obs.shape[1] == obs_dim and buf.action.shape[1] == action_dim
    assert buf.nbytes == nm.replay_bytes(100, lengths, obs_dim, action_dim)
    rng = np.random.default_rng(0)

    def padded_obs():
        obs = np.zeros((2, 128), np.float32)
        obs[:, :obs_dim] = rng.normal(size=(2, obs_dim))
        obs[:, 4] = obs[:, 0] + 100.0  # a relation the sampled (padded) record must keep
        return obs

    buf.start(padded_obs())
    t = np.zeros(2, dtype=np.int64)
    for _ in range(50):
        t += 1
        done = t == lengths
        action = np.zeros((2, A), np.float32)
        action[:, 0], action[:, 1] = t, -t
        buf.add(padded_obs(), action, t.astype(np.float32), done, padded_obs())
        t[done] = 0
    obs, action, reward, _ = buf.sample(256)
    assert obs.shape == (256, 4, 128) and action.shape == (256, 3, A)
    assert (obs[..., obs_dim:] == 0).all() and (action[..., action_dim:] == 0).all()
    assert torch.allclose(obs[..., 4], obs[..., 0] + 100.0)
    assert (action[..., 1] == -action[..., 0]).all() and (action[..., 0] == reward).all()

    state = buf.state_dict()
    restored = nm.EpisodeReplay(100, np.array([0, 1]), lengths, obs_dim, action_dim, 3, torch.device("cpu"))
    restored.load_state_dict(state)
    reset = padded_obs()  # a resume restarts the envs: the open episodes are dropped in both
    buf.start(reset)
    restored.start(reset)
    torch.manual_seed(3)
    a = buf.sample(64)
    torch.manual_seed(3)
    b = restored.sample(64)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    other = nm.EpisodeReplay(400, np.array([0, 1]), lengths, obs_dim, action_dim, 3, torch.device("cpu"))
    with pytest.raises(ValueError, match="layout"):
        other.load_state_dict(state)


FILES = ("step_8.pt", "latest.pt")


def test_step_checkpoint_is_a_small_fraction_of_latest(tmp_path):
    """At a fill of 21 DMC-sized envs and 500k transitions (1/20 of the default 10M) the periodic checkpoint,
    without the replay, is a small fraction of latest.pt; a tiny run's replay is smaller than the networks."""
    torch.manual_seed(0)
    lengths = np.full(21, 500)
    agent = nm.Agent(small_args(), fake_vec(21, (12,) * 21, 512), torch.device("cpu"))
    buf = nm.EpisodeReplay(500_000, np.arange(21), lengths, 78, 12, 3, torch.device("cpu"))
    buf.start(np.ones((21, 128), np.float32))
    fill_replay(buf, lengths, 4, num_envs=21)
    agent.update(*buf.sample(32))  # optimizer states exist, as in any checkpoint after the seeding phase
    buf.episodes[:] = buf.slots  # full rings (the contents do not change the sizes)
    counters = dict(
        global_step=8, num_updates=1, utd_tokens=0.0, wallclock=lambda: 0.0, train_scores=[], probe=None
    )
    counters |= dict(evaluations=1, wandb_id=None)
    run = SimpleNamespace(
        args=small_args(), tasks=["t"] * 21, dist=nm.SINGLE_PROCESS, agent=agent, buffer=buf, run_dir=tmp_path
    )
    nm.save(SimpleNamespace(**vars(run), **counters))  # what the training loop writes, here without the loop
    step_state, latest_state = (torch.load(tmp_path / "checkpoints" / f, weights_only=False) for f in FILES)
    step_bytes, latest_bytes = (os.path.getsize(tmp_path / "checkpoints" / f) for f in FILES)
    assert "buffer" not in step_state and "buffer" in latest_state
    assert latest_bytes - step_bytes >= buf.nbytes
    assert step_bytes < 0.2 * latest_bytes, (step_bytes, latest_bytes)


def test_replay_bytes_of_a_suite():
    """The sizing function in closed form: per env ceil(C / (n T)) + 1 episode slots of T + 1 float32 records."""
    lengths = np.array([500] * 20 + [1000])
    slots = -(-10_000_000 // (21 * lengths)) + 1
    assert (
        nm.replay_bytes(10_000_000, lengths, 78, 12) == int((slots * (lengths + 1)).sum()) * (78 + 12 + 1) * 4
    )
    assert nm.free_memory(torch.device("cpu")) > 0


class OneStepVec:
    """Two sub-envs whose episodes end after one step with fixed final infos (success 1 for both)."""

    task_names, task_ids, num_envs = ["cartpole-balance", "mw-reach"], np.array([0, 1]), 2

    def reset(self, seed=None):
        return np.zeros((2, 128), np.float32), {}

    def step(self, actions):
        final = {"episode_return": np.array([3.0, 4.0]), "score": np.array([0.3, 1.0]), "success": np.ones(2)}
        done = np.ones(2, dtype=bool)
        return np.zeros((2, 128), np.float32), np.zeros(2), done, ~done, {"final_info": final}


def test_evaluate_leaves_success_empty_without_a_success_notion():
    """info["success"] is a number for every task; eval rows keep it only where the task defines success."""
    agent = nm.Agent(small_args(), fake_vec(), torch.device("cpu"))
    rows = nm.evaluate(agent, OneStepVec(), 1, 0, 0, False)
    assert [r["task"] for r in rows] == OneStepVec.task_names
    assert rows[0]["success"] is None and nm.fmt(rows[0]["success"]) == ""  # dm_control: no success notion
    assert rows[1]["success"] == 1.0 and rows[1]["score"] == 1.0 and rows[1]["suite"] == "metaworld"


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    vec = fake_vec()
    agent = nm.Agent(small_args(), vec, torch.device("cpu"))
    agent.update(*fixed_batch())
    path = tmp_path / "ckpt.pt"
    nm.save_checkpoint(path, {"agent": agent.state_dict()})
    restored = nm.Agent(small_args(), vec, torch.device("cpu"))
    state = torch.load(path, weights_only=False)
    restored.load_state_dict(state["agent"])
    for a, b in zip(agent.model.state_dict().values(), restored.model.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(agent.scale, restored.scale)
    torch.manual_seed(1)
    m1 = agent.update(*fixed_batch(seed=1))
    torch.manual_seed(1)
    m2 = restored.update(*fixed_batch(seed=1))  # same optimizer state -> identical update
    assert torch.allclose(m1["total_loss"], m2["total_loss"]) and torch.allclose(
        m1["policy_loss"], m2["policy_loss"]
    )


@contextlib.contextmanager
def global_batch_noise(rows: slice, batch: int):
    """torch.randn_like (the policy's sampling noise, twice per update) drawn for the whole global batch from one
    fixed generator and sliced to `rows`: a rank's share of the batch then sees the noise the single-process update
    gives those rows, so the two updates can be compared to float tolerance."""
    original, generator = torch.randn_like, torch.Generator().manual_seed(123)

    def randn_like(x, **kwargs):
        return torch.randn((batch, *x.shape[1:]), generator=generator, dtype=x.dtype)[rows].to(x.device)

    torch.randn_like = randn_like
    try:
        yield
    finally:
        torch.randn_like = original


EQUIVALENCE_BATCH = 32


def equivalence_agent(dist):
    """The agent of the equivalence test: tau 0.5 so the running scale moves far in one update, and a random Q
    output layer (TD-MPC2 zero-initialises it, which makes every Q, and so the scale's percentiles, zero)."""
    torch.manual_seed(0)
    agent = nm.Agent(small_args(tau=0.5), fake_vec(), torch.device("cpu"), dist)
    torch.manual_seed(0)  # every rank, and the single process, the same Q head
    with torch.no_grad():
        torch.nn.init.normal_(agent.model.qs.weights[-1], std=0.1)
        agent.model.target_qs.load_state_dict(agent.model.qs.state_dict())
    torch.manual_seed(1 + dist.rank)  # each rank's own global RNG stream, as the script's seed + rank
    return agent


def agent_result(agent) -> dict:
    return {
        "model": {k: v.clone() for k, v in agent.model.state_dict().items()},
        "scale": agent.scale.clone(),
    }


def _ddp_update_worker(rank: int, store: str, out_dir: str):
    """One rank of the equivalence test: its half of the fixed global batch, one update through Agent.update."""
    import torch.distributed as torch_dist

    torch.set_num_threads(1)
    torch_dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=2)
    try:
        dist = nm.Dist(rank, 2, 0, torch_dist.group.WORLD)
        agent = equivalence_agent(dist)
        share = EQUIVALENCE_BATCH // 2
        rows = slice(rank * share, (rank + 1) * share)
        with global_batch_noise(rows, EQUIVALENCE_BATCH):
            agent.update(*[x[rows] for x in fixed_batch(EQUIVALENCE_BATCH)])
        torch.save(agent_result(agent), Path(out_dir) / f"rank{rank}.pt")
    finally:
        torch_dist.destroy_process_group()


def test_distributed_update_equals_single_process_update(tmp_path):
    """Two gloo ranks, each with half of one fixed global batch, make the single-process update of the whole batch:
    gradients averaged, the running scale from the percentiles of Q over the gathered batch, the ensemble members
    from the shared update generator. The ranks agree bit for bit."""
    import torch.multiprocessing as mp

    mp.spawn(_ddp_update_worker, args=(str(tmp_path / "store"), str(tmp_path)), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(2)]

    single = equivalence_agent(nm.SINGLE_PROCESS)
    single.update_rng = torch.Generator().manual_seed(single.args.seed)  # the members the ranks draw
    before = agent_result(single)["model"]
    rows = slice(0, EQUIVALENCE_BATCH)
    with global_batch_noise(rows, EQUIVALENCE_BATCH):
        single.update(*fixed_batch(EQUIVALENCE_BATCH))
    expected = agent_result(single)
    assert expected["scale"].item() > 1.1  # the scale moved: its percentiles are tested below
    assert any(not torch.equal(before[k], expected["model"][k]) for k in before)
    # Adam divides each gradient by its own root mean square: the last-bit difference between the ranks' all-reduced
    # sum and the single process's gradient of a near-zero entry moves that weight by a fraction of lr (3e-4), so
    # the weights compare at 1e-5 (1.2e-6 was seen on one machine at atol 1e-6), the running scale at 1e-6
    for got in ranks:
        assert torch.allclose(got["scale"], expected["scale"], atol=1e-6, rtol=1e-5), (got["scale"], expected)
        for k, v in expected["model"].items():
            assert torch.allclose(got["model"][k], v, atol=1e-5, rtol=1e-5), (
                k,
                (got["model"][k] - v).abs().max(),
            )
    assert torch.equal(ranks[0]["scale"], ranks[1]["scale"])
    assert all(torch.equal(v, ranks[1]["model"][k]) for k, v in ranks[0]["model"].items())


# ---------------------------------------------------------------------------------------------------------------
# Command-line runs
# ---------------------------------------------------------------------------------------------------------------

TINY = "--model-size small --num-samples 16 --num-elites 2 --num-pi-trajs 2 --iterations 1 --batch-size 32".split()
TINY += "--eval-episodes 1 --log-every 500".split()


def run_script(*argv, timeout=600, threads=1, **env_vars):
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": str(threads), **env_vars}
    return subprocess.run(
        [sys.executable, "newt_multitask.py", *argv],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("newt") / "run"
    tasks = ["cartpole-balance", "pendulum-swingup"]
    flags = (
        "--total-timesteps 2000 --learning-starts 1000 --utd 0.05 --eval-every 1000 --save-features".split()
    )
    res = run_script("--tasks", *tasks, *flags, "--probe-size", "64", "--run-dir", str(run_dir), *TINY)
    assert res.returncode == 0, res.stderr[-3000:]
    return run_dir, tasks, res


def test_smoke_two_tasks_with_planning(smoke_run):
    run_dir, tasks, res = smoke_run
    assert res.stdout.strip().splitlines()[-1].startswith("final: step=2000 avg_score=")
    rows = read_csv(run_dir / "eval.csv")
    assert [(int(r["step"]), r["task"]) for r in rows] == [(s, t) for s in (0, 1000, 2000) for t in tasks]
    assert all(r["suite"] == "dmcontrol" and r["success"] == "" and 0 <= float(r["score"]) <= 1 for r in rows)
    train = read_csv(run_dir / "train.csv")
    assert train and {"value_loss", "policy_loss", "q_mean"} <= set(train[0])
    assert any(r["value_loss"] for r in train)
    # representation metrics: repr.csv, a row per evaluation from the end of seeding (step 1000: 500-step episodes)
    assert not set(nm.REPR_METRICS) & set(train[0])
    repr_rows = read_csv(run_dir / "repr.csv")
    assert list(repr_rows[0]) == ["step", "wallclock_s", *nm.REPR_METRICS]
    assert [int(r["step"]) for r in repr_rows] == [1000, 2000]
    assert all(np.isfinite(float(r[k])) for r in repr_rows for k in nm.REPR_METRICS)
    assert all(
        1 <= float(r["srank_z"]) <= 128 and 0 <= float(r["dormant_tau0_critic"]) <= 1 for r in repr_rows
    )
    features = np.load(run_dir / "features.npz")
    assert features["z"].shape[0] == len(features["task_ids"]) == 2 * 64 and features["z"].dtype == np.float32
    assert features["task_ids"].dtype == np.int64 and set(features["task_ids"]) == {0, 1}
    assert list(features["task_names"]) == tasks
    assert torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=False)["probe"][0].shape[0] == 128
    config = json.loads((run_dir / "config.json").read_text())
    flags = config["args"]  # every flag, the defaults that depend on the tasks resolved
    assert flags["mpc"] and flags["num_samples"] == 16 and flags["horizon"] == 3 and "versions" in config
    assert flags["learning_starts"] == 1000 and flags["save_every"] == 5000 and config["tasks"] == tasks
    # MMBench's own task vectors by default, announced at start and recorded
    assert "mmbench task embedding (512-d)" in res.stdout
    assert flags["embedding"] == "mmbench" and config["embedding_dim"] == 512
    # the replay's size and device are printed; observations stored at the mixture's native size (cartpole 5,
    # pendulum 3), and episode-uniform sampling is the default
    buffer_bytes = nm.replay_bytes(2000, np.array([500, 500]), 5, 1)
    assert f"replay: 2,000 transitions, {buffer_bytes:,} bytes" in res.stdout and "on cpu" in res.stdout
    assert config["replay_bytes"] == buffer_bytes and flags["sampling"] == "episodes"
    # step_N.pt: networks, optimizers, scale, counters, RNG states and probe; latest.pt adds the replay
    latest, step = run_dir / "checkpoints" / "latest.pt", run_dir / "checkpoints" / "step_2000.pt"
    assert latest.exists() and step.exists()
    step_state, latest_state = (torch.load(f, weights_only=False) for f in (step, latest))
    assert "buffer" not in step_state and set(step_state) == set(latest_state) - {"buffer"}
    assert {"format", "args", "tasks", "world_size", "agent", "counters", "rng", "probe"} == set(step_state)
    print(f"checkpoint sizes: step_2000.pt {step.stat().st_size:,} B, latest.pt {latest.stat().st_size:,} B")
    # a tiny run's replay is small next to the networks (2,000 records of 7 floats), so the sizes are checked by
    # what each file holds: step_N.pt is the agent's state, probe and a few counters, latest.pt adds the replay
    agent_bytes = io.BytesIO()
    torch.save((step_state["agent"], step_state["probe"]), agent_bytes)
    assert step.stat().st_size < agent_bytes.tell() + 50_000
    replay_bytes = sum(x.nbytes for x in latest_state["buffer"].values() if isinstance(x, torch.Tensor))
    stored = [sum(r.file_size for r in zipfile.ZipFile(f).infolist()) for f in (latest, step)]  # no padding
    assert replay_bytes >= 4 * 7 * 2 * 1002 and stored[0] - stored[1] >= replay_bytes
    assert list(run_dir.glob("events.out.tfevents*"))


def test_resume_eval_only_and_finetune(smoke_run, tmp_path):
    run_dir, tasks, _ = smoke_run
    ckpt = str(run_dir / "checkpoints" / "latest.pt")
    step_ckpt = str(run_dir / "checkpoints" / "step_2000.pt")
    probe_before = torch.load(ckpt, weights_only=False)["probe"]
    res = run_script(
        "--tasks", *tasks, "--checkpoint", ckpt, "--total-timesteps", "2500", "--utd", "0.05", *TINY
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-1].startswith("final: step=2500")
    steps = [int(r["step"]) for r in read_csv(run_dir / "eval.csv")]
    assert steps[-2:] == [2500, 2500] and steps.count(0) == 2  # appended to the same CSV
    assert (run_dir / "checkpoints" / "step_2500.pt").exists()
    probe_after = torch.load(ckpt, weights_only=False)["probe"]
    assert all(torch.equal(a, b) for a, b in zip(probe_before, probe_after, strict=True))  # the probe is kept
    assert [int(r["step"]) for r in read_csv(run_dir / "repr.csv")][-1] == 2500

    res = run_script("--tasks", *tasks, "--checkpoint", ckpt, "--eval-only", "--no-mpc", *TINY)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-1].startswith("final: step=2500")
    eval_dir = tmp_path / "eval"  # from a step_N.pt (no replay) as well
    res = run_script(
        "--tasks",
        *tasks,
        "--checkpoint",
        step_ckpt,
        "--eval-only",
        "--no-mpc",
        "--run-dir",
        str(eval_dir),
        *TINY,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-1].startswith("final: step=2000")
    assert [r["task"] for r in read_csv(eval_dir / "eval.csv")] == tasks

    ft_dir = tmp_path / "ft"
    flags = "--tasks cartpole-swingup --finetune --total-timesteps 500 --learning-starts 500 --no-mpc".split()
    res = run_script(*flags, "--checkpoint", step_ckpt, "--run-dir", str(ft_dir), *TINY)
    assert res.returncode == 0, res.stderr[-3000:]
    assert [int(r["step"]) for r in read_csv(ft_dir / "eval.csv")] == [0, 500]

    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    older = tmp_path / "older.pt"  # as written by an earlier layout of the checkpoints
    state = torch.load(ckpt, weights_only=False)
    del state["format"]
    torch.save(state, older)
    other_dim = tmp_path / "other_dim.pt"  # same encoder name, vectors of another size (384 instead of 512)
    state = torch.load(ckpt, weights_only=False)
    state["agent"]["model"]["encoder.0.0.weight"] = state["agent"]["model"]["encoder.0.0.weight"][:, :-128]
    torch.save(state, other_dim)
    bad_resumes = [
        (
            ["--tasks", *tasks, "--checkpoint", ckpt, *TINY, "--embedding", "onehot"],
            "checkpoint was made with --embedding mmbench, this run has onehot; pass --embedding mmbench",
        ),
        (["--tasks", *tasks, "--checkpoint", str(other_dim), *TINY], "size mismatch for encoder.0.0.weight"),
        (["--tasks", *tasks, "--checkpoint", step_ckpt, *TINY], "latest.pt"),  # resume needs the replay
        (["--tasks", "walker-walk", "--checkpoint", ckpt, *TINY], "tasks"),  # other tasks
        (["--tasks", *tasks, "--checkpoint", ckpt, *TINY, "--model-size", "base"], "--model-size small"),
        (["--tasks", *tasks, "--checkpoint", str(junk), *TINY], "not a newt_multitask checkpoint"),
        (["--tasks", *tasks, "--checkpoint", str(older), *TINY], "older newt_multitask.py; start a new run"),
    ]
    for argv, needle in bad_resumes:
        res = run_script(*argv)
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and needle in res.stderr, (
            res.stderr
        )


def run_torchrun(*argv, timeout=600):
    """Two CPU processes under torchrun (gloo), one thread each."""
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    return subprocess.run(
        [*torchrun, "newt_multitask.py", "--device", "cpu", *argv],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


# planning off (MPPI dominates a CPU run); two evaluations (0 and 1000) and a save at 500
TORCHRUN = ["--utd", "0.05", "--eval-every", "1000", "--save-every", "500", "--no-mpc", *TINY]


@pytest.fixture(scope="module")
def torchrun_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("newt_ddp") / "run"
    tasks = ["cartpole-balance", "pendulum-swingup"]
    flags = "--total-timesteps 1000 --learning-starts 200 --save-features --probe-size 32".split()
    res = run_torchrun("--tasks", *tasks, *flags, "--run-dir", str(run_dir), *TORCHRUN)
    assert res.returncode == 0, res.stderr[-3000:]
    return run_dir, tasks, res


def assert_bit_equal(a, b, where="agent"):
    """Nested state dicts (tensors, numbers, lists) equal bit for bit."""
    if isinstance(a, torch.Tensor):
        bits = [x.detach().cpu().contiguous().reshape(-1).view(torch.uint8) for x in (a, b)]
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(*bits), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_bit_equal(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_bit_equal(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def test_torchrun_two_processes(torchrun_run):
    """Each rank steps one task with its own replay; rank 0 alone writes the run's files (every task's eval rows,
    the gathered probe), each rank its own latest file (its replay and RNG states); the ranks end with
    bit-identical agents (networks, optimizers, scale, update generator)."""
    run_dir, tasks, res = torchrun_run
    lines = res.stdout.strip().splitlines()
    assert lines[-1].startswith("final: step=1000 avg_score=")
    assert sum(line.startswith("newt: ") for line in lines) == 1  # the other rank prints nothing
    assert "newt: 2 tasks, 2 envs in 2 processes" in res.stdout
    assert "replay: 500 of 1,000 transitions on rank 0" in res.stdout
    rows = read_csv(run_dir / "eval.csv")
    assert [(int(r["step"]), r["task"]) for r in rows] == [(s, t) for s in (0, 1000) for t in tasks]
    config = json.loads((run_dir / "config.json").read_text())
    assert config["world_size"] == 2 and config["args"]["learning_starts"] == 200
    train = read_csv(run_dir / "train.csv")
    assert any(r["value_loss"] for r in train) and [
        int(r["step"]) for r in read_csv(run_dir / "repr.csv")
    ] == [1000]
    files = sorted(f.name for f in run_dir.iterdir() if not f.name.startswith("events.out"))
    assert files == ["checkpoints", "config.json", "eval.csv", "features.npz", "repr.csv", "train.csv"]
    assert len(list(run_dir.glob("events.out*"))) == 1
    checkpoints = sorted(f.name for f in (run_dir / "checkpoints").iterdir())
    assert checkpoints == ["latest.pt", "latest.rank1.pt", "step_1000.pt", "step_500.pt"]
    features = np.load(run_dir / "features.npz")
    assert features["task_ids"].tolist() == [0] * 32 + [1] * 32  # both ranks' tasks, in task order
    latest, latest1, step = (
        torch.load(run_dir / "checkpoints" / f, weights_only=False)
        for f in ("latest.pt", "latest.rank1.pt", "step_1000.pt")
    )
    assert latest["world_size"] == latest1["world_size"] == step["world_size"] == 2 and "buffer" not in step
    assert latest["counters"]["global_step"] == latest1["counters"]["global_step"] == 1000
    assert [f["buffer"]["layout"]["T"] for f in (latest, latest1)] == [[500], [500]]  # one env per rank
    assert latest["probe"][0].shape[0] == 64 and latest1["probe"][0].shape[0] == 32  # gathered / its own
    assert "update_rng" in latest["agent"]
    assert_bit_equal(latest["agent"], latest1["agent"])
    assert_bit_equal(latest["agent"], step["agent"])
    assert not torch.equal(latest["rng"]["torch"], latest1["rng"]["torch"])  # each rank draws its own numbers


def main_error(argv, capsys) -> str:
    """The one line nm.main(argv) prints on stderr before it exits 2."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        nm.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_torchrun_resume_and_single_process_use(torchrun_run, tmp_path, capsys, monkeypatch):
    """Resume under two processes appends to the same files. Refused in one line, in this process, before any env
    is built or any process group joined: a single-process resume of the distributed latest.pt (naming its world
    size), and rank 1 of 2 whose latest.rank1.pt is missing or of another save. --eval-only from the step_N.pt
    works in a single process."""
    run_dir, tasks, _ = torchrun_run
    ckpt = run_dir / "checkpoints" / "latest.pt"
    res = run_torchrun("--tasks", *tasks, "--checkpoint", str(ckpt), "--total-timesteps", "1100", *TORCHRUN)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-1].startswith("final: step=1100")
    assert [int(r["step"]) for r in read_csv(run_dir / "eval.csv")] == [0, 0, 1000, 1000, 1100, 1100]
    assert torch.load(ckpt, weights_only=False)["counters"]["global_step"] == 1100

    def resume_from(path):
        flags = ["--checkpoint", str(path), "--total-timesteps", "2000", "--device", "cpu"]
        return ["--tasks", *tasks, *flags, *TORCHRUN]

    assert re.search("world size 2 .* --nproc-per-node 2", main_error(resume_from(ckpt), capsys))
    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copy(ckpt, lone / "latest.pt")
    with monkeypatch.context() as mp:
        for name, value in (("WORLD_SIZE", "2"), ("RANK", "1"), ("LOCAL_RANK", "1")):
            mp.setenv(name, value)
        mp.setattr(nm.envs, "make_multitask_env", lambda *a, **k: pytest.fail("an env was built"))
        assert "latest.rank1.pt' does not exist" in main_error(resume_from(lone / "latest.pt"), capsys)
        other = torch.load(ckpt.with_name("latest.rank1.pt"), weights_only=False)
        other["counters"]["global_step"] = 500  # as if left from an earlier save
        torch.save(other, lone / "latest.rank1.pt")
        assert "is of step 500" in main_error(resume_from(lone / "latest.pt"), capsys)

    eval_dir = tmp_path / "eval"
    step_ckpt = str(run_dir / "checkpoints" / "step_1000.pt")
    capsys.readouterr()
    nm.main(
        ["--tasks", *tasks, "--checkpoint", step_ckpt, "--eval-only", "--run-dir", str(eval_dir), *TORCHRUN]
    )
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("final: step=1000")
    assert [r["task"] for r in read_csv(eval_dir / "eval.csv")] == tasks


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--totl-timesteps", "5"], "did you mean --total-timesteps?"),  # refused before tyro parses
        (["--checkpoint", "/nonexistent.pt"], "nonexistent"),  # refused by setup
    ],
)
def test_bad_inputs_exit_2(argv, needle):
    """One line on stderr, exit 2, also in an ASCII terminal 40 columns wide (tyro's help box never shows)."""
    res = run_script(*argv, timeout=120, PYTHON_TYRO_UTF8_BOXES="False", COLUMNS="40")
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert needle in res.stderr


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--model-size", "huge"], "invalid --model-size 'huge'; valid: small, base, large, xlarge"),
        (["--embedding", "clap"], "invalid --embedding 'clap'; valid: mmbench, minilm, clip, onehot"),
        (["--sampling=uniform"], "invalid --sampling 'uniform'; valid: episodes, windows"),
        (
            ["--tasks", "cartpole-balance", "--num-sample", "8"],
            "unknown flag --num-sample; did you mean --num-samples?",
        ),
        (["--no-mcp"], "unknown flag --no-mcp; did you mean --no-mpc?"),
        (["--batch-size", "many"], "--batch-size takes an integer, got 'many'"),
        (["--tau", "1e-2x"], "--tau takes a number, got '1e-2x'"),
        (["--learning-starts", "soon"], "--learning-starts takes an integer, got 'soon'"),
    ],
)
def test_command_line_errors_are_one_line(argv, needle, monkeypatch, capsys):
    """An unknown flag (with tyro's "did you mean"), a bad choice or a number that does not parse: one line, exit 2,
    whatever the terminal (ASCII boxes, 40 columns)."""
    monkeypatch.setenv("PYTHON_TYRO_UTF8_BOXES", "False")
    monkeypatch.setenv("COLUMNS", "40")
    monkeypatch.setattr(sys, "argv", ["newt_multitask.py", *argv])
    with pytest.raises(SystemExit) as exit_info:
        nm.parse_args()  # the command line as `python newt_multitask.py ...` passes it
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and needle in err[0], err


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--tasks", "walker-wlak"], "walker-walk"),
        (["--suite", "nosuchsuite"], "dmcontrol"),
        (["--total-timesteps", "-5"], "--total-timesteps must be >= 0, got -5"),
        (["--constrained-final", "-1"], "--constrained-final must be >= 0"),
        (["--tau", "1.5"], "--tau must be in [0, 1]"),
        # 10^12 transitions (~364 TB) cannot fit: refused before any env is built
        (
            [
                "--tasks",
                "cartpole-balance",
                "--total-timesteps",
                "1" + "0" * 12,
                "--buffer-size",
                "1" + "0" * 12,
            ],
            "lower --buffer-size",
        ),
    ],
)
def test_bad_values_exit_2_before_any_env(argv, needle, monkeypatch, capsys):
    """main() prints one line and exits 2 before building envs."""
    monkeypatch.setattr(nm.envs, "make_multitask_env", lambda *a, **k: pytest.fail("an env was built"))
    assert needle in main_error(argv, capsys)


def one_line_error(res, needle):
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and needle in lines[0] and "Traceback" not in res.stderr, (
        res.stderr[-3000:]
    )


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_device_cuda_without_cuda_is_one_line(capsys):
    assert "valid: auto, cpu" in main_error(["--tasks", "cartpole-balance", "--device", "cuda"], capsys)


def test_clip_without_weights_is_one_line():
    """As a new user without the CLIP weights would try it. HF_HUB_OFFLINE only spares the test the minute of
    download retries huggingface_hub makes when there is no network (their messages are dropped either way)."""
    hub = pytest.importorskip("huggingface_hub")
    if isinstance(hub.try_to_load_from_cache(nm.envs.CLIP_MODEL, "config.json"), str):
        pytest.skip("the CLIP weights are in the local Hugging Face cache")
    res = run_script("--tasks", "cartpole-balance", "--embedding", "clip", timeout=300, HF_HUB_OFFLINE="1")
    one_line_error(res, "--embedding minilm")


@pytest.mark.slow
def test_learns_cartpole_balance(tmp_path):
    """Learning check (CPU, ~50 min): cartpole-balance, small model, Newt's planner (512 x 6), 20k env steps.

    utd 0.5 and batch 128 so that 20k steps of one env get enough updates on a CPU (the preset's 0.075 gives
    ~1,100); constrained planning off, since single-task learning from scratch needs the planner's own exploration
    (Newt starts it at the policy prior; with it on, a lighter-planner run scored 0.49 after 10k steps, the
    policy's log-std having fallen to ~-5).
    """
    flags = "--tasks cartpole-balance --model-size small --total-timesteps 20000 --utd 0.5 --batch-size 128".split()
    flags += ["--no-constrained-planning", "--eval-every", "5000", "--run-dir", str(tmp_path / "run")]
    res = run_script(*flags, timeout=3 * 3600, threads=2)
    assert res.returncode == 0, res.stderr[-3000:]
    score = float(res.stdout.strip().splitlines()[-1].split("avg_score=")[1])
    print(f"cartpole-balance score after 20k steps: {score:.3f}")
    assert score >= 0.7


# ---------------------------------------------------------------------------------------------------------------
# Pixels (--obs rgb) and --capture-video: a tiny random DINOv2 (envs.make_tiny_dinov2) through --vision-model
# ---------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_dinov2(tmp_path_factory):
    return nm.envs.make_tiny_dinov2(tmp_path_factory.mktemp("tiny_dinov2"))  # 224 x 224 frames, 32-d CLS


def test_observations_reach_the_device_with_the_true_last_ones():
    """What the loop stores: the next observations on the device and, where an episode ended, the finished
    episode's last observation instead (state: numpy rows uploaded as a copy; --obs rgb: the env's tensors, passed
    through, [state, stacked features] in both)."""
    rng = np.random.default_rng(0)
    obs, final_obs = rng.normal(size=(2, 2, 128 + 64)).astype(np.float32)
    done = np.array([False, True])
    upload = nm.HostToDevice("cpu")
    state = obs[:, :128].copy()
    nxt, last = nm.observe(upload, state, {"final_obs": final_obs[:, :128]}, done)
    state[:] = 0  # the env may reuse its array: the uploaded rows are a copy
    torch.testing.assert_close(nxt, torch.as_tensor(obs[:, :128]))
    torch.testing.assert_close(last, torch.as_tensor(np.where(done[:, None], final_obs, obs)[:, :128]))
    rgb, rgb_final = torch.as_tensor(obs), torch.as_tensor(final_obs)
    nxt, last = nm.observe(upload, rgb, {"final_obs": rgb_final}, done)
    assert nxt is rgb and torch.equal(last[0], rgb[0]) and torch.equal(last[1], rgb_final[1])
    nxt, last = nm.observe(upload, rgb, {}, np.zeros(2, bool))  # no episode ended: no final_obs in infos
    assert nxt is rgb and last is rgb


def test_replay_stores_features_after_the_native_state():
    lengths, obs_dim, action_dim, feature_dim = np.array([5, 8]), 3, 2, 6
    buf = nm.EpisodeReplay(
        100, np.array([0, 1]), lengths, obs_dim, action_dim, 2, torch.device("cpu"), feature_dim=feature_dim
    )
    assert buf.obs.shape[1] == obs_dim + feature_dim
    assert buf.nbytes == nm.replay_bytes(100, lengths, obs_dim + feature_dim, action_dim)
    assert buf._layout()["dims"] == [obs_dim, action_dim, feature_dim]

    def full(value):  # [padded state, features] as an --obs rgb env gives them
        x = torch.zeros(2, 128 + feature_dim)
        x[:, :obs_dim], x[:, 128:] = value, -value
        return x

    buf.start(full(1.0))
    for t in range(4):
        buf.add(full(t + 2.0), np.zeros((2, A), np.float32), np.zeros(2), np.zeros(2, bool), full(0.0))
    obs = buf.sample(16)[0]
    assert obs.shape == (16, 3, 128 + feature_dim)
    assert (obs[..., obs_dim:128] == 0).all() and torch.equal(
        obs[..., :obs_dim].mean(-1), -obs[..., 128:].mean(-1)
    )
    assert (obs[..., 0] >= 1).all()


@pytest.fixture(scope="module")
def rgb_run(tiny_dinov2, tmp_path_factory):
    """An --obs rgb run in this process (no interpreter start-up): mujoco-reacher (50-step episodes, fast
    rendering), tiny planning, evaluations at 0, 100, 200 and videos at every second one (0 and 200)."""
    run_dir = tmp_path_factory.mktemp("newt_rgb") / "run"
    encoders = []
    load = nm.envs.VisionEncoder
    out = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
        mp.setattr(nm.envs, "VisionEncoder", lambda *a, **k: encoders.append(load(*a, **k)) or encoders[-1])
        flags = (
            "--obs rgb --tasks mujoco-reacher --total-timesteps 200 --learning-starts 100 --utd 0.1".split()
        )
        flags += "--eval-every 100 --capture-video --video-every 2".split()
        nm.main(
            [
                *flags,
                "--vision-model",
                str(tiny_dinov2),
                "--run-dir",
                str(run_dir),
                *TINY,
                "--log-every",
                "100",
            ]
        )
    return run_dir, out.getvalue(), encoders[0]


def test_rgb_smoke_run(rgb_run, tiny_dinov2, capsys):
    run_dir, stdout, encoder = rgb_run
    assert stdout.strip().splitlines()[-1].startswith("final: step=200 avg_score=")
    assert f"observations: state + 1 x 32-d CLS features of {tiny_dinov2}" in stdout
    # reacher: 11 state floats + 32 feature floats, 2 action dims, 1 reward -> 46 floats per transition
    assert "43 floats per observation" in stdout
    rows = read_csv(run_dir / "eval.csv")
    assert [int(r["step"]) for r in rows] == [0, 100, 200] and all(0 <= float(r["score"]) <= 1 for r in rows)
    assert any(r["value_loss"] for r in read_csv(run_dir / "train.csv"))  # updates happened
    config = json.loads((run_dir / "config.json").read_text())
    assert config["args"]["obs"] == "rgb" and config["vision"]["name"] == str(tiny_dinov2)
    assert config["vision"]["feature_dim"] == 32 and config["vision"]["params"] == encoder.num_parameters > 0
    assert config["replay_bytes"] == nm.replay_bytes(200, np.array([50]), 43, 2)  # 184 bytes per transition
    # the replay stores features, not pixels
    latest = torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=False)
    assert latest["buffer"]["obs"].shape[1] == 43 and latest["buffer"]["layout"]["dims"] == [11, 2, 32]
    assert latest["agent"]["model"]["encoder.0.0.weight"].shape[1] == 128 + 32 + 512  # [s, f, e]
    # the frozen encoder's weights are those of the folder after the updates
    fresh = nm.envs.VisionEncoder(str(tiny_dinov2), device="cpu")
    for a, b in zip(encoder.model.parameters(), fresh.model.parameters(), strict=True):
        assert not a.requires_grad and torch.equal(a, b)
    # --video-every 2: the first and third evaluations; 50 frames (the reset frame first, the final state not)
    import imageio

    videos = sorted(p.name for p in (run_dir / "videos" / "mujoco-reacher").iterdir())
    assert videos == ["step_0.mp4", "step_200.mp4"]
    frames = np.stack(
        imageio.mimread(str(run_dir / "videos" / "mujoco-reacher" / "step_200.mp4"), format="FFMPEG")
    )
    assert frames.shape == (50, 224, 224, 3) and frames.std() > 0
    # a checkpoint of an rgb run refuses a state run (one line, before any env)
    argv = ["--tasks", "mujoco-reacher", "--checkpoint", str(run_dir / "checkpoints" / "latest.pt"), *TINY]
    assert "checkpoint was made with --obs rgb, this run has state; pass --obs rgb" in main_error(
        argv, capsys
    )


def test_capture_video_of_a_state_run(tmp_path, capsys):
    """One MP4 per task (rendered on demand during the recorded episode only), the episode's length in frames."""
    import imageio

    run_dir = tmp_path / "run"
    tasks = ["--tasks", "mujoco-reacher", "pygame-landing"]
    nm.main(
        [*tasks, "--total-timesteps", "0", "--no-mpc", "--capture-video", "--run-dir", str(run_dir), *TINY]
    )
    out = capsys.readouterr().out
    assert out.strip().splitlines()[-1].startswith("final: step=0")
    assert ("TensorBoard's add_video needs moviepy" in out) != nm.tensorboard_video_available()
    assert "image features" not in out and "observations:" not in out
    for task, length in [("mujoco-reacher", 50), ("pygame-landing", 200)]:
        assert [p.name for p in (run_dir / "videos" / task).iterdir()] == ["step_0.mp4"]
        frames = np.stack(imageio.mimread(str(run_dir / "videos" / task / "step_0.mp4"), format="FFMPEG"))
        assert frames.shape == (length, 224, 224, 3)
    assert json.loads((run_dir / "config.json").read_text())["vision"] is None
    if nm.tensorboard_video_available():  # the same episode as a TensorBoard video (a GIF image summary)
        from tensorboard.backend.event_processing import event_accumulator

        events = event_accumulator.EventAccumulator(str(run_dir), size_guidance={"images": 0})
        events.Reload()
        assert {"videos/mujoco-reacher", "videos/pygame-landing"} <= set(events.Tags()["images"])


def test_missing_vision_weights_exit_2_before_training(tmp_path):
    run_dir = tmp_path / "run"
    flags = ["--tasks", "mujoco-reacher", "--obs", "rgb", "--vision-model", str(tmp_path / "no-dinov2")]
    res = run_script(*flags, "--run-dir", str(run_dir), timeout=300, HF_HUB_OFFLINE="1")
    one_line_error(res, "hf download")
    assert not run_dir.exists()


# ---------------------------------------------------------------------------------------------------------------
# GPU fast path: --compile (the whole update), --cudagraphs, --bf16, pinned observation transfer
# ---------------------------------------------------------------------------------------------------------------

TINY_SIZE = dict(enc_dim=16, mlp_dim=32, latent_dim=32, num_enc_layers=2, num_q=3)  # patched in as "small"


def fast_path_agent(device="cpu", **kw):
    """One task, the widths the caller patched in, and a random Q head (TD-MPC2's zero head makes every Q, and so
    the running scale's percentiles, zero; at these widths std 0.5 spreads Q(z_0) over more than 1): the same start
    for every mode."""
    torch.manual_seed(0)
    agent = nm.Agent(small_args(tau=0.5, **kw), fake_vec(num_tasks=1, action_dims=(2,)), torch.device(device))
    with torch.no_grad():
        torch.nn.init.normal_(agent.model.qs.weights[-1], std=0.5)
        agent.model.target_qs.load_state_dict(agent.model.qs.state_dict())
    return agent


def run_updates(agent, calls: int, num_batches: int = 3) -> list[dict[str, float]]:
    """`calls` updates cycling over the same fixed batches, from one RNG state; every logged metric of each."""
    batches = [[x.to(agent.device) for x in fixed_batch(num_tasks=1, seed=s)] for s in range(num_batches)]
    torch.manual_seed(1)
    return [{k: v.item() for k, v in agent.update(*batches[i % num_batches]).items()} for i in range(calls)]


def assert_same_updates(got, expected, got_agent, expected_agent, rel, atol):
    for i, (g, e) in enumerate(zip(got, expected, strict=True)):
        assert set(g) == set(nm.TRAIN_METRICS)
        assert g == pytest.approx(e, rel=rel, abs=1e-6), f"update {i}"
    for (name, a), b in zip(
        got_agent.model.state_dict().items(), expected_agent.model.state_dict().values(), strict=True
    ):
        assert torch.allclose(a, b, rtol=0, atol=atol), name
    assert torch.allclose(got_agent.scale, expected_agent.scale, rtol=rel)


@pytest.mark.parametrize("backend", ["aot_eager", pytest.param("inductor", marks=pytest.mark.slow)])
def test_compiled_update_matches_eager(backend, monkeypatch):
    """--compile compiles the whole update (losses, backward passes, Adam steps, target EMA, running scale): on fixed
    batches it logs the eager update's losses and ends at its weights (inductor drawing random numbers as eager).
    aot_eager traces what inductor compiles (dynamo's graphs and breaks, AOTAutograd's forward and backward) and
    runs it with eager kernels, in seconds; inductor's C++ build of the same graphs takes minutes on 2 cores."""
    import torch._inductor.config

    monkeypatch.setitem(nm.MODEL_SIZES, "small", TINY_SIZE)
    monkeypatch.setattr(torch, "compile", functools.partial(torch.compile, backend=backend))
    eager, compiled = fast_path_agent(), fast_path_agent(compile=True)
    try:
        with torch._inductor.config.patch(fallback_random=True):
            expected, got = run_updates(eager, 3), run_updates(compiled, 3)
    finally:
        torch._dynamo.reset()
    assert expected[-1]["pi_scale"] > 1.05  # the running scale moved
    assert_same_updates(got, expected, compiled, eager, rel=1e-4, atol=1e-4)


def state_tensors(agent) -> dict[str, torch.Tensor]:
    """Every tensor an update changes: parameters (target ensemble included), buffers, Adam's state, the scale."""
    named = {f"model.{k}": v for k, v in agent.model.named_parameters()}
    named.update({f"buffer.{k}": v for k, v in agent.model.named_buffers()})
    for label, optim in (("model_optim", agent.model_optim), ("pi_optim", agent.pi_optim)):
        for i, p in enumerate(p for group in optim.param_groups for p in group["params"]):
            named.update({f"{label}.{i}.{k}": v for k, v in optim.state[p].items()})
    named["scale"] = agent.scale
    return named


def test_update_changes_its_state_in_place():
    """What a CUDA graph needs of the update: after the first step (which creates Adam's state) every state tensor
    keeps its storage (a rebinding such as `self.scale = new` gives a new one) while its values move."""
    agent = equivalence_agent(nm.SINGLE_PROCESS)
    batch = fixed_batch()
    agent.update(*batch)
    before = {k: (v.data_ptr(), v.clone()) for k, v in state_tensors(agent).items()}
    for _ in range(2):
        agent.update(*batch)
    after = state_tensors(agent)
    assert after.keys() == before.keys()
    assert [k for k, v in after.items() if v.data_ptr() != before[k][0]] == []
    moved = {k for k, v in after.items() if not torch.equal(v, before[k][1])}
    assert {"scale", "model.target_qs.weights.0", "model.pi_net.0.0.weight", "pi_optim.0.exp_avg"} <= moved
    # the target EMA runs without autograd: the targets stay leaves that need no gradient
    assert all(p.is_leaf and not p.requires_grad for p in agent.model.target_qs.parameters())


def test_loaded_optimizer_takes_this_runs_capturable():
    """A checkpoint written under --cudagraphs (capturable Adam) loads into a run without it, and back."""
    agent = nm.Agent(small_args(), fake_vec(), torch.device("cpu"))
    agent.update(*fixed_batch())
    state = agent.state_dict()
    for group in state["model_optim"]["param_groups"]:
        group["capturable"] = True
    restored = nm.Agent(small_args(), fake_vec(), torch.device("cpu"))
    restored.load_state_dict(state)
    assert not any(g["capturable"] for g in restored.model_optim.param_groups)
    steps = [s["step"] for s in restored.model_optim.state.values()]
    assert steps and all(s.device.type == "cpu" and s.dtype == torch.float32 for s in steps)
    restored.update(*fixed_batch())


def test_cudagraphs_without_cuda_or_under_torchrun_is_one_line(monkeypatch, capsys):
    message = "--cudagraphs needs CUDA (this run's device is cpu); on CPU use --compile"
    assert message in main_error(["--tasks", "cartpole-balance", "--cudagraphs", "--device", "cpu"], capsys)
    # under torchrun (its environment, rank 0 of 2): refused before any env is built or any group joined
    monkeypatch.setattr(nm.envs, "make_multitask_env", lambda *a, **k: pytest.fail("an env was built"))
    for name, value in (("WORLD_SIZE", "2"), ("RANK", "0"), ("LOCAL_RANK", "0")):
        monkeypatch.setenv(name, value)
    argv = ["--tasks", "cartpole-balance", "--cudagraphs", "--device", "cpu"]
    assert "--cudagraphs runs in one process; under torchrun use --compile" in main_error(argv, capsys)


def test_bf16_update_and_planning_keep_float32_state():
    """--bf16 autocasts the forwards only: the weights, their gradients and Adam's moments stay float32, the losses
    are finite and planning returns float32 actions with the padded dims zeroed."""
    torch.manual_seed(0)
    agent = nm.Agent(small_args(bf16=True), fake_vec(), torch.device("cpu"))
    metrics = agent.update(*fixed_batch())
    assert all(torch.isfinite(v) for v in metrics.values())
    params = list(agent.model.parameters())
    assert all(p.dtype == torch.float32 for p in params) and agent.scale.dtype == torch.float32
    assert all(
        p.grad.dtype == torch.float32 for p in agent.pi_params + agent.model_params if p.grad is not None
    )
    assert all(v.dtype == torch.float32 for s in agent.model_optim.state.values() for v in s.values())
    masks = torch.as_tensor(fake_vec().action_masks)
    prev, first = torch.zeros(2, 3, A), torch.zeros(2, dtype=torch.bool)
    for use_plan in (True, False):
        action, mean = agent.act(
            torch.randn(2, 128), torch.arange(2), prev, first, torch.tensor(1.0), True, use_plan
        )
        assert action.dtype == mean.dtype == torch.float32 and (action * (1 - masks)).abs().max() == 0


@pytest.mark.slow  # end to end; the in-process bf16 test covers the update and acting
def test_bf16_smoke_run(tmp_path):
    """--bf16 (with a lower --matmul-precision) end to end on the CPU, acting from the policy prior (bf16 autocast is
    several times slower than float32 on a CPU without bf16 units; planning under it is tested above)."""
    run_dir = tmp_path / "run"
    flags = "--tasks cartpole-balance --total-timesteps 400 --learning-starts 200 --utd 0.05 --eval-every 0".split()
    flags += "--no-mpc --bf16 --matmul-precision medium".split()
    res = run_script(*TINY, *flags, "--log-every", "300", "--run-dir", str(run_dir))
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-1].startswith("final: step=400 avg_score=")
    rows = [r for r in read_csv(run_dir / "train.csv") if r["value_loss"]]
    assert rows and all(np.isfinite(float(rows[-1][k])) for k in nm.TRAIN_METRICS)
    flags = json.loads((run_dir / "config.json").read_text())["args"]
    assert flags["bf16"] and flags["matmul_precision"] == "medium" and not flags["cudagraphs"]


@pytest.mark.gpu
def test_cuda_fast_path_matches_eager(monkeypatch):
    """eager, --compile, --cudagraphs and both give the same losses and weights over 7 updates: 3 warm-up calls,
    the capture (replayed at once) and 3 replays, so the graphs' own updates are compared."""
    import torch._inductor.config

    monkeypatch.setitem(nm.MODEL_SIZES, "small", TINY_SIZE)
    monkeypatch.setattr(torch.backends.cuda.matmul, "allow_tf32", False)
    calls = 7
    eager = fast_path_agent("cuda")
    expected = run_updates(eager, calls)
    try:  # config.patch, not monkeypatch: undoing a monkeypatch of inductor's config deletes the option
        with torch._inductor.config.patch(fallback_random=True):
            for flags in ({"compile": True}, {"cudagraphs": True}, {"compile": True, "cudagraphs": True}):
                agent = fast_path_agent("cuda", **flags)
                got = run_updates(agent, calls)
                if flags.get("cudagraphs"):
                    assert len(agent._update.graphs) == 1  # captured and replayed
                assert_same_updates(got, expected, agent, eager, rel=1e-3, atol=1e-4)
    finally:
        torch._dynamo.reset()


@pytest.mark.gpu
@pytest.mark.parametrize("compile_flag", [False, True])
def test_cuda_graphs_replay_without_host_syncs(compile_flag, monkeypatch):
    """After warm-up and capture, sampling, updates and both kinds of acting (planning, the policy prior) make no host
    sync, the planner mean (a graph output) is fed back each step, and the update's metrics (graph outputs too) stay
    those of the last update while acting replays its graphs: each graph has a memory pool of its own."""
    monkeypatch.setitem(nm.MODEL_SIZES, "small", TINY_SIZE)
    device = torch.device("cuda")
    agent = fast_path_agent("cuda", compile=compile_flag, cudagraphs=True)
    buf = nm.EpisodeReplay(200, np.array([0, 0]), np.array([10]), 128, A, 3, device)
    buf.start(np.zeros((2, 128), np.float32))
    fill_replay(buf, np.array([10, 10]), 40)
    obs, task = torch.randn(2, 128, device=device), torch.zeros(2, dtype=torch.long, device=device)
    prev_mean = torch.zeros(2, 3, A, device=device)
    is_first, pi_weight = torch.zeros(2, dtype=torch.bool, device=device), torch.tensor(1.0, device=device)

    def step(prev_mean):
        metrics = agent.update(*buf.sample(32))
        kept = {k: v.clone() for k, v in metrics.items()}
        action, prev_mean = agent.act(obs, task, prev_mean, is_first, pi_weight, True, True)
        policy_action, _ = agent.act(obs, task, prev_mean, is_first, pi_weight, False, False)
        return metrics, kept, action, policy_action, prev_mean

    try:
        for _ in range(4):  # 3 warm-up calls and the capture of every graph
            step(prev_mean)
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
        for _ in range(3):
            metrics, kept, action, policy_action, prev_mean = step(prev_mean)
    finally:
        torch.cuda.set_sync_debug_mode(0)
        torch._dynamo.reset()
    assert len(agent._update.graphs) == 1 and len(agent._act.graphs) == 2
    assert all(torch.isfinite(v) for v in metrics.values())
    assert action.shape == policy_action.shape == (2, A) and action.abs().max() <= 1
    assert all(torch.equal(metrics[k], kept[k]) for k in metrics)  # acting overwrote none of them
    assert prev_mean.data_ptr() in {t.data_ptr() for _, _, out in agent._act.graphs.values() for t in out}


@pytest.mark.gpu
def test_cuda_host_to_device_reuses_one_pinned_buffer():
    upload = nm.HostToDevice("cuda")
    arrays = [np.random.default_rng(i).normal(size=(5 - i, 7)).astype(np.float32) for i in range(3)]
    first = upload(arrays[0])
    buffer = upload.pinned.data_ptr()
    out = [first] + [upload(a) for a in arrays[1:]]  # each rewrite waits for the previous copy
    assert upload.pinned.is_pinned() and upload.pinned.data_ptr() == buffer
    for a, o in zip(arrays, out, strict=True):
        assert o.device.type == "cuda" and torch.equal(o.cpu(), torch.from_numpy(a))


@pytest.mark.gpu
@pytest.mark.parametrize(
    "flags", [["--compile", "--cudagraphs"], ["--cudagraphs", "--bf16", "--matmul-precision", "high"]]
)
def test_cuda_graphs_end_to_end(tmp_path, flags):
    budget = "--total-timesteps 1500 --learning-starts 500 --utd 0.05 --eval-every 0".split()
    res = run_script(
        "--tasks",
        "cartpole-balance",
        "--device",
        "cuda",
        *flags,
        *budget,
        *TINY,
        "--run-dir",
        str(tmp_path / "run"),
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-1].startswith("final: step=1500 avg_score=")
    rows = [r for r in read_csv(tmp_path / "run" / "train.csv") if r["value_loss"]]
    assert rows and all(np.isfinite(float(rows[-1][k])) for k in nm.TRAIN_METRICS)
