"""Tests of td3_multitask.py: unit tests of the TD3 pieces, smoke runs of the script, and a learning check."""

import csv
import functools
import importlib.util
import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import envs  # noqa: E402
import td3_multitask as td3  # noqa: E402

ACTION_DIMS = (1, 3)  # two tasks with 1 and 3 real action dims


def make_agent(hidden: int = 32, num_q: int = 3, device: str = "cpu", **overrides) -> td3.TD3Agent:
    args = td3.Args(**overrides)
    masks = torch.zeros(len(ACTION_DIMS), 16)
    for i, d in enumerate(ACTION_DIMS):
        masks[i, :d] = 1.0
    emb = torch.randn(
        len(ACTION_DIMS), 8, generator=torch.Generator().manual_seed(42)
    )  # fixed, as envs give it
    size = dict(hidden_dim=hidden, num_layers=2, num_q=num_q)
    return td3.TD3Agent((emb, masks, torch.tensor([0.99, 0.95])), args, size, device=device)


def make_batch(
    batch: int = 64, horizon: int = 3, seed: int = 0, device: str = "cpu"
) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs, next_obs = torch.zeros(batch, 128), torch.zeros(batch, 128)
    obs[:, :5], next_obs[:, :5] = torch.randn(batch, 5, generator=g), torch.randn(batch, 5, generator=g)
    fields = {
        "obs": obs,
        "action": torch.rand(batch, 16, generator=g) * 2
        - 1,  # padded dims non-zero: the agent must mask them
        "reward": torch.rand(batch, horizon, generator=g),
        "terminated": torch.zeros(batch, horizon),
        "next_obs": next_obs,
        "task": torch.randint(0, len(ACTION_DIMS), (batch,), generator=g),
    }
    return {k: v.to(device) for k, v in fields.items()}


def make_buffer(
    lengths,
    horizon=3,
    capacity=40,
    sampling="episodes",
    obs_dim=4,
    terminate_p=0.0,
    steps=0,
    seed=0,
    device="cpu",
):
    """A buffer with one env per entry of `lengths` (env j = task j), filled for `steps` steps with
    obs[0] = episode id, obs[1] = step in episode, action[0] = step in episode, reward = step in episode."""
    n = len(lengths)
    buf = td3.ReplayBuffer(n, capacity, horizon, np.arange(n), obs_dim, 2, sampling, device)
    rng = np.random.default_rng(seed)
    episode, step = np.arange(n) * 100_000, np.zeros(n, int)
    for _ in range(steps):
        obs = np.zeros((n, 128), np.float32)
        obs[:, 0], obs[:, 1] = episode, step
        final = obs.copy()
        final[:, 1] = step + 1
        action = np.zeros((n, 16), np.float32)
        action[:, 0] = step
        terminated = rng.random(n) < terminate_p
        truncated = (step + 1 >= np.asarray(lengths)) & ~terminated
        buf.add(obs, action, step.astype(np.float32), terminated, truncated, final)
        done = terminated | truncated
        episode, step = np.where(done, episode + 1, episode), np.where(done, 0, step + 1)
    return buf


def params(module: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


# ------------------------------------------------------------------------------------------------------------
# Unit tests: the TD3 pieces
# ------------------------------------------------------------------------------------------------------------


def test_nstep_clipped_double_q_target_hand_computed():
    reward = torch.tensor([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]])
    terminated = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    discount = torch.tensor([0.5, 0.5, 0.5])
    next_q = torch.tensor([[5.0, 5.0, 5.0], [4.0, -7.0, 4.0]])  # the two chosen members (2, B=3)
    y = td3.nstep_target(reward, terminated, discount, next_q)
    # row 0: 1 + 0.5*2 + 0.25*min(5, 4); row 1: terminal at t=0 -> 1; row 2: terminal at t=1 -> 1 + 0.5*2
    torch.testing.assert_close(y, torch.tensor([3.0, 1.0, 2.0]))


def test_two_members_are_distinct_or_both_for_a_twin_critic():
    gen = torch.Generator().manual_seed(0)
    draws = [td3.two_members(5, gen) for _ in range(20)]
    for m in draws:
        assert m.shape == (2,) and m[0] != m[1] and 0 <= m.min() and m.max() < 5
    assert td3.two_members(2, gen) is None  # as mrq_multitask.py: a twin critic uses both
    # the same seed gives the same members whatever the global RNG does (what keeps torchrun ranks agreeing)
    torch.manual_seed(123)
    again = torch.Generator().manual_seed(0)
    assert all(torch.equal(m, td3.two_members(5, again)) for m in draws)


def test_critic_members_are_the_full_ensembles_rows():
    torch.manual_seed(0)
    critic = td3.CriticEnsemble(128 + 8 + 16, 32, 2, 5, td3.NUM_BINS)
    critic.apply(td3.init_weights)
    x = torch.randn(16, 128 + 8 + 16)
    members = torch.tensor([3, 1])
    torch.testing.assert_close(critic(x, members), critic(x)[members])
    torch.testing.assert_close(critic.hidden(x, members), critic.hidden(x)[members])


def test_target_and_actor_loss_evaluate_two_sampled_members():
    agent = make_agent(num_q=5)
    seen = {"critic": [], "critic_target": []}
    for name in seen:
        getattr(agent, name).register_forward_hook(
            lambda m, i, out, name=name: seen[name].append(out.shape[0])
        )
    agent.update(make_batch())
    # online critic: the critic loss (all 5 members) and the actor loss (2); the target critic: 2
    assert seen == {"critic": [5, 2], "critic_target": [2]}


def test_policy_delay_updates_actor_and_targets_every_d_critic_updates():
    agent = make_agent(policy_delay=3, batch_size=64)
    batch = make_batch()
    actor_steps, target_steps = [], []
    for i in range(7):
        actor, actor_t, critic_t, critic = map(
            params, (agent.actor, agent.actor_target, agent.critic_target, agent.critic)
        )
        metrics = agent.update(batch)
        assert not same(critic, params(agent.critic)), "the critic steps on every update"
        if not same(actor, params(agent.actor)):
            actor_steps.append(i)
        if not same(actor_t, params(agent.actor_target)) and not same(critic_t, params(agent.critic_target)):
            target_steps.append(i)
        assert ("policy_loss" in metrics) == (i % 3 == 0)
    assert actor_steps == [0, 3, 6] and target_steps == [0, 3, 6]


def test_target_smoothing_noise_is_clipped_and_masked():
    torch.manual_seed(0)
    mask = torch.zeros(4096, 16)
    mask[:, :4] = 1.0
    a = td3.smoothed_action(torch.zeros(4096, 16), mask, std=10.0, clip=0.3)
    assert a[:, :4].abs().max() <= 0.3 + 1e-6
    assert (a[:, :4].abs() > 0.2999).float().mean() > 0.9  # std 10 saturates the clip almost always
    assert torch.all(a[:, 4:] == 0)
    b = td3.smoothed_action(torch.full((4096, 16), 0.9), mask, std=10.0, clip=0.3)
    assert b[:, :4].max() <= 1.0 and b[:, :4].min() >= 0.6 - 1e-6


def test_action_masks_in_acting_targets_and_losses():
    agent = make_agent()
    obs, task = torch.randn(64, 128), torch.arange(64) % 2
    for explore in (False, True):
        a = agent.act(obs, task, explore=explore)
        assert torch.all(a[task == 0, 1:] == 0) and torch.all(a[task == 1, 3:] == 0)
        assert torch.all(a.abs() <= 1)
    seen = []
    for net in (agent.critic, agent.critic_target):
        net.register_forward_pre_hook(lambda module, inp: seen.append(inp[0].detach().clone()))
    batch = make_batch()
    agent.update(batch)  # critic loss (online + target critic) and actor loss (online critic)
    assert len(seen) == 3
    action_dims = agent.action_mask[batch["task"]]
    for x in seen:
        action = x[..., -16:]
        assert torch.all(action[action_dims == 0] == 0), "padded action dims reached a critic"
        assert torch.any(action[action_dims == 1] != 0)


def test_soft_update_is_polyak_average():
    online, target = nn.Linear(3, 2), nn.Linear(3, 2)
    before = params(target)
    td3.soft_update(target, online, 0.25)
    for b, o, t in zip(before, online.parameters(), target.parameters(), strict=True):
        torch.testing.assert_close(t, 0.75 * b + 0.25 * o.detach())


@pytest.mark.parametrize("distributional", [True, False])
def test_one_update_on_fixed_batch_lowers_critic_loss(distributional):
    torch.manual_seed(0)
    agent = make_agent(distributional=distributional, lr=1e-3)
    batch = make_batch(batch=256)
    members = torch.tensor([0, 2])
    torch.manual_seed(1)
    before = agent.critic_loss(batch, members)[0].item()
    agent.update(batch)
    torch.manual_seed(
        1
    )  # same target noise and members; only the critic weights differ (targets move by tau)
    after = agent.critic_loss(batch, members)[0].item()
    assert after < before


def test_two_hot_round_trip():
    x = torch.tensor([-100.0, -1.5, 0.0, 0.5, 3.0, 1000.0])
    w = td3.two_hot(x)
    torch.testing.assert_close(w.sum(-1), torch.ones(6))
    assert ((w > 0).sum(-1) <= 2).all()
    bins = torch.linspace(td3.VMIN, td3.VMAX, td3.NUM_BINS)
    torch.testing.assert_close(td3.symexp(w @ bins), x, rtol=1e-4, atol=1e-4)
    edge = td3.two_hot(torch.tensor([1e9]))  # clamps to the top bin without wrapping
    assert edge[0, -1] == 1.0


def test_parameter_counts_match_mrq_within_two_percent():
    # the totals of mrq_multitask.py's architecture (counted layer by layer at c157852) with the 512-d MMBench
    # embedding, the 384-d MiniLM one and 64 image features: the table's linear rule gives each of them
    assert td3.mrq_param_count("small", 512) == 1_528_229
    assert td3.mrq_param_count("base", 512) == 5_231_215
    assert (
        td3.mrq_param_count("large", 512) == 15_453_551 and td3.mrq_param_count("xlarge", 512) == 67_066_489
    )
    assert td3.mrq_param_count("small", 384, feature_dim=64) == 1_487_269
    assert td3.mrq_param_count("base", 384, feature_dim=64) == 5_149_295
    for size, cfg in td3.MODEL_SIZES.items():
        with torch.device("meta"):
            actor = td3.mlp(128 + 512, cfg["hidden_dim"], cfg["num_layers"], 16)
            critic = td3.CriticEnsemble(
                128 + 512 + 16, cfg["hidden_dim"], cfg["num_layers"], cfg["num_q"], 101
            )
        ours = sum(p.numel() for m in (actor, critic) for p in m.parameters())
        assert abs(ours / td3.mrq_param_count(size, 512) - 1) < 0.02, size


# ------------------------------------------------------------------------------------------------------------
# The fast path: --compile, --cudagraphs, --bf16
# ------------------------------------------------------------------------------------------------------------


def test_quantiles_equal_torch_quantile():
    g = torch.Generator().manual_seed(0)
    for n in (1, 2, 3, 20, 64, 101, 1000, 1024, 4096):
        x = torch.randn(n, generator=g) * 10
        low, high = td3.quantiles(x, (0.05, 0.95))  # the running scale's P5 / P95
        assert torch.equal(torch.stack([low, high]), torch.quantile(x, torch.tensor([0.05, 0.95]))), n
    x = torch.randn(333, generator=g)
    for q in (0.0, 0.3, 0.5, 0.99, 1.0):
        assert torch.equal(td3.quantiles(x, (q,))[0], torch.quantile(x, q)), q


def scaled_agent(**overrides) -> td3.TD3Agent:
    """An agent whose Q spread exceeds 1, so that every update moves the running scale."""
    torch.manual_seed(0)
    agent = make_agent(**overrides)
    with torch.no_grad():
        for net in (agent.critic, agent.critic_target):
            net.weights[-1].mul_(20.0)
    return agent


def state_pointers(agent: td3.TD3Agent) -> dict[str, int]:
    """data_ptr() of every tensor an update changes: parameters and targets, buffers (q_scale), optimizer state."""
    tensors = dict(agent.named_parameters())
    tensors.update({f"buffer.{k}": v for k, v in agent.named_buffers()})
    for name, opt in (("actor", agent.actor_opt), ("critic", agent.critic_opt)):
        for i, p in enumerate(opt.param_groups[0]["params"]):
            tensors.update({f"{name}_opt.{i}.{k}": v for k, v in opt.state[p].items()})
    return {k: v.data_ptr() for k, v in tensors.items()}


def test_update_changes_every_state_tensor_in_place():
    """What a CUDA graph needs: the tensors an update writes keep their storage across updates (and act)."""
    agent = scaled_agent(policy_delay=2)
    batch = make_batch()
    agent.update(batch)  # an actor step: both optimizers now hold their state
    before, scale = state_pointers(agent), agent.q_scale.clone()
    num_actor_params = len(list(agent.actor.parameters()))
    assert sum(k.startswith("actor_opt.") for k in before) == 3 * num_actor_params  # step, exp_avg(_sq)
    for i in range(4):  # critic-only and actor steps
        agent.update(make_batch(seed=i))
        agent.act(batch["obs"][:4], batch["task"][:4], explore=True)
    assert state_pointers(agent) == before
    assert not torch.equal(agent.q_scale, scale), "the running scale must move for the check to mean anything"
    agent.q_scale = agent.q_scale + 0.0  # a rebinding, as a graph would freeze it, is what the check catches
    assert state_pointers(agent)["buffer.q_scale"] != before["buffer.q_scale"]


@pytest.mark.parametrize("backend", ["aot_eager", pytest.param("inductor", marks=pytest.mark.slow)])
def test_compiled_update_and_act_equal_eager(backend, monkeypatch):
    """--compile (whole update and acting) against eager on fixed batches: both update variants (actor step and
    critic only), every logged loss, the weights, the running scale and the actions. aot_eager traces what
    inductor compiles (dynamo's graphs and graph breaks, AOTAutograd's forward and backward) with eager kernels,
    in seconds; inductor's C++ build of the same graphs takes minutes on 2 cores (`slow`)."""
    import torch._inductor.config as inductor_config

    monkeypatch.setattr(torch, "compile", functools.partial(torch.compile, backend=backend))

    batches = [make_batch(seed=i) for i in range(3)]
    obs, task = batches[0]["obs"][:4], batches[0]["task"][:4]
    saved, inductor_config.fallback_random = inductor_config.fallback_random, True  # compiled RNG = eager's
    try:
        runs = []
        for compile_flag in (False, True):
            agent = scaled_agent(hidden=16, policy_delay=2, compile=compile_flag)
            torch.manual_seed(1)
            metrics = [{k: v.item() for k, v in agent.update(b).items()} for b in batches]
            actions = [agent.act(obs, task, explore=e) for e in (False, True)]
            runs.append((metrics, params(agent), agent.q_scale.clone(), actions))
    finally:
        inductor_config.fallback_random = saved
    (eager, eager_w, eager_s, eager_a), (comp, comp_w, comp_s, comp_a) = runs
    assert [m.keys() for m in eager] == [m.keys() for m in comp] and "policy_loss" not in eager[1]
    for e, c in zip(eager, comp, strict=True):
        for k in e:
            assert c[k] == pytest.approx(e[k], rel=1e-4, abs=1e-6), k
    for e, c in zip(eager_w, comp_w, strict=True):
        torch.testing.assert_close(c, e, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(comp_s, eager_s, rtol=1e-5, atol=0)
    for e, c in zip(eager_a, comp_a, strict=True):
        torch.testing.assert_close(c, e, atol=1e-5, rtol=1e-4)


def test_bf16_autocast_keeps_weights_gradients_and_optimizer_state_float32():
    agent = make_agent(bf16=True, policy_delay=1)
    batch = make_batch()
    before = params(agent.actor) + params(agent.critic)
    metrics = agent.update(batch)
    assert all(torch.isfinite(v) for v in metrics.values()) and "policy_loss" in metrics
    assert not same(before, params(agent.actor) + params(agent.critic))
    tensors = [
        *agent.parameters(),
        *(p.grad for p in [*agent.actor.parameters(), *agent.critic.parameters()]),
    ]
    tensors += [
        v for opt in (agent.actor_opt, agent.critic_opt) for st in opt.state.values() for v in st.values()
    ]
    assert {t.dtype for t in tensors} == {torch.float32}
    assert agent.act(batch["obs"], batch["task"], explore=False).dtype == torch.float32


def test_cudagraphs_is_refused_under_torchrun():
    args = td3.Args(tasks=["cartpole-balance"], cudagraphs=True)
    with pytest.raises(ValueError, match="^--cudagraphs runs in one process; under torchrun use --compile$"):
        td3.validate(args, world_size=2)


def test_host_to_device_on_cpu_copies_and_lets_tensors_through():
    obs = np.arange(6, dtype=np.float64).reshape(2, 3)
    upload = td3.HostToDevice(torch.device("cpu"))
    x = upload(obs)
    assert x.dtype == torch.float32 and torch.equal(x, torch.as_tensor(obs, dtype=torch.float32))
    obs[0, 0] = 100.0  # the env's next step rewrites its array: the uploaded tensor is a copy
    assert x[0, 0] == 0.0
    rgb = torch.randn(2, 5)  # --obs rgb: the env already returns device tensors
    assert upload(rgb) is rgb


def cuda_batches(n: int = 3) -> list[dict[str, torch.Tensor]]:
    return [make_batch(seed=i, device="cuda") for i in range(n)]


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_compile_and_cudagraphs_equal_eager():
    """eager, --compile, --cudagraphs and both on fixed batches, past the warm-up and the capture of both update
    graphs (actor step or not: 3 warm-up calls, the capture, then replays), so the replays are compared too."""
    import torch._inductor.config as inductor_config

    batches = cuda_batches()
    obs, task = batches[0]["obs"][:4], batches[0]["task"][:4]
    calls = 2 * (3 + 1 + 3)  # per update graph: 3 warm-up calls, the capture, 3 replays
    saved = inductor_config.fallback_random, torch.backends.cuda.matmul.allow_tf32
    inductor_config.fallback_random, torch.backends.cuda.matmul.allow_tf32 = True, False
    try:
        runs = {}
        for flags in ((), ("compile",), ("cudagraphs",), ("compile", "cudagraphs")):
            agent = scaled_agent(hidden=32, policy_delay=2, device="cuda", **{f: True for f in flags})
            torch.manual_seed(1)
            metrics = [{k: v.item() for k, v in agent.update(batches[i % 3]).items()} for i in range(calls)]
            actions = [agent.act(obs, task, explore=e).clone() for _ in range(6) for e in (False, True)]
            runs[flags] = (metrics, params(agent), agent.q_scale.clone(), actions)
    finally:
        inductor_config.fallback_random, torch.backends.cuda.matmul.allow_tf32 = saved
    eager_m, eager_w, eager_s, eager_a = runs[()]
    for flags, (m, w, scale, a) in runs.items():
        for i, (e, c) in enumerate(zip(eager_m, m, strict=True)):
            assert c.keys() == e.keys(), (flags, i)
            for k in e:
                assert c[k] == pytest.approx(e[k], rel=1e-3, abs=1e-5), (flags, i, k)
        for e, c in zip(eager_w, w, strict=True):
            torch.testing.assert_close(c, e, atol=1e-3, rtol=1e-3, msg=str(flags))
        torch.testing.assert_close(scale, eager_s, rtol=1e-4, atol=0, msg=str(flags))
        for e, c in zip(eager_a, a, strict=True):
            torch.testing.assert_close(c, e, atol=1e-3, rtol=1e-3, msg=str(flags))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("compile_flag", [False, True])
def test_cudagraphs_sampling_update_and_act_never_sync(compile_flag):
    agent = make_agent(device="cuda", policy_delay=2, cudagraphs=True, compile=compile_flag)
    buf = make_buffer([10, 50], horizon=3, capacity=200, steps=300, device="cuda")  # 2 envs = the 2 tasks
    obs = torch.randn(4, 128, device="cuda")
    task = torch.tensor([0, 1, 0, 1], device="cuda")
    for _ in range(2 * (3 + 1 + 1)):  # both update graphs: warm-up, capture, one replay
        agent.update(buf.sample(32))
    for explore in (False, True):
        for _ in range(3 + 1 + 1):
            agent.act(obs, task, explore=explore)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(4):
            metrics = agent.update(buf.sample(32))
            actions = [agent.act(obs, task, explore=e) for e in (False, True)]
    finally:
        torch.cuda.set_sync_debug_mode(0)
    assert all(torch.isfinite(v).all() for v in metrics.values())
    assert all(a.shape == (4, 16) for a in actions)


# ------------------------------------------------------------------------------------------------------------
# Unit tests: the replay buffer
# ------------------------------------------------------------------------------------------------------------


def test_replay_windows_stay_inside_episodes_and_wrap():
    horizon = 3
    buf = make_buffer([4, 7], horizon=horizon, capacity=13, steps=60)  # both rings wrap several times
    batch = buf.sample(4000)
    episode, start = batch["obs"][:, 0], batch["obs"][:, 1]
    assert torch.all(batch["next_obs"][:, 0] == episode) and torch.all(
        batch["next_obs"][:, 1] == start + horizon
    )
    torch.testing.assert_close(batch["reward"], start[:, None] + torch.arange(horizon).float())
    assert torch.all(batch["action"][:, 0] == start) and torch.all(
        batch["action"][:, 2:] == 0
    )  # padded to 16
    assert batch["obs"].shape == (4000, 128) and torch.all(batch["obs"][:, 4:] == 0)  # stored 4 wide, padded
    assert torch.all(batch["task"] == (episode >= 100_000).long())
    # every complete window of the episodes still (wholly) in the rings is drawn, and nothing else
    stored = buf.obs.view(2, 13, -1)[:, :, :2]
    expected = set()
    for j, length in enumerate([4, 7]):
        records = {tuple(r) for r in stored[j].tolist()}
        for e, s in records:
            if s + horizon <= length and all((e, s + k) in records for k in range(horizon + 1)):
                expected.add((e, s))
    assert {tuple(r) for r in batch["obs"][:, :2].tolist()} == expected


def test_replay_episode_counts_survive_overwrites_and_terminations():
    horizon, capacity = 3, 40
    buf = make_buffer([7, 11, 5], horizon=horizon, capacity=capacity, terminate_p=0.05, steps=500, seed=1)
    obs, valid = buf.obs.view(3, capacity, -1), buf.valid.view(3, capacity)
    terminated, counts = buf.terminated.view(3, capacity), buf.episode_starts.view(3, capacity)
    for j in range(3):
        order = [(buf.pos[j] + i) % capacity for i in range(capacity)]  # oldest to newest
        rec = [(int(obs[j, s, 0]), int(obs[j, s, 1])) for s in order]

        def run(i, n, rec=rec):  # records i..i+n-1 are consecutive steps of one episode
            return i + n <= len(rec) and all(rec[i + u] == (rec[i][0], rec[i][1] + u) for u in range(n))

        expected = {}
        for i, s in enumerate(order):
            # a full window and its next observation; or a window cut by a termination (and its final record)
            ok = run(i, horizon + 1) or any(
                run(i, m + 2) and bool(terminated[j, order[i + m]]) for m in range(horizon)
            )
            assert bool(valid[j, s]) == ok, (j, s)
            if ok:
                expected.setdefault(rec[i][0], []).append(s)
        # the first valid start of every stored episode holds its number of valid starts, no other slot does
        marks = {s: int(counts[j, s]) for s in range(capacity) if counts[j, s] > 0}
        assert marks == {starts[0]: len(starts) for starts in expected.values()}


@pytest.mark.parametrize("sampling", ["episodes", "windows"])
def test_replay_sampling_sees_every_new_step(sampling):
    buf = td3.ReplayBuffer(1, 20, 2, np.zeros(1), 4, 1, sampling, "cpu")
    no_end = np.zeros(1, bool)
    for t in range(4):
        obs = np.zeros((1, 128), np.float32)
        obs[0, 1] = t
        buf.add(obs, np.zeros((1, 16)), np.zeros(1), no_end, no_end, None)
        if t >= 2:  # the cached cumulative count of the marks must follow every add
            starts = set(buf.sample(256)["obs"][:, 1].tolist())
            assert starts == set(range(t - 1)), (t, starts)


@pytest.mark.parametrize("sampling", ["episodes", "windows"])
def test_replay_task_shares_follow_the_sampling_rule(sampling):
    # task 0: episodes of 10 steps, task 1: of 50; 1008 steps each, so both have an open episode of 8 steps
    # (3 windows) that counts as one more episode
    horizon = 5
    buf = make_buffer([10, 50], horizon=horizon, capacity=1200, sampling=sampling, steps=1008)  # no wrap
    episodes = {0: 100 + 1, 1: 20 + 1}
    windows = {0: 100 * (10 - horizon + 1) + 3, 1: 20 * (50 - horizon + 1) + 3}
    per_task = episodes if sampling == "episodes" else windows
    exact = per_task[0] / (
        per_task[0] + per_task[1]
    )  # episodes: 101 / 122 = 0.828; windows: 603 / 1526 = 0.395
    torch.manual_seed(0)
    measured = (buf.sample(20_000)["task"] == 0).float().mean().item()
    assert abs(measured - exact) < 0.02, (measured, exact)


def test_replay_bytes_are_what_is_allocated():
    buf = td3.ReplayBuffer(3, 50, 5, np.arange(3), 78, 12, "episodes", "cpu")
    allocated = sum(getattr(buf, k).nbytes for k in td3.ReplayBuffer.FIELDS)
    assert td3.ReplayBuffer.nbytes(3, 50, 78, 12) == allocated == 3 * 50 * (78 * 4 + 12 * 4 + 4 + 1 + 1 + 4)


def test_resumed_optimizers_take_this_runs_capturable_flag(tmp_path):
    """load_state_dict adopts the saved groups' flags: an eager run's checkpoint resumed under --cudagraphs must
    come out capturable (a captured step of a non-capturable optimizer fails)."""
    torch.manual_seed(0)
    agent = make_agent(hidden=8, batch_size=32)
    buf = make_buffer([10, 50], horizon=3, capacity=200, obs_dim=128, steps=150)
    agent.update(buf.sample(32))
    graphed = make_agent(hidden=8, batch_size=32, cudagraphs=True)  # on the CPU: nothing is captured here
    graphed.load(agent.state())
    assert all(g["capturable"] for o in (graphed.actor_opt, graphed.critic_opt) for g in o.param_groups)


def checkpoint_run(agent: td3.TD3Agent, buf: td3.ReplayBuffer, tmp_path: Path, **changes) -> td3.Run:
    """A Run with what save / check_checkpoint / resume read, `changes` applied to its args and sizes."""
    sizes = dict(tasks=["a", "b"], world_size=1, num_envs=2, device="cpu", task_dim=8, feature_dim=0)
    args = td3.Args(**dict(q_horizon=3, buffer_size=9000, checkpoint="latest.pt", seed=agent.args.seed))
    for key, value in changes.items():
        if key in sizes:
            sizes[key] = value
        else:
            setattr(args, key, value)
    run = td3.Run(args, td3.Dist(), sizes["tasks"], torch.device("cpu"), sizes, True, agent, buffer=buf)
    run.run_dir, run.start_time = tmp_path, time.time()
    return run


def check(state: dict, run: td3.Run, resuming: bool) -> dict:
    """check_checkpoint for a resume (latest.pt), or for --finetune / --eval-only."""
    run.resuming = resuming
    return td3.check_checkpoint(state, run)


def test_checkpoint_round_trip_and_only_latest_holds_the_buffer(tmp_path):
    torch.manual_seed(0)
    agent = make_agent(hidden=8, batch_size=32)
    buf = make_buffer([10, 50], horizon=3, capacity=4500, obs_dim=128, steps=5000)  # wraps: 5,000 > 4,500
    for _ in range(3):
        agent.update(buf.sample(32))
    counters = dict(global_step=80, update_tokens=0.5, elapsed=1.0, evaluations=1)
    run = checkpoint_run(agent, buf, tmp_path)
    run.counters = counters
    td3.save(run)  # what the run writes at step 80
    path, latest = tmp_path / "checkpoints" / "step_80.pt", tmp_path / "checkpoints" / "latest.pt"
    assert sorted(p.name for p in path.parent.iterdir()) == ["latest.pt", "step_80.pt"]  # no temporary left
    assert path.stat().st_size < 0.05 * latest.stat().st_size  # the networks are tiny, the buffer is not
    step_state, state = td3.load_checkpoint(str(path)), td3.load_checkpoint(str(latest))
    assert "buffer" not in step_state and "buffer" in state
    agent.update(buf.sample(32))  # the original run goes on from the saved RNG state
    expected = params(agent.actor) + params(agent.critic) + params(agent.critic_target)

    assert check(state, run, resuming=True) is state
    torch.manual_seed(123)  # scrambled RNG, fresh weights and buffer: everything must come from the file
    fresh = checkpoint_run(make_agent(hidden=8, batch_size=32), None, tmp_path)
    fresh.buffer = td3.ReplayBuffer(2, 4500, 3, np.arange(2), 128, 2, "episodes", "cpu")
    td3.resume(fresh, state)
    assert fresh.counters == counters
    assert fresh.agent.num_updates == 3 and np.array_equal(fresh.buffer.pos, buf.pos)
    for k in td3.ReplayBuffer.FIELDS:
        assert torch.equal(getattr(fresh.buffer, k), getattr(buf, k)), k
    fresh.agent.update(fresh.buffer.sample(32))
    got = params(fresh.agent.actor) + params(fresh.agent.critic) + params(fresh.agent.critic_target)
    assert same(expected, got)

    check(step_state, run, resuming=False)  # finetune / eval-only: fine
    with pytest.raises(ValueError, match="no replay.*latest.pt"):
        check(step_state, run, resuming=True)
    mismatches = [("model_size", "small"), ("embedding", "minilm"), ("task_dim", 384), ("obs", "rgb")]
    for key, value in mismatches + [("frame_stack", 2), ("feature_dim", 768), ("distributional", False)]:
        with pytest.raises(ValueError, match=f"made with {key}="):
            check(state, checkpoint_run(agent, buf, tmp_path, **{key: value}), resuming=False)
    resume_keys = [("tasks", ["a"]), ("world_size", 2), ("envs_per_task", 2), ("buffer_size", 1000)]
    for key, value in resume_keys + [("q_horizon", 2)]:
        changed = checkpoint_run(agent, buf, tmp_path, **{key: value})
        check(state, changed, resuming=False)  # finetune / eval-only: any tasks, envs, replay
        with pytest.raises(ValueError, match=f"made with {key}=.*or --finetune"):
            check(state, changed, resuming=True)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read"):
        td3.load_checkpoint(str(tmp_path / "junk.pt"))
    torch.save({"config": {}, "networks": {}}, tmp_path / "old.pt")  # the layout before format 2
    with pytest.raises(ValueError, match="older td3_multitask.py; start a new run"):
        td3.load_checkpoint(str(tmp_path / "old.pt"))


# ------------------------------------------------------------------------------------------------------------
# Representation metrics
# ------------------------------------------------------------------------------------------------------------


def test_srank_on_known_rank_and_spectrum():
    g = torch.Generator().manual_seed(0)
    low_rank = torch.randn(200, 5, generator=g) @ torch.randn(5, 64, generator=g)
    assert td3.srank(low_rank) == 5
    u = torch.linalg.qr(torch.randn(50, 4, generator=g))[0]
    v = torch.linalg.qr(torch.randn(30, 4, generator=g))[0]
    x = u @ torch.diag(torch.tensor([8.0, 1.0, 0.5, 0.5])) @ v.T
    # cumulative shares 0.80, 0.90, 0.95, 1.00: 0.99 needs all four, 0.94 the first three
    assert td3.srank(x, delta=0.01) == 4
    assert td3.srank(x, delta=0.06) == 3


def test_pca_dim_on_known_variances():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(20_000, 4, generator=g) * torch.tensor([10.0, 3.0, 1.0, 0.1]) + 5.0
    # variance shares 100/110.01 = 0.909, 109/110.01 = 0.991, 0.9999: 95% needs two, 99.5% three
    assert td3.pca_dim(x) == 2
    assert td3.pca_dim(x, share=0.995) == 3


def test_metrics_agree_with_mrq_on_threshold_ties():
    import mrq_multitask as mrq

    # spectra whose cumulative share lands exactly on the threshold: 99 / 100 for srank, 95 / 100 for pca95
    eye = torch.eye(6)
    on_srank_edge = eye[:, :2] @ torch.diag(torch.tensor([99.0, 1.0])) @ eye[:2]
    assert td3.srank(on_srank_edge) == mrq.srank(on_srank_edge) == 1
    centred = (
        torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]) * torch.tensor([95.0, 5.0]).sqrt()
    )
    assert td3.pca_dim(centred) == mrq.pca_dim(centred) == 1
    g = torch.Generator().manual_seed(3)
    x = torch.randn(300, 40, generator=g) @ torch.randn(40, 40, generator=g).tril()
    assert (td3.srank(x), td3.pca_dim(x)) == (mrq.srank(x), mrq.pca_dim(x))


@pytest.mark.parametrize("network", ["actor", "critic"])
def test_dormant_fraction_counts_planted_dead_units(network):
    torch.manual_seed(0)
    if network == "actor":
        net = td3.mlp(10, 32, 2, 4)
        x = torch.randn(256, 10)
    else:
        net = td3.CriticEnsemble(128 + 8 + 16, 32, 2, 3, 4)
        x = torch.randn(256, 152)
    net.apply(td3.init_weights)
    fracs = td3.dormant_fractions(net, lambda: net(x))
    assert fracs[0.025] < 1e-3
    dead = {0: [1, 5, 7], 1: [0, 31]}  # hidden layer -> planted units (in member 0 only for the critic)
    with torch.no_grad():
        for layer, units in dead.items():
            if network == "actor":  # Linear -> LayerNorm -> Mish: the norm is what Mish sees
                norm = net[3 * layer + 1]
                norm.weight[units], norm.bias[units] = 0.0, -30.0
            else:
                net.ln_weights[layer][0][..., units], net.ln_biases[layer][0][..., units] = 0.0, -30.0
    total = 2 * 32 * (3 if network == "critic" else 1)
    fracs = td3.dormant_fractions(net, lambda: net(x))
    assert fracs[0.025] == pytest.approx(5 / total)
    assert fracs[0.0] <= fracs[0.025]


# ------------------------------------------------------------------------------------------------------------
# Smoke tests (the script as a subprocess)
# ------------------------------------------------------------------------------------------------------------

SMOKE_TASKS = ["cartpole-balance", "reacher-easy", "mujoco-reacher"]
TINY = (
    "--model-size small --batch-size 64 --eval-episodes 1 --buffer-size 30000 --learning-starts 900".split()
)
TINY += "--eval-every 1500 --log-every 300".split()


def run_script(*argv: str, timeout: int = 600, env: dict | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1", **(env or {})}
    cmd = [sys.executable, str(ROOT / "td3_multitask.py"), *argv]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def final_line(proc: subprocess.CompletedProcess) -> tuple[int, float]:
    assert proc.returncode == 0, proc.stderr[-3000:]
    match = re.fullmatch(r"final: step=(\d+) avg_score=(\d\.\d{3})", proc.stdout.strip().splitlines()[-1])
    assert match, proc.stdout[-1000:]
    return int(match[1]), float(match[2])


def one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    assert proc.returncode == 2, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert all(n in lines[0] for n in needles), lines[0]
    return lines[0]


def in_process_error(argv: list[str], capsys, *needles: str) -> str:
    """The one line (exit 2) main(argv) stops with, run in this process (rank and world size from the env)."""
    with pytest.raises(SystemExit) as exit_info:
        td3.main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert exit_info.value.code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert all(n in lines[0] for n in needles), lines[0]
    return lines[0]


def read_csv(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("td3") / "run"
    flags = "--total-timesteps 3000 --save-every 1500 --save-features --probe-size 50".split()
    proc = run_script("--tasks", *SMOKE_TASKS, *TINY, *flags, "--run-dir", str(run_dir))
    return run_dir, proc


def test_smoke_multitask_run_writes_every_output(smoke_run):
    run_dir, proc = smoke_run
    step, score = final_line(proc)
    assert step == 3000 and 0.0 <= score <= 1.0
    params = r"params \(small, mmbench task embedding 512-d, features 0\): td3 1,534,687 .*\| mrq 1,528,229"
    assert re.search(params, proc.stdout)
    # cartpole 5 / reacher 6 / mujoco-reacher 11 obs dims, 1 / 2 / 2 action dims; 10,000 steps per env
    records = 10_000 + 10_000 // 50 + 1  # mujoco-reacher's 50-step episodes are the shortest
    nbytes, per_record = td3.ReplayBuffer.nbytes(3, records, 11, 2), td3.ReplayBuffer.nbytes(1, 1, 11, 2)
    replay = (
        f"replay buffer: 30,000 steps = 3 envs x {records:,} records x {per_record} bytes (0.00 GiB) on cpu"
    )
    assert replay in proc.stdout.splitlines()
    assert "vision encoder" not in proc.stdout and not (run_dir / "videos").exists()
    rows = read_csv(run_dir / "eval.csv")
    assert list(rows[0]) == td3.EVAL_COLUMNS
    assert sorted({(int(r["step"]), r["task"]) for r in rows}) == sorted(
        (s, t) for s in (0, 1500, 3000) for t in SMOKE_TASKS
    )
    suites = {"cartpole-balance": "dmcontrol", "reacher-easy": "dmcontrol", "mujoco-reacher": "mujoco"}
    assert {r["task"]: r["suite"] for r in rows} == suites
    assert all(r["success"] == "" for r in rows)  # none of the three tasks has a success notion
    assert np.mean([float(r["score"]) for r in rows if r["step"] == "3000"]) == pytest.approx(score, abs=1e-3)
    train = read_csv(run_dir / "train.csv")
    assert list(train[0]) == td3.LOG_COLUMNS and all(r["sps"] for r in train)
    assert [int(r["step"]) for r in train] == list(range(300, 3001, 300))
    probe_rows = read_csv(run_dir / "repr.csv")
    assert list(probe_rows[0]) == td3.REPR_COLUMNS
    assert [int(r["step"]) for r in probe_rows] == [
        1500,
        3000,
    ]  # the step-0 evaluation is in the seeding phase
    for r in probe_rows:
        assert r["wallclock_s"] and all(math.isfinite(float(r[k])) for k in td3.METRIC_COLUMNS)
        assert 1 <= int(r["srank_input"]) <= 150 and int(r["srank_critic_hidden"]) >= 1
        assert all(0.0 <= float(r[k]) <= 1.0 for k in td3.METRIC_COLUMNS if k.startswith("dormant"))
    feats = np.load(run_dir / "features.npz")
    n = len(SMOKE_TASKS) * 50
    assert feats["input"].shape == (n, 128 + 512) and feats["critic_hidden"].shape == (n, 352)
    assert feats["input"].dtype == np.float32 and feats["task_ids"].dtype == np.int64
    assert sorted(np.bincount(feats["task_ids"])) == [50, 50, 50]
    assert list(feats["task_names"]) == SMOKE_TASKS
    ckpt = torch.load(run_dir / "checkpoints" / "latest.pt", map_location="cpu", weights_only=False)
    assert torch.equal(ckpt["probe"]["task"], torch.as_tensor(feats["task_ids"]))
    trained = [r for r in train if r["value_loss"]]
    assert trained and all(math.isfinite(float(r["value_loss"])) and r["policy_loss"] for r in trained)
    assert int(train[-1]["updates"]) == int((3000 - 900) * 0.075)
    config = json.loads((run_dir / "config.json").read_text())
    args = config["args"]  # every flag, the derived defaults resolved
    assert config["tasks"] == SMOKE_TASKS and args["model_size"] == "small" and config["versions"]["torch"]
    resolved = [args[k] for k in ("learning_starts", "eval_every", "save_every", "buffer_size")]
    assert resolved == [900, 1500, 1500, 30_000]
    assert (args["embedding"], config["task_dim"], config["feature_dim"]) == ("mmbench", 512, 0)
    assert config["replay_records"] == records and config["replay_bytes"] == nbytes
    assert config["td3_params"] == 1_534_687 and config["mrq_params"] == 1_528_229
    assert config["vision_params"] is None and config["world_size"] == 1 and config["device"] == "cpu"
    files = {p.name: p.stat().st_size for p in (run_dir / "checkpoints").iterdir()}
    assert set(files) == {"step_1500.pt", "step_3000.pt", "latest.pt"}
    step_ckpt = torch.load(run_dir / "checkpoints" / "step_3000.pt", map_location="cpu", weights_only=False)
    assert "buffer" not in step_ckpt and ckpt["buffer"]["obs"].shape == (3, 1020, 11)
    assert files["latest.pt"] > files["step_3000.pt"] + 3 * 1020 * 11 * 4  # at least the stored observations
    assert list(run_dir.glob("events.out.tfevents.*"))


def test_smoke_resume_continues_the_run(smoke_run, tmp_path):
    run_dir, _ = smoke_run
    resumed = tmp_path / "resumed"  # copy so the other smoke tests keep the original
    subprocess.run(["cp", "-r", str(run_dir), str(resumed)], check=True)
    latest = str(resumed / "checkpoints" / "latest.pt")
    proc = run_script("--tasks", *SMOKE_TASKS, *TINY, "--total-timesteps", "4500", "--checkpoint", latest)
    assert final_line(proc)[0] == 4500
    steps = [int(r["step"]) for r in read_csv(resumed / "eval.csv")]
    assert sorted(set(steps)) == [0, 1500, 3000, 4500] and steps.count(3000) == 3
    train = read_csv(resumed / "train.csv")
    assert [int(r["step"]) for r in train] == list(range(300, 4501, 300))
    assert [int(r["step"]) for r in read_csv(resumed / "repr.csv")] == [
        1500,
        3000,
        4500,
    ]  # probe kept on resume
    ckpt = torch.load(resumed / "checkpoints" / "latest.pt", map_location="cpu", weights_only=False)
    first = torch.load(run_dir / "checkpoints" / "latest.pt", map_location="cpu", weights_only=False)
    assert torch.equal(ckpt["probe"]["obs"], first["probe"]["obs"])
    # the resumed buffer starts with the first run's records
    for j, written in enumerate(first["buffer"]["count"]):
        assert torch.equal(ckpt["buffer"]["obs"][j, :written], first["buffer"]["obs"][j, :written])
    assert int(train[-1]["updates"]) == int((4500 - 900) * 0.075)
    assert (resumed / "checkpoints" / "step_4500.pt").is_file()


def test_smoke_eval_only_and_finetune_from_either_checkpoint(smoke_run, tmp_path):
    # eval-only from a periodic checkpoint (no buffer), finetune from latest.pt (with the buffer, which it ignores)
    run_dir, _ = smoke_run
    ckpt = run_dir / "checkpoints"
    flags = ["--checkpoint", str(ckpt / "step_1500.pt"), "--eval-only", "--run-dir", str(tmp_path / "ev")]
    proc = run_script("--tasks", *SMOKE_TASKS, *TINY, *flags)
    assert final_line(proc)[0] == 1500
    assert [r["task"] for r in read_csv(tmp_path / "ev" / "eval.csv")] == SMOKE_TASKS
    flags = "--finetune --total-timesteps 600 --learning-starts 500 --eval-every 0".split()
    flags += ["--checkpoint", str(ckpt / "latest.pt"), "--run-dir", str(tmp_path / "ft")]
    proc = run_script("--tasks", "pendulum-swingup", *TINY, *flags)
    assert final_line(proc)[0] == 600
    rows = read_csv(tmp_path / "ft" / "eval.csv")
    # --eval-every 0: only the evaluation at the end, as in mrq_multitask.py
    assert [(r["step"], r["task"]) for r in rows] == [("600", "pendulum-swingup")]
    assert int([r for r in read_csv(tmp_path / "ft" / "train.csv") if r["sps"]][-1]["updates"]) == int(
        100 * 0.075
    )


def test_smoke_windows_sampling_envs_per_task_and_matmul_precision(tmp_path):
    run_dir = tmp_path / "run"
    flags = "--tasks mujoco-reacher mw-reach --model-size small --batch-size 32 --envs-per-task 2".split()
    flags += "--sampling windows --matmul-precision high --embedding onehot --eval-episodes 1".split()
    flags += "--learning-starts 200 --total-timesteps 400 --eval-every 0 --log-every 200".split()
    proc = run_script(*flags, "--run-dir", str(run_dir))
    assert final_line(proc)[0] == 400
    config = json.loads((run_dir / "config.json").read_text())
    assert config["args"]["sampling"] == "windows" and config["args"]["matmul_precision"] == "high"
    assert config["num_envs"] == 4 and config["args"]["embedding"] == "onehot"
    assert config["args"]["buffer_size"] == 400  # the default capacity: the run's budget (>= 4 x 100 steps)
    train = [r for r in read_csv(run_dir / "train.csv") if r["sps"]]
    assert int(train[-1]["updates"]) == int((400 - 200) * 0.075)
    rows = read_csv(run_dir / "eval.csv")
    assert {r["task"]: r["success"] != "" for r in rows} == {"mujoco-reacher": False, "mw-reach": True}


@pytest.mark.slow  # end to end; the in-process bf16 test covers the update and acting
def test_smoke_bf16(tmp_path):
    run_dir = tmp_path / "run"
    flags = "--tasks mujoco-reacher --model-size small --batch-size 32 --bf16 --device cpu --eval-episodes 1".split()
    flags += "--learning-starts 100 --total-timesteps 200 --eval-every 0 --log-every 100".split()
    proc = run_script(*flags, "--run-dir", str(run_dir))
    assert final_line(proc)[0] == 200
    assert json.loads((run_dir / "config.json").read_text())["args"]["bf16"] is True
    train = [r for r in read_csv(run_dir / "train.csv") if r["sps"]]
    assert int(train[-1]["updates"]) == int(100 * 0.075) and math.isfinite(float(train[-1]["value_loss"]))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--tasks", "walker-wlak"], "walker-walk"),
        (["--suite", "nosuchsuite"], "dmcontrol"),
        (["--total-timesteps", "-5"], "total-timesteps"),
        (["--tasks", "cartpole-balance", "--finetune"], "checkpoint"),
        (["--tasks", "cartpole-balance", "--checkpoint", "/nonexistent/latest.pt"], "does not exist"),
        (["--embedding", "bert"], "mmbench, minilm, clip, onehot"),
        (["--tasks", "cartpole-balance", "--buffer-size", "100"], "--buffer-size"),
        (
            ["--tasks", "cartpole-balance", "--device", "cpu", "--cudagraphs"],
            "--cudagraphs needs CUDA (this run's device is cpu); on CPU use --compile",
        ),
    ],
)
def test_bad_inputs_exit_2_with_one_line(argv, message, capsys):
    in_process_error(argv, capsys, message)  # main(argv) as the script runs it; the checks need no subprocess


@pytest.mark.parametrize(
    "argv, needles",
    [
        (["--total-timestep", "10"], ["unknown flag --total-timestep;", "did you mean --total-timesteps?"]),
        (["--sampling", "random"], ["invalid --sampling 'random'; valid: episodes, windows"]),
        (["--batch-size", "1k"], ["--batch-size takes an integer, got '1k'"]),
        (["--utd=fast"], ["--utd takes a number, got 'fast'"]),
        (["walker-walk"], ["cannot parse the command line 'walker-walk'"]),  # tyro's: a stray positional
    ],
    ids=["unknown-flag", "bad-choice", "bad-integer", "bad-number", "tyro-error"],
)
def test_cli_errors_are_one_line_in_narrow_ascii_terminals(argv, needles, monkeypatch, capsys):
    monkeypatch.setenv("PYTHON_TYRO_UTF8_BOXES", "False")  # tyro's ASCII boxes, 40 columns wide
    monkeypatch.setenv("COLUMNS", "40")
    with pytest.raises(SystemExit) as exit_info:
        td3.parse_args(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert exit_info.value.code == 2 and len(lines) == 1 and "+-" not in err and "╭" not in err, err
    assert all(n in lines[0] for n in needles), lines[0]


def test_cuda_without_cuda_and_clip_without_weights_exit_2(tmp_path):
    proc = run_script("--tasks", "cartpole-balance", "--device", "cuda", env={"CUDA_VISIBLE_DEVICES": ""})
    one_line_error(proc, "--device cuda", "cpu")
    flags = "--tasks cartpole-balance --embedding clip --total-timesteps 1000".split()
    offline = {"HF_HOME": str(tmp_path / "hf"), "HF_HUB_OFFLINE": "1"}
    proc = run_script(*flags, "--run-dir", str(tmp_path / "run"), env=offline)
    one_line_error(proc, "CLIP", "minilm")
    assert not (tmp_path / "run").exists()


def test_buffer_that_does_not_fit_fails_before_any_env_is_stepped(tmp_path, capsys):
    # 2e9 steps of quadruped (78 obs, 12 action dims) are about 0.7 TB
    argv = ["--tasks", "quadruped-walk", "--buffer-size", "2000000000", "--run-dir", str(tmp_path / "run")]
    with pytest.raises(SystemExit) as exit_info:
        td3.main(argv)
    out, err = capsys.readouterr()
    assert exit_info.value.code == 2 and len(err.strip().splitlines()) == 1 and "--buffer-size" in err
    assert "free" in err and re.search(r"replay buffer: 2,000,000,000 steps = .* \([\d.]+ GiB\) on cpu", out)
    assert not (tmp_path / "run").exists()


def test_foreign_checkpoints_exit_2(smoke_run, capsys):
    # the other mismatches (tasks, sizes, envs, buffer) are checked by test_checkpoint_round_trip_...
    ckpt = smoke_run[0] / "checkpoints"
    flags = ["--embedding", "minilm", "--checkpoint", str(ckpt / "latest.pt")]
    in_process_error(["--tasks", *SMOKE_TASKS, *TINY, *flags], capsys, "embedding=mmbench", "--embedding")
    flags = ["--checkpoint", str(ckpt / "step_1500.pt")]
    in_process_error(["--tasks", *SMOKE_TASKS, *TINY, *flags], capsys, "no replay", "latest.pt")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize(
    "compile_flag",
    [[], ["--compile"], ["--cudagraphs"], ["--compile", "--cudagraphs"], ["--cudagraphs", "--bf16"]],
)
def test_smoke_cuda(tmp_path, compile_flag):
    flags = "--tasks cartpole-balance mujoco-reacher --device cuda --total-timesteps 2000".split()
    proc = run_script(
        *flags, *TINY, *compile_flag, "--learning-starts", "500", "--run-dir", str(tmp_path / "run")
    )
    assert final_line(proc)[0] == 2000
    assert re.search(r"replay buffer: .* on cuda", proc.stdout)
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["device"].startswith("cuda")


# ------------------------------------------------------------------------------------------------------------
# Several processes (torchrun, gloo on CPU)
# ------------------------------------------------------------------------------------------------------------


def equivalence_agent(dist: "td3.Dist | None" = None) -> td3.TD3Agent:
    """One fixed agent whose update reads both reduced statistics: a Q spread above 1 (the running scale moves)
    and a heavy pre-activation penalty (its divisor is the batch's number of real action dims). No target
    noise: it is drawn per sample on each rank and so is the one thing a rank's share does not reproduce."""
    torch.manual_seed(0)
    agent = make_agent(target_policy_noise=0.0, pre_activ_weight=1.0, seed=7)
    with torch.no_grad():
        agent.critic.weights[-1].mul_(20.0)
        agent.critic_target.weights[-1].mul_(20.0)
    agent.dist = dist or td3.Dist()
    return agent


def updated_state(agent: td3.TD3Agent) -> dict[str, torch.Tensor]:
    """Parameters, buffers (the running scale) and the optimizers' moments (which hold the gradients)."""
    out = {k: v.detach().clone() for k, v in agent.state_dict().items()}
    for name, opt in (("actor", agent.actor_opt), ("critic", agent.critic_opt)):
        for i, p in enumerate(opt.param_groups[0]["params"]):
            for k in ("exp_avg", "exp_avg_sq"):
                out[f"{name}_opt.{i}.{k}"] = opt.state[p][k].clone()
    return out


def _equivalence_worker(rank: int, store: str, out: str) -> None:
    import torch.distributed as tdist

    torch.set_num_threads(1)
    tdist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=2)
    try:
        agent = equivalence_agent(td3.Dist(rank, 2, 0, tdist.group.WORLD))
        share = {k: v.chunk(2)[rank] for k, v in make_batch(batch=64).items()}
        agent.update(share)
        torch.save(updated_state(agent), f"{out}/rank{rank}.pt")
    finally:
        tdist.destroy_process_group()


def test_distributed_update_equals_single_process_update(tmp_path):
    import torch.multiprocessing as mp

    mp.spawn(_equivalence_worker, args=(str(tmp_path / "store"), str(tmp_path)), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    agent = equivalence_agent()
    batch = make_batch(batch=64)
    mask_sums = [agent.action_mask[t].sum() for t in batch["task"].chunk(2)]
    assert mask_sums[0] != mask_sums[1], "the halves must differ in real action dims"
    agent.update(batch)
    single = updated_state(agent)
    assert single["q_scale"] > 1.0, "the running scale must move for the test to check its reduction"
    assert single.keys() == ranks[0].keys() == ranks[1].keys()
    for k, v in single.items():
        assert torch.equal(ranks[0][k], ranks[1][k]), k
        torch.testing.assert_close(ranks[0][k], v, atol=1e-6, rtol=1e-5, msg=k)


DDP_TASKS = ["cartpole-balance", "pendulum-swingup"]
DDP_STEPS, DDP_RESUMED, DDP_STARTS, DDP_EVERY, DDP_LOG = 1000, 1500, 500, 500, 250  # evaluations = saves
DDP_ARGS = ["--device", "cpu", "--tasks", *DDP_TASKS, "--model-size", "small", "--batch-size", "64"]
DDP_ARGS += ["--eval-episodes", "1", "--buffer-size", "2000", "--learning-starts", str(DDP_STARTS)]
DDP_ARGS += ["--eval-every", str(DDP_EVERY), "--save-every", str(DDP_EVERY), "--log-every", str(DDP_LOG)]
DDP_ARGS += ["--probe-size", "20"]


def run_torchrun(*argv: str, nproc: int = 2, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    launch = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}"]
    cmd = [*launch, str(ROOT / "td3_multitask.py"), *argv]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("td3_ddp") / "run"
    proc = run_torchrun(
        *DDP_ARGS, "--total-timesteps", str(DDP_STEPS), "--save-features", "--run-dir", str(run_dir)
    )
    return run_dir, proc


def test_torchrun_two_processes_train_evaluate_and_save_one_set_of_files(ddp_run):
    run_dir, proc = ddp_run
    assert final_line(proc)[0] == DDP_STEPS
    lines = proc.stdout.strip().splitlines()
    assert sum(line.startswith("params (") for line in lines) == 1  # rank 0 alone prints
    assert re.search(r"replay per rank: 1,000 steps = 1 envs x ", proc.stdout)
    evals = range(0, DDP_STEPS + 1, DDP_EVERY)
    rows = read_csv(run_dir / "eval.csv")
    assert [(int(r["step"]), r["task"]) for r in rows] == [(s, t) for s in evals for t in DDP_TASKS]
    config = json.loads((run_dir / "config.json").read_text())
    assert config["world_size"] == 2 and config["num_envs"] == 2
    files = {p.name for p in run_dir.iterdir() if not p.name.startswith("events.")}
    assert files == {"checkpoints", "config.json", "eval.csv", "train.csv", "repr.csv", "features.npz"}
    assert len(list(run_dir.glob("events.out.tfevents.*"))) == 1
    train = read_csv(run_dir / "train.csv")
    assert [int(r["step"]) for r in train] == list(range(DDP_LOG, DDP_STEPS + 1, DDP_LOG))
    assert int(train[-1]["updates"]) == int((DDP_STEPS - DDP_STARTS) * 0.075)  # --utd over all ranks' envs
    probe_steps = [int(r["step"]) for r in read_csv(run_dir / "repr.csv")]
    assert probe_steps == [s for s in evals if s >= DDP_STARTS]  # the metrics over both ranks' probe states
    feats = np.load(run_dir / "features.npz")
    assert np.bincount(feats["task_ids"]).tolist() == [20, 20] and list(feats["task_names"]) == DDP_TASKS
    saved = {p.name for p in (run_dir / "checkpoints").iterdir()}
    assert saved == {"latest.pt", "latest.rank1.pt", *(f"step_{s}.pt" for s in evals if s)}


def agent_tensors(state: dict) -> dict[str, torch.Tensor]:
    """Every tensor of a checkpoint's agent state: networks, optimizer states, running scale, member generator."""
    agent, out = state["agent"], {}
    for net in td3.TD3Agent.NETWORKS:
        out |= {f"{net}.{k}": v for k, v in agent[net].items()}
    for name in ("actor_opt", "critic_opt"):
        out |= {f"{name}.{i}.{k}": v for i, st in agent[name]["state"].items() for k, v in st.items()}
    return out | {"q_scale": agent["q_scale"], "member_rng": agent["member_rng"]}


def test_torchrun_ranks_write_their_own_replay_and_the_same_agent(ddp_run):
    """latest.pt (rank 0) and latest.rank1.pt: each rank's own replay (one env each) and RNG states, and the
    agent states bit for bit equal: the ranks started from the same seed and took the same averaged steps."""
    folder = ddp_run[0] / "checkpoints"
    ranks = [torch.load(folder / name, map_location="cpu", weights_only=False) for name in LATEST_FILES]
    assert [r["sizes"]["world_size"] for r in ranks] == [2, 2]
    assert [r["buffer"]["obs"].shape[0] for r in ranks] == [1, 1]
    assert ranks[0]["agent"]["num_updates"] == ranks[1]["agent"]["num_updates"] > 0
    assert ranks[0]["counters"]["global_step"] == ranks[1]["counters"]["global_step"] == DDP_STEPS
    mine, theirs = agent_tensors(ranks[0]), agent_tensors(ranks[1])
    assert mine.keys() == theirs.keys() and len(mine) > 20
    for k, v in mine.items():
        assert torch.equal(v, theirs[k]), k
    assert not torch.equal(ranks[0]["rng"]["torch"], ranks[1]["rng"]["torch"])  # each rank its own stream
    assert not torch.equal(ranks[0]["buffer"]["obs"], ranks[1]["buffer"]["obs"])  # and its own task's replay


def test_torchrun_resume_and_single_process_uses_of_its_checkpoints(ddp_run, tmp_path):
    run_dir, _ = ddp_run
    resumed = tmp_path / "resumed"
    subprocess.run(["cp", "-r", str(run_dir), str(resumed)], check=True)
    latest = str(resumed / "checkpoints" / "latest.pt")
    proc = run_torchrun(*DDP_ARGS, "--total-timesteps", str(DDP_RESUMED), "--checkpoint", latest)
    assert final_line(proc)[0] == DDP_RESUMED
    rows = read_csv(resumed / "eval.csv")  # appended to
    evals = range(0, DDP_RESUMED + 1, DDP_EVERY)
    assert [(int(r["step"]), r["task"]) for r in rows] == [(s, t) for s in evals for t in DDP_TASKS]
    train = [r for r in read_csv(resumed / "train.csv") if r["sps"]]
    assert [int(r["step"]) for r in train] == list(range(DDP_LOG, DDP_RESUMED + 1, DDP_LOG))
    assert int(train[-1]["updates"]) == int((DDP_RESUMED - DDP_STARTS) * 0.075)
    # one process can evaluate (and finetune) from its checkpoints
    step_file = str(run_dir / "checkpoints" / f"step_{DDP_EVERY}.pt")
    proc = run_script(*DDP_ARGS, "--checkpoint", step_file, "--eval-only", "--run-dir", str(tmp_path / "ev"))
    assert final_line(proc)[0] == DDP_EVERY
    assert [r["task"] for r in read_csv(tmp_path / "ev" / "eval.csv")] == DDP_TASKS


# ------------------------------------------------------------------------------------------------------------
# Pixels (--obs rgb, a tiny random DINOv2 through the real loading path) and --capture-video
# ------------------------------------------------------------------------------------------------------------

LATEST_FILES = ("latest.pt", "latest.rank1.pt")


def test_resume_refuses_another_world_size_and_a_missing_or_mismatched_rank_file(
    ddp_run, tmp_path, monkeypatch, capsys
):
    """Each rank reads its own file before the process group exists, so each check is one line on that rank."""
    folder = tmp_path / "checkpoints"
    subprocess.run(["cp", "-r", str(ddp_run[0] / "checkpoints"), str(folder)], check=True)
    argv = [*DDP_ARGS, "--total-timesteps", str(DDP_RESUMED), "--checkpoint", str(folder / "latest.pt")]
    in_process_error(argv, capsys, "world_size=2", "--nproc-per-node")  # a single process
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    rank1 = torch.load(folder / "latest.rank1.pt", map_location="cpu", weights_only=False)
    (folder / "latest.rank1.pt").unlink()
    in_process_error(argv, capsys, "latest.rank1.pt", "does not exist")
    rank1["counters"]["global_step"] = DDP_EVERY  # a rank file of another step (an interrupted save)
    torch.save(rank1, folder / "latest.rank1.pt")
    in_process_error(argv, capsys, "latest.rank1.pt", f"step {DDP_EVERY}", f"step {DDP_STEPS}")


RGB_TASKS = ["mujoco-reacher", "pygame-landing"]  # 50- and 200-step episodes; both render fast here
RGB_ARGS = (
    "--model-size small --batch-size 32 --eval-episodes 1 --learning-starts 100 --total-timesteps 200".split()
)
RGB_ARGS += ["--log-every", "100"]


@pytest.fixture(scope="module")
def tiny_dinov2(tmp_path_factory):
    return envs.make_tiny_dinov2(tmp_path_factory.mktemp("tiny_dinov2"))  # 32-d features, 224 x 224 frames


def read_video(path: Path) -> np.ndarray:
    import imageio

    return np.stack(imageio.mimread(str(path), format="FFMPEG", memtest=False))


def test_rgb_observations_feed_the_replay_and_the_networks_and_the_encoder_stays_frozen(tiny_dinov2):
    """--obs rgb: the env's observations are [s, f] tensors (s the padded state, f two stacked 32-d features) and
    its final observations the same layout in the done rows; the buffer stores the native state and the features
    (the final record included), gives them back at the networks' width; updates never touch the encoder."""
    encoder = envs.VisionEncoder(str(tiny_dinov2))
    frozen = params(encoder.model)
    rng = np.random.default_rng(0)
    features = encoder.encode(rng.integers(0, 256, (4, 224, 224, 3), dtype=np.uint8))  # (4, 32)
    state = torch.zeros(2, 128)
    state[:, :4] = torch.as_tensor(rng.standard_normal((2, 4)), dtype=torch.float32)
    x = torch.cat([state, features[:2], features[2:]], 1)  # what envs.make_multitask_env(obs="rgb") returns
    final_x = torch.cat([state + 1, features[2:], features[:2]], 1)
    buf = td3.ReplayBuffer(2, 30, 3, np.arange(2), 4, 2, "episodes", "cpu", feature_dim=64)
    assert buf.obs.shape == (60, 4 + 64)
    assert td3.ReplayBuffer.nbytes(2, 30, 4, 2, 64) == sum(getattr(buf, k).nbytes for k in buf.FIELDS)
    for t in range(8):
        done = np.array([False, t == 5])
        buf.add(x, np.zeros((2, 16), np.float32), np.ones(2, np.float32), np.zeros(2, bool), done, final_x)
    torch.testing.assert_close(buf.obs[0], torch.cat([x[0, :4], x[0, 128:]]))
    torch.testing.assert_close(buf.obs[30 + 6], torch.cat([final_x[1, :4], final_x[1, 128:]]))  # env 1's end
    batch = buf.sample(16)
    assert batch["obs"].shape == batch["next_obs"].shape == (16, 128 + 64)
    torch.testing.assert_close(batch["obs"][:, :128][:, 4:], torch.zeros(16, 124))  # the padding, rebuilt
    tables = torch.randn(2, 8), torch.ones(2, 16), torch.tensor([0.99, 0.99])
    agent = td3.TD3Agent(tables, td3.Args(), dict(hidden_dim=32, num_layers=2, num_q=3), obs_dim=128 + 64)
    before = params(agent.actor) + params(agent.critic)
    for _ in range(2):
        agent.update(buf.sample(16))
    assert not same(before, params(agent.actor) + params(agent.critic))
    assert same(frozen, params(encoder.model)) and not any(p.requires_grad for p in encoder.parameters())


@pytest.fixture(scope="module")
def rgb_run(tmp_path_factory, tiny_dinov2):
    # two envs of one 50-step task: batched encoding, episodes that end (infos["final_rgb"]) in training
    run_dir = tmp_path_factory.mktemp("td3_rgb") / "run"
    flags = "--tasks mujoco-reacher --envs-per-task 2 --total-timesteps 100 --learning-starts 60 --obs rgb".split()
    flags += "--frame-stack 2 --eval-every 0 --capture-video".split()
    proc = run_script(*RGB_ARGS, *flags, "--vision-model", str(tiny_dinov2), "--run-dir", str(run_dir))
    return run_dir, proc


def test_rgb_smoke_run_trains_on_features_and_records_them(rgb_run, tiny_dinov2):
    run_dir, proc = rgb_run
    assert final_line(proc)[0] == 100
    assert [(r["step"], r["task"]) for r in read_csv(run_dir / "eval.csv")] == [("100", "mujoco-reacher")]
    encoder = envs.VisionEncoder(str(tiny_dinov2))
    assert (
        f"vision encoder: {tiny_dinov2} ({encoder.num_parameters:,} params, 32-d features x 2 frames"
        in proc.stdout
    )
    per_record = td3.ReplayBuffer.nbytes(1, 1, 11, 2, 64)  # 11 state dims + 2 frames of 32-d features
    assert re.search(f"replay buffer: .* records x {per_record} bytes", proc.stdout)
    assert re.search(r"params \(small, mmbench task embedding 512-d, features 64\): td3 ", proc.stdout)
    config = json.loads((run_dir / "config.json").read_text())
    assert config["args"]["obs"] == "rgb" and config["args"]["vision_model"] == str(tiny_dinov2)
    assert config["vision_params"] == encoder.num_parameters and config["feature_dim"] == 2 * 32
    assert (config["obs_dim"], config["action_dim"]) == (11, 2)  # the mixture's widest native widths
    train = [r for r in read_csv(run_dir / "train.csv") if r["sps"]]
    assert int(train[-1]["updates"]) == int(40 * 0.075) and math.isfinite(float(train[-1]["value_loss"]))
    latest = torch.load(run_dir / "checkpoints" / "latest.pt", map_location="cpu", weights_only=False)
    stored, count = latest["buffer"]["obs"], latest["buffer"]["count"]
    assert stored.shape[::2] == (2, 11 + 64)  # the replay stores features, not pixels
    assert list(count) == [50 + 1, 50 + 1]  # per env: one 50-step episode and its last observation
    assert stored[:, :51, 11:].abs().sum(-1).min() > 0  # every record has its features, the final one too
    assert latest["args"]["obs"] == "rgb" and latest["sizes"]["feature_dim"] == 64
    # one file per task; frames: the reset frame to the one before the last step = the episode's length
    assert read_video(run_dir / "videos" / "mujoco-reacher" / "step_100.mp4").shape == (50, 224, 224, 3)


def test_rgb_missing_weights_exit_2_with_one_line(tmp_path, capsys):
    """In process (a subprocess is mostly import time): a model in no local cache stops the run before it starts."""
    name = "facebook/dinov2-not-in-any-cache"
    with pytest.raises(SystemExit) as exit_info:
        td3.main(
            [
                "--tasks",
                "mujoco-reacher",
                "--obs",
                "rgb",
                "--vision-model",
                name,
                "--run-dir",
                str(tmp_path / "run"),
            ]
        )
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert exit_info.value.code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert f"'{name}' are not on this machine" in lines[0] and f"hf download {name}" in lines[0]
    assert not (tmp_path / "run").exists()


def test_capture_video_of_a_state_run_under_torchrun(tmp_path):
    """Each rank records its own task; rank 0 writes both files; every second evaluation (0 and 200)."""
    run_dir = tmp_path / "run"
    flags = "--device cpu --eval-every 100 --capture-video --video-every 2".split()
    proc = run_torchrun("--tasks", *RGB_TASKS, *RGB_ARGS, *flags, "--run-dir", str(run_dir))
    assert final_line(proc)[0] == 200
    for task, length in zip(RGB_TASKS, (50, 200), strict=True):
        assert sorted(p.name for p in (run_dir / "videos" / task).iterdir()) == ["step_0.mp4", "step_200.mp4"]
        assert read_video(run_dir / "videos" / task / "step_0.mp4").shape == (length, 224, 224, 3)
    assert len([r for r in read_csv(run_dir / "eval.csv")]) == 3 * len(RGB_TASKS)
    try:  # SummaryWriter.add_video needs moviepy.editor (moviepy 1.x)
        tensorboard_video = importlib.util.find_spec("moviepy.editor") is not None
    except ImportError:
        tensorboard_video = False
    if tensorboard_video:
        from tensorboard.backend.event_processing import event_accumulator

        events = event_accumulator.EventAccumulator(str(run_dir), size_guidance={"images": 0})
        events.Reload()
        assert {f"videos/{t}" for t in RGB_TASKS} <= set(events.Tags()["images"])
    else:
        assert proc.stdout.count("TensorBoard's add_video needs moviepy 1.x") == 1


# ------------------------------------------------------------------------------------------------------------
# Learning check
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_cartpole_balance_learns(tmp_path):
    # One env gets only 0.075 updates per step under the preset (1,312 updates in 20k steps: score 0.38 there);
    # UTD 0.5 at batch 128 keeps the samples drawn per env step near the preset's (64 vs 77).
    flags = "--tasks cartpole-balance --model-size small --utd 0.5 --batch-size 128 --total-timesteps 20000".split()
    flags += "--eval-every 5000 --torch-threads 2".split()
    proc = run_script(*flags, "--run-dir", str(tmp_path / "run"), timeout=4 * 3600)
    step, score = final_line(proc)
    print(f"cartpole-balance: step={step} score={score:.3f}")
    assert step == 20000 and score >= 0.7
