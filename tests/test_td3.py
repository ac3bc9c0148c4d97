"""Tests of td3_multitask.py: unit tests of the TD3 pieces, smoke runs of the script, and a learning check."""

import csv
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import td3_multitask as td3  # noqa: E402

ACTION_DIMS = (1, 3)  # two tasks with 1 and 3 real action dims


def make_agent(hidden: int = 32, num_q: int = 3, **overrides) -> td3.TD3Agent:
    args = td3.Args(**overrides)
    masks = torch.zeros(len(ACTION_DIMS), 16)
    for i, d in enumerate(ACTION_DIMS):
        masks[i, :d] = 1.0
    emb = torch.randn(
        len(ACTION_DIMS), 8, generator=torch.Generator().manual_seed(42)
    )  # fixed, as envs give it
    return td3.TD3Agent(emb, masks, torch.tensor([0.99, 0.95]), args, hidden, 2, num_q)


def make_batch(batch: int = 64, horizon: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs, next_obs = torch.zeros(batch, 128), torch.zeros(batch, 128)
    obs[:, :5], next_obs[:, :5] = torch.randn(batch, 5, generator=g), torch.randn(batch, 5, generator=g)
    return {
        "obs": obs,
        "action": torch.rand(batch, 16, generator=g) * 2 - 1,  # padded dims non-zero, as seeding actions are
        "reward": torch.rand(batch, horizon, generator=g),
        "terminated": torch.zeros(batch, horizon),
        "next_obs": next_obs,
        "task": torch.randint(0, len(ACTION_DIMS), (batch,), generator=g),
    }


def params(module: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


# ------------------------------------------------------------------------------------------------------------
# Unit tests
# ------------------------------------------------------------------------------------------------------------


def test_nstep_clipped_double_q_target_hand_computed():
    reward = torch.tensor([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]])
    terminated = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    discount = torch.tensor([0.5, 0.5, 0.5])
    next_q = torch.tensor([[3.0, 3.0, 3.0], [5.0, 5.0, 5.0], [4.0, -7.0, 4.0]])  # (E=3, B=3)
    y = td3.nstep_target(reward, terminated, discount, next_q, torch.tensor([1, 2]))
    # row 0: 1 + 0.5*2 + 0.25*min(5, 4); row 1: terminal at t=0 -> 1; row 2: terminal at t=1 -> 1 + 0.5*2
    torch.testing.assert_close(y, torch.tensor([3.0, 1.0, 2.0]))
    # member 0 (q=3) is not among the chosen ones; choosing {0, 1} takes min(3, 5)
    y01 = td3.nstep_target(reward[:1], terminated[:1], discount[:1], next_q[:, :1], torch.tensor([0, 1]))
    torch.testing.assert_close(y01, torch.tensor([1 + 1 + 0.25 * 3]))


def test_random_members_are_two_distinct():
    agent = make_agent(num_q=5)
    for _ in range(20):
        m = agent.random_members()
        assert m.shape == (2,) and m[0] != m[1] and 0 <= m.min() and m.max() < 5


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
    torch.manual_seed(1)
    before = agent.critic_loss(batch)[0].item()
    agent.update(batch)
    torch.manual_seed(
        1
    )  # same target noise and members; only the critic weights differ (targets move by tau)
    after = agent.critic_loss(batch)[0].item()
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


def test_replay_windows_stay_inside_episodes_and_wrap():
    horizon, episode, num_envs = 3, 4, 2
    buf = td3.ReplayBuffer(
        2 * 10, num_envs, horizon, np.array([0, 1]), torch.device("cpu")
    )  # 10 rows per env
    for t in range(23):  # wraps the ring twice
        obs = np.zeros((num_envs, 128), np.float32)
        obs[:, 0], obs[:, 1] = t, [0, 1]
        nxt = obs.copy()
        nxt[:, 0] = t + 1
        reward = np.full(num_envs, float(t))
        trunc = np.full(num_envs, (t + 1) % episode == 0)
        buf.add(obs, np.zeros((num_envs, 16)), reward, nxt, np.zeros(num_envs), trunc)
    batch = buf.sample(2000)
    start = batch["obs"][:, 0]
    torch.testing.assert_close(batch["reward"], start[:, None] + torch.arange(horizon).float())
    torch.testing.assert_close(batch["next_obs"][:, 0], start + horizon)
    assert torch.all(batch["obs"][:, 1] == batch["task"])
    # valid starts: inside the last 10 steps (13..22), a full window written, no episode boundary inside
    allowed = {t for t in range(13, 23 - horizon + 1) if t // episode == (t + horizon - 1) // episode}
    assert set(start.long().tolist()) == allowed


def test_parameter_counts_match_mrq_within_ten_percent():
    # the totals mrq_multitask.py prints at small / base with the 384-d MiniLM embedding
    assert td3.mrq_param_count("small", 384) == 1_479_077
    assert td3.mrq_param_count("base", 384) == 5_132_911
    for size, cfg in td3.MODEL_SIZES.items():
        with torch.device("meta"):
            actor = td3.Actor(384, cfg["hidden_dim"], cfg["num_layers"])
            critic = td3.CriticEnsemble(384, cfg["hidden_dim"], cfg["num_layers"], cfg["num_q"], td3.NUM_BINS)
        ours = sum(p.numel() for m in (actor, critic) for p in m.parameters())
        assert abs(ours / td3.mrq_param_count(size, 384) - 1) < 0.1, size


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    agent = make_agent(batch_size=32)
    buf = td3.ReplayBuffer(200, 2, 3, np.array([0, 1]), torch.device("cpu"))
    rng = np.random.default_rng(0)
    for t in range(40):
        buf.add(rng.normal(size=(2, 128)), rng.uniform(-1, 1, (2, 16)), rng.normal(size=2), rng.normal(size=(2, 128)),
                np.zeros(2), np.full(2, (t + 1) % 10 == 0))  # fmt: skip
    for _ in range(3):
        agent.update(buf.sample(32))
    config = {"tasks": ["a", "b"], "model_size": "base", "distributional": True, "embedding": "minilm",
              "q_horizon": 3, "buffer_size": 200}  # fmt: skip
    counters = {
        "global_step": 80,
        "update_tokens": 0.5,
        "next_eval": 100,
        "next_save": 100,
        "next_log": 90,
        "elapsed": 1.0,
    }
    path = td3.save_checkpoint(tmp_path, td3.checkpoint_state(config, agent, buf, counters))
    assert path.name == "step_80.pt" and (tmp_path / "latest.pt").is_file()
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*tmp"))
    agent.update(buf.sample(32))  # the original run goes on from the saved RNG state
    expected = params(agent.actor) + params(agent.critic) + params(agent.critic_target)

    state = td3.load_checkpoint(str(tmp_path / "latest.pt"), config, resume=True)
    torch.manual_seed(123)  # scrambled RNG, fresh weights: everything must come from the file
    fresh, fresh_buf = (
        make_agent(batch_size=32),
        td3.ReplayBuffer(200, 2, 3, np.array([0, 1]), torch.device("cpu")),
    )
    assert td3.restore_checkpoint(state, fresh, fresh_buf) == counters
    assert fresh.num_updates == 3 and fresh_buf.ptr == buf.ptr
    fresh.update(fresh_buf.sample(32))
    assert same(expected, params(fresh.actor) + params(fresh.critic) + params(fresh.critic_target))
    with pytest.raises(ValueError, match="model_size"):
        td3.load_checkpoint(str(tmp_path / "latest.pt"), {**config, "model_size": "small"}, resume=False)
    with pytest.raises(ValueError, match="tasks"):
        td3.load_checkpoint(str(tmp_path / "latest.pt"), {**config, "tasks": ["a"]}, resume=True)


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


@pytest.mark.parametrize("members", [None, 3])
def test_dormant_fraction_counts_planted_dead_units(members):
    torch.manual_seed(0)
    net = td3.mlp(10, 32, 2, 4, members=members)
    net.apply(td3.init_weights)
    x = torch.randn(256, 10) if members is None else torch.randn(members, 256, 10)
    fracs = td3.dormant_fractions(net, lambda: net(x))
    assert fracs[0.025] < 1e-3
    dead = {0: [1, 5, 7], 3: [0, 31]}  # layer index in the Sequential -> planted units
    with torch.no_grad():
        for i, units in dead.items():
            linear, norm = net[i], net[i + 1]  # Linear -> LayerNorm -> Mish: the norm is what Mish sees
            if members is None:
                linear.weight[units], linear.bias[units] = 0.0, 0.0
                norm.weight[units], norm.bias[units] = 0.0, -30.0
            else:  # plant them in member 0 only: the other members' units stay alive
                linear.weight[0][:, units], linear.bias[0][..., units] = 0.0, 0.0
                norm.weight[0][..., units], norm.bias[0][..., units] = 0.0, -30.0
    total = 2 * 32 * (members or 1)
    fracs = td3.dormant_fractions(net, lambda: net(x))
    assert fracs[0.025] == pytest.approx(5 / total)
    assert fracs[0.0] <= fracs[0.025]


# ------------------------------------------------------------------------------------------------------------
# Smoke tests (the script as a subprocess)
# ------------------------------------------------------------------------------------------------------------

SMOKE_TASKS = ["cartpole-balance", "reacher-easy", "mujoco-reacher"]
TINY = ["--model-size", "small", "--batch-size", "64", "--eval-episodes", "1", "--buffer-size", "30000",
        "--learning-starts", "900", "--eval-every", "1500", "--log-every", "300"]  # fmt: skip


def run_script(*argv: str, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(ROOT / "td3_multitask.py"), *argv]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def final_line(proc: subprocess.CompletedProcess) -> tuple[int, float]:
    assert proc.returncode == 0, proc.stderr[-3000:]
    match = re.fullmatch(r"final: step=(\d+) avg_score=(\d\.\d{3})", proc.stdout.strip().splitlines()[-1])
    assert match, proc.stdout[-1000:]
    return int(match[1]), float(match[2])


def read_csv(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("td3") / "run"
    proc = run_script("--tasks", *SMOKE_TASKS, *TINY, "--total-timesteps", "3000", "--save-every", "1500",
                      "--run-dir", str(run_dir), "--save-features", "--probe-size", "50")  # fmt: skip
    return run_dir, proc


def test_smoke_multitask_run_writes_every_output(smoke_run):
    run_dir, proc = smoke_run
    step, score = final_line(proc)
    assert step == 3000 and 0.0 <= score <= 1.0
    assert re.search(r"params \(small, task_dim 384\): td3 [\d,]+ .*\| mrq [\d,]+", proc.stdout)
    rows = read_csv(run_dir / "eval.csv")
    assert list(rows[0]) == td3.EVAL_COLUMNS
    assert sorted({(int(r["step"]), r["task"]) for r in rows}) == sorted(
        (s, t) for s in (0, 1500, 3000) for t in SMOKE_TASKS
    )
    assert {r["task"]: r["suite"] for r in rows} == {
        "cartpole-balance": "dmcontrol",
        "reacher-easy": "dmcontrol",
        "mujoco-reacher": "mujoco",
    }
    assert all(r["success"] == "" for r in rows if r["suite"] == "dmcontrol")
    assert np.mean([float(r["score"]) for r in rows if r["step"] == "3000"]) == pytest.approx(score, abs=1e-3)
    all_rows = read_csv(run_dir / "train.csv")
    assert list(all_rows[0]) == td3.TRAIN_COLUMNS
    train = [
        r for r in all_rows if r["sps"]
    ]  # training-log rows; the others are the per-evaluation metric rows
    assert [int(r["step"]) for r in train] == list(range(300, 3001, 300))
    assert all(r[k] == "" for r in train for k in td3.METRIC_COLUMNS)
    probe_rows = [r for r in all_rows if not r["sps"]]
    assert [int(r["step"]) for r in probe_rows] == [
        1500,
        3000,
    ]  # the step-0 evaluation is in the seeding phase
    for r in probe_rows:
        assert r["wallclock_s"] and all(r[k] == "" for k in td3.LOG_COLUMNS[2:])
        assert all(math.isfinite(float(r[k])) for k in td3.METRIC_COLUMNS)
        assert 1 <= int(r["srank_input"]) <= 128 + 384 and int(r["srank_critic_hidden"]) >= 1
        assert all(0.0 <= float(r[k]) <= 1.0 for k in td3.METRIC_COLUMNS if k.startswith("dormant"))
    feats = np.load(run_dir / "features.npz")
    n = len(SMOKE_TASKS) * 50
    assert feats["input"].shape == (n, 128 + 384) and feats["critic_hidden"].shape == (n, 384)
    assert feats["input"].dtype == np.float32 and feats["task_ids"].dtype == np.int64
    assert sorted(np.bincount(feats["task_ids"])) == [50, 50, 50]
    assert list(feats["task_names"]) == SMOKE_TASKS
    ckpt = torch.load(run_dir / "checkpoints" / "latest.pt", map_location="cpu", weights_only=False)
    assert torch.equal(ckpt["probe"]["task"], torch.as_tensor(feats["task_ids"]))
    trained = [r for r in train if r["value_loss"]]
    assert trained and all(math.isfinite(float(r["value_loss"])) and r["policy_loss"] for r in trained)
    assert int(train[-1]["updates"]) == int((3000 - 900) * 0.075)
    config = json.loads((run_dir / "config.json").read_text())
    assert config["resolved"]["tasks"] == SMOKE_TASKS and config["args"]["model_size"] == "small"
    assert config["versions"]["torch"] and config["resolved"]["learning_starts"] == 900
    assert config["resolved"]["td3_params"] == 1_526_719 and config["resolved"]["mrq_params"] == 1_479_077
    assert {p.name for p in (run_dir / "checkpoints").iterdir()} == {
        "step_1500.pt",
        "step_3000.pt",
        "latest.pt",
    }
    assert list(run_dir.glob("events.out.tfevents.*"))


def test_smoke_resume_continues_the_run(smoke_run, tmp_path):
    run_dir, _ = smoke_run
    resumed = tmp_path / "resumed"  # copy so the other smoke tests keep the original
    subprocess.run(["cp", "-r", str(run_dir), str(resumed)], check=True)
    proc = run_script("--tasks", *SMOKE_TASKS, *TINY, "--total-timesteps", "4500", "--checkpoint",
                      str(resumed / "checkpoints" / "latest.pt"))  # fmt: skip
    assert final_line(proc)[0] == 4500
    steps = [int(r["step"]) for r in read_csv(resumed / "eval.csv")]
    assert sorted(set(steps)) == [0, 1500, 3000, 4500] and steps.count(3000) == 3
    all_rows = read_csv(resumed / "train.csv")
    train = [r for r in all_rows if r["sps"]]
    assert [int(r["step"]) for r in train] == list(range(300, 4501, 300))
    assert [int(r["step"]) for r in all_rows if not r["sps"]] == [1500, 3000, 4500]  # probe kept on resume
    ckpt = torch.load(resumed / "checkpoints" / "latest.pt", map_location="cpu", weights_only=False)
    first = torch.load(run_dir / "checkpoints" / "latest.pt", map_location="cpu", weights_only=False)
    assert torch.equal(ckpt["probe"]["obs"], first["probe"]["obs"])
    assert int(train[-1]["updates"]) == int((4500 - 900) * 0.075)
    assert (resumed / "checkpoints" / "step_4500.pt").is_file()


def test_smoke_eval_only_and_finetune(smoke_run, tmp_path):
    run_dir, _ = smoke_run
    ckpt = str(run_dir / "checkpoints" / "step_1500.pt")
    proc = run_script(
        "--tasks", *SMOKE_TASKS, *TINY, "--checkpoint", ckpt, "--eval-only", "--run-dir", str(tmp_path / "ev")
    )
    assert final_line(proc)[0] == 1500
    assert [r["task"] for r in read_csv(tmp_path / "ev" / "eval.csv")] == SMOKE_TASKS
    proc = run_script("--tasks", "pendulum-swingup", *TINY, "--checkpoint", ckpt, "--finetune", "--total-timesteps",
                      "600", "--learning-starts", "500", "--eval-every", "0", "--run-dir", str(tmp_path / "ft"))  # fmt: skip
    assert final_line(proc)[0] == 600
    rows = read_csv(tmp_path / "ft" / "eval.csv")
    assert [(r["step"], r["task"]) for r in rows] == [("0", "pendulum-swingup"), ("600", "pendulum-swingup")]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--tasks", "walker-wlak"], "walker-walk"),
        (["--suite", "nosuchsuite"], "dmcontrol"),
        (["--total-timesteps", "-5"], "total-timesteps"),
        (["--tasks", "cartpole-balance", "--finetune"], "checkpoint"),
        (["--tasks", "cartpole-balance", "--checkpoint", "/nonexistent/latest.pt"], "does not exist"),
    ],
)
def test_bad_inputs_exit_2_with_one_line(argv, message):
    proc = run_script(*argv, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in proc.stderr


def test_bad_model_size_and_foreign_checkpoint_exit_2(smoke_run):
    assert run_script("--model-size", "huge", timeout=120).returncode == 2  # tyro's own choice error
    ckpt = str(smoke_run[0] / "checkpoints" / "latest.pt")
    proc = run_script("--tasks", "cartpole-balance", *TINY, "--checkpoint", ckpt, timeout=120)
    assert proc.returncode == 2 and "tasks" in proc.stderr and "Traceback" not in proc.stderr
    proc = run_script("--tasks", *SMOKE_TASKS, "--model-size", "base", "--checkpoint", ckpt, timeout=120)
    assert proc.returncode == 2 and "model_size" in proc.stderr


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("compile_flag", [[], ["--compile"]])
def test_smoke_cuda(tmp_path, compile_flag):
    proc = run_script("--tasks", "cartpole-balance", "mujoco-reacher", *TINY, "--device", "cuda", *compile_flag,
                      "--total-timesteps", "2000", "--learning-starts", "500", "--run-dir", str(tmp_path / "run"))  # fmt: skip
    assert final_line(proc)[0] == 2000
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["resolved"]["device"].startswith("cuda")


# ------------------------------------------------------------------------------------------------------------
# Learning check
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_cartpole_balance_learns(tmp_path):
    # One env gets only 0.075 updates per step under the preset (1,312 updates in 20k steps: score 0.38 there);
    # UTD 0.5 at batch 128 keeps the samples drawn per env step near the preset's (64 vs 77).
    proc = run_script("--tasks", "cartpole-balance", "--model-size", "small", "--utd", "0.5", "--batch-size", "128",
                      "--total-timesteps", "20000", "--eval-every", "5000", "--torch-threads", "2",
                      "--run-dir", str(tmp_path / "run"), timeout=4 * 3600)  # fmt: skip
    step, score = final_line(proc)
    print(f"cartpole-balance: step={step} score={score:.3f}")
    assert step == 20000 and score >= 0.7
