"""Tests of ppo_mbrep.py: GAE, PPO losses, the representation loss, model sizes, checkpoints, smoke runs."""

import copy
import csv
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import ppo_mbrep  # noqa: E402


def run_script(*flags: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = os.environ | {"MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "ppo_mbrep.py", *flags]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)


def read_csv(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def final_line(out: str) -> str:
    return out.strip().splitlines()[-1]


TINY = ("--num-envs", "2", "--num-steps", "512", "--num-minibatches", "4", "--update-epochs", "2")


# --- GAE ------------------------------------------------------------------------------------------------------


def test_gae_hand_computed_with_truncation_and_termination():
    # env 0: step 1 terminates, step 2 is truncated with V(final_obs) = 0.9; env 1 never ends
    gamma, lam = 0.9, 0.8
    rewards = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    values = torch.tensor([[0.5, 0.0], [0.4, 0.0], [0.3, 0.0], [0.2, 0.0]])
    last_value = torch.tensor([0.1, 1.0])
    term = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    trunc = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    final_values = torch.tensor([[7.0, 7.0], [7.0, 7.0], [0.9, 7.0], [7.0, 7.0]])  # 7s must never be read
    adv, ret = ppo_mbrep.compute_gae(rewards, values, last_value, term, trunc, final_values, gamma, lam)
    # env 0: deltas 1+.9*.4-.5, 1-.4 (terminal), 1+.9*.9-.3 (truncated: bootstrap V(final)), 1+.9*.1-.2
    # the recursion is cut after steps 1 and 2, so only A_0 carries A_1
    expected0 = [0.86 + gamma * lam * 0.6, 0.6, 1.51, 0.89]
    expected1 = [0.9 * 0.72**3, 0.9 * 0.72**2, 0.9 * 0.72, 0.9]
    torch.testing.assert_close(adv, torch.tensor([expected0, expected1]).T)
    torch.testing.assert_close(ret, adv + values)


# --- PPO losses -----------------------------------------------------------------------------------------------


def test_clipped_surrogate_and_value_clipping_values():
    new_logprob = torch.log(torch.tensor([1.5, 0.5, 1.1]))
    old_logprob = torch.zeros(3)
    adv = torch.tensor([1.0, 1.0, -1.0])
    new_value, old_value = torch.tensor([1.0, -0.1, 0.5]), torch.zeros(3)
    returns = torch.tensor([2.0, 0.0, 0.0])
    pg, v, stats = ppo_mbrep.ppo_losses(
        new_logprob, old_logprob, adv, new_value, old_value, returns, 0.2, True
    )
    # per sample max(-A r, -A clip(r)): max(-1.5,-1.2), max(-0.5,-0.8), max(1.1,1.1)
    assert pg.item() == pytest.approx((-1.2 - 0.5 + 1.1) / 3)
    # clipped values 0.2, -0.1, 0.2 -> squared errors max((1, 3.24), (.01, .01), (.25, .04))
    assert v.item() == pytest.approx(0.5 * (3.24 + 0.01 + 0.25) / 3)
    assert stats["clipfrac"].item() == pytest.approx(2 / 3)
    _, v_plain, _ = ppo_mbrep.ppo_losses(
        new_logprob, old_logprob, adv, new_value, old_value, returns, 0.2, False
    )
    assert v_plain.item() == pytest.approx(0.5 * (1.0 + 0.01 + 0.25) / 3)


# --- representation -------------------------------------------------------------------------------------------


def fake_rollout(num_steps=32, num_envs=2, obs_dim=5, action_dim=2) -> dict:
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(num_steps + 1, num_envs, obs_dim, generator=g)
    dones = (torch.rand(num_steps, num_envs, generator=g) < 0.1).float()
    return {
        "obs": obs[:-1],
        "next_obs": obs[1:],
        "actions": torch.randn(num_steps, num_envs, action_dim, generator=g),
        "rewards": torch.randn(num_steps, num_envs, generator=g),
        "terminations": dones,
        "dones": dones,
    }


def test_representation_loss_decreases_on_fixed_batch():
    torch.manual_seed(0)
    agent = ppo_mbrep.Agent(5, 2, "small", mb_rep=True, detach_rep=True)
    window = ppo_mbrep.sample_windows(fake_rollout(), 64, 5)
    assert window["obs"].shape == (64, 5) and window["next_obs"].shape == (64, 5, 5)
    params = [p for m in agent.rep_modules() for p in m.parameters()]
    optimizer = torch.optim.Adam(params, lr=1e-3)
    losses = []
    for _ in range(150):
        loss, stats = ppo_mbrep.representation_loss(agent, window)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        torch._foreach_lerp_(list(agent.target_encoder.parameters()), list(agent.encoder.parameters()), 0.01)
        losses.append(loss.item())
    assert set(stats) == {"rep_loss", "rep_dynamics_loss", "rep_reward_loss", "rep_done_loss"}
    assert losses[-1] < 0.5 * losses[0]


def test_rep_mask_ignores_steps_after_episode_end():
    torch.manual_seed(0)
    agent = ppo_mbrep.Agent(5, 2, "small", mb_rep=True, detach_rep=True)
    window = ppo_mbrep.sample_windows(fake_rollout(), 8, 3)
    window["dones"][:] = 0.0
    window["dones"][:, 0] = 1.0  # every window ends its episode at its first step
    base, _ = ppo_mbrep.representation_loss(agent, window)
    window["rewards"][:, 1:] += 100.0  # rewards of the next episode must not matter
    changed, _ = ppo_mbrep.representation_loss(agent, window)
    assert changed.item() == pytest.approx(base.item())


def test_separate_mode_keeps_ppo_gradient_out_of_encoder():
    for detach, reaches in ((True, False), (False, True)):
        agent = ppo_mbrep.Agent(5, 2, "small", mb_rep=True, detach_rep=detach)
        _, logprob, _, value = agent.get_action_and_value(torch.randn(4, 5))
        (logprob.sum() + value.sum()).backward()
        grad = agent.encoder.net[0].weight.grad
        assert (grad is not None and grad.abs().sum() > 0) == reaches


@pytest.mark.parametrize("mb_rep, rep_optimizer", [(False, "separate"), (True, "separate"), (True, "joint")])
def test_update_trains_the_right_parameters(mb_rep, rep_optimizer):
    torch.manual_seed(0)
    args = ppo_mbrep.Args(mb_rep=mb_rep, rep_optimizer=rep_optimizer, num_minibatches=4, update_epochs=2)
    agent = ppo_mbrep.Agent(5, 2, "small", mb_rep, rep_optimizer == "separate")
    rollout = fake_rollout()
    with torch.no_grad():
        actions, logprobs, _, values = agent.get_action_and_value(rollout["obs"])
    rollout |= {"actions": actions, "logprobs": logprobs, "values": values}
    rollout |= {"advantages": torch.randn_like(values), "returns": values + torch.randn_like(values)}
    before = copy.deepcopy(agent.state_dict())
    metrics = ppo_mbrep.update(agent, ppo_mbrep.make_optimizers(agent, args), rollout, args)
    assert all(torch.isfinite(v) for v in metrics.values())
    assert ("rep_loss" in metrics) == mb_rep
    changed = {k for k, v in agent.state_dict().items() if not torch.equal(v, before[k])}
    assert "actor_mean.0.weight" in changed and "critic.0.weight" in changed and "actor_logstd" in changed
    if mb_rep:  # encoder, latent model and the EMA target all move
        assert {"encoder.net.0.weight", "model.net.0.weight", "target_encoder.net.0.weight"} <= changed


# --- model sizes ----------------------------------------------------------------------------------------------


def test_parameter_counts_increase_with_size_and_trunks_match():
    sizes = list(ppo_mbrep.MODEL_SIZES)
    for mb_rep in (False, True):
        totals = [ppo_mbrep.Agent(17, 6, s, mb_rep, True).parameter_counts()["total"] for s in sizes]
        assert all(b > 2.5 * a for a, b in zip(totals[:-1], totals[1:], strict=True)), totals
    for s in sizes:
        plain, mb = ppo_mbrep.Agent(17, 6, s, False, True), ppo_mbrep.Agent(17, 6, s, True, True)
        hidden_plain = [p.shape for p in plain.actor_mean[2:].parameters()]
        assert hidden_plain == [p.shape for p in mb.actor_mean[2:].parameters()]
        assert "encoder" in mb.parameter_counts() and "encoder" not in plain.parameter_counts()


# --- checkpoints ----------------------------------------------------------------------------------------------


def make_agent_state(mb_rep: bool, seed: int):
    torch.manual_seed(seed)
    args = ppo_mbrep.Args(mb_rep=mb_rep)
    agent = ppo_mbrep.Agent(5, 2, "small", mb_rep, True)
    return (
        agent,
        ppo_mbrep.make_optimizers(agent, args),
        ppo_mbrep.RunningMeanStd((5,)),
        ppo_mbrep.RunningMeanStd(),
    )


@pytest.mark.parametrize("mb_rep", [False, True])
def test_checkpoint_reload_gives_identical_deterministic_actions(tmp_path, mb_rep):
    agent, optimizers, obs_rms, ret_rms = make_agent_state(mb_rep, seed=0)
    rng = np.random.default_rng(0)
    obs_rms.update(rng.normal(3.0, 5.0, (100, 5)))
    ret_rms.update(rng.normal(0.0, 2.0, (100,)))
    identity = {"env_id": "X-v4", "model_size": "small", "mb_rep": mb_rep}
    meta = {"identity": identity, "global_step": 7, "iteration": 1, "wallclock_s": 1.0}
    path = tmp_path / "checkpoints" / "latest.pt"
    ppo_mbrep.save_checkpoint(path, agent, optimizers, obs_rms, ret_rms, meta)
    assert not path.with_suffix(".tmp").exists()

    agent2, optimizers2, obs_rms2, ret_rms2 = make_agent_state(mb_rep, seed=1)
    state = ppo_mbrep.load_checkpoint(str(path), agent2, optimizers2, obs_rms2, ret_rms2, identity)
    assert state["global_step"] == 7
    raw = rng.normal(3.0, 5.0, (16, 5))
    with torch.no_grad():
        before = agent.mean_action(torch.as_tensor(obs_rms.normalize(raw)))
        after = agent2.mean_action(torch.as_tensor(obs_rms2.normalize(raw)))
    assert torch.equal(before, after)
    assert ret_rms2.var == ret_rms.var
    with pytest.raises(ppo_mbrep.UsageError):
        ppo_mbrep.load_checkpoint(
            str(path), agent2, optimizers2, obs_rms2, ret_rms2, identity | {"model_size": "large"}
        )


def test_running_mean_std_matches_numpy():
    rms = ppo_mbrep.RunningMeanStd((3,))
    data = np.random.default_rng(0).normal(2.0, 3.0, (300, 3))
    for chunk in np.split(data, 30):
        rms.update(chunk)
    np.testing.assert_allclose(rms.mean, data.mean(0), rtol=1e-4)
    np.testing.assert_allclose(rms.var, data.var(0), rtol=1e-3)


# --- bad input ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--env-id", "NoSuchEnv-v9"], "HalfCheetah-v4"),
        (["--env-id", "CartPole-v1"], "continuous Box action space"),
        (["--total-timesteps", "-5"], "--total-timesteps"),
        (["--num-steps", "4", "--num-minibatches", "1", "--rep-horizon", "5", "--mb-rep"], "--rep-horizon"),
        (["--eval-only"], "--checkpoint"),
    ],
)
def test_bad_input_exits_2_with_one_line(monkeypatch, capsys, flags, needle):
    monkeypatch.setattr(sys, "argv", ["ppo_mbrep.py", *flags])
    with pytest.raises(SystemExit) as exc:
        ppo_mbrep.main()
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_bad_model_size_exits_2(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["ppo_mbrep.py", "--model-size", "huge"])
    with pytest.raises(SystemExit) as exc:
        ppo_mbrep.main()
    assert exc.value.code == 2


# --- smoke runs -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "env_id, mb_rep",
    [("HalfCheetah-v4", "--no-mb-rep"), ("Humanoid-v4", "--no-mb-rep"), ("Humanoid-v4", "--mb-rep")],
)
def test_smoke_runs(tmp_path, env_id, mb_rep):
    out = run_script("--env-id", env_id, mb_rep, *TINY, "--total-timesteps", "2048", "--eval-episodes", "1",
                     "--run-dir", str(tmp_path))  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert final_line(out.stdout).startswith("final: step=2048 avg_score=")
    rows = read_csv(tmp_path / "eval.csv")
    assert [r["step"] for r in rows] == ["0", "2048"] and {r["task"] for r in rows} == {env_id}
    if env_id == "HalfCheetah-v4":
        assert rows[-1]["suite"] == "mujoco" and 0.0 <= float(rows[-1]["score"]) <= 1.0
    else:
        assert rows[-1]["suite"] == "gym" and rows[-1]["score"] == ""
    assert len(read_csv(tmp_path / "train.csv")) == 2
    assert (tmp_path / "checkpoints" / "latest.pt").exists() and (
        tmp_path / "checkpoints" / "step_2048.pt"
    ).exists()
    assert list(tmp_path.glob("events.out.tfevents.*"))


def test_mb_rep_halfcheetah_eval_only_and_resume(tmp_path):
    base = ("--env-id", "HalfCheetah-v4", "--mb-rep", *TINY, "--eval-episodes", "1")
    out = run_script(*base, "--total-timesteps", "2048", "--run-dir", str(tmp_path))
    assert out.returncode == 0, out.stderr[-2000:]
    assert "encoder=" in out.stdout and "latent_model=" in out.stdout
    train = read_csv(tmp_path / "train.csv")
    assert all(math.isfinite(float(r["rep_loss"])) for r in train)
    last_eval = read_csv(tmp_path / "eval.csv")[-1]
    ckpt = str(tmp_path / "checkpoints" / "latest.pt")

    # the reloaded policy with its normalisation statistics reproduces the final evaluation exactly
    out = run_script(*base, "--checkpoint", ckpt, "--eval-only")
    assert out.returncode == 0, out.stderr[-2000:]
    assert final_line(out.stdout) == f"final: step=2048 avg_score={float(last_eval['score']):.3f}"
    assert read_csv(tmp_path / "eval.csv")[-1]["episode_return"] == last_eval["episode_return"]

    out = run_script(*base, "--checkpoint", ckpt, "--total-timesteps", "3072")
    assert out.returncode == 0, out.stderr[-2000:]
    assert final_line(out.stdout).startswith("final: step=3072 ")
    assert [r["step"] for r in read_csv(tmp_path / "train.csv")] == ["1024", "2048", "3072"]

    out = run_script(*base, "--checkpoint", ckpt, "--model-size", "medium", "--total-timesteps", "4096")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1


# --- learning check -------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_ppo_learns_inverted_pendulum(tmp_path):
    out = run_script("--env-id", "InvertedPendulum-v4", "--total-timesteps", "50000", "--eval-every", "10000",
                     "--eval-episodes", "5", "--save-every", "0", "--run-dir", str(tmp_path), timeout=1800)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    returns = [float(r["episode_return"]) for r in read_csv(tmp_path / "eval.csv") if int(r["step"]) <= 50000]
    assert max(returns) >= 500, returns
