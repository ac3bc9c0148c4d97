"""Tests of ppo_mbrep.py: CleanRL's env pipeline and GAE, PPO losses and minibatches, the representation
loss, model sizes, checkpoints, bad input, smoke runs."""

import copy
import csv
import math
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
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


class CounterEnv(gym.Env):
    """Deterministic test env: obs = (t + seed, episode), reward = a * t + 0.5 with a in [-1, 1]. Odd-numbered
    episodes terminate at t = 3, even ones run into the time limit (5 steps) and are truncated."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.offset, self.episode = float(seed), 0
        self.episode, self.t = self.episode + 1, 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        reward = float(action[0]) * self.t + 0.5
        return self._obs(), reward, self.episode % 2 == 1 and self.t == 3, False, {}

    def _obs(self):
        return np.array([self.t + self.offset, self.episode], np.float64)


COUNTER = "PPOTestCounter-v0"
gym.register(id=COUNTER, entry_point=CounterEnv, max_episode_steps=5)


def stats_with_prior(samples: np.ndarray, prior_mass: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Mean and (population) variance of the samples together with gymnasium's prior: `prior_mass`
    pseudo-samples of mean 0 and variance 1."""
    total = len(samples) + prior_mass
    mean = samples.sum(0) / total
    var = (prior_mass * (1.0 + mean**2) + ((samples - mean) ** 2).sum(0)) / total
    return mean, var


# --- CleanRL's env pipeline -----------------------------------------------------------------------------------


def test_wrapper_statistics_and_scaling_match_hand_computation():
    """Per sub-env: the observation statistics see the reset observation, every step's observation and, at an
    episode end, the final and the next reset observation; the reward accumulator G <- gamma (1 - term) G + r
    survives truncations; scaled reward = clip(r / sqrt(var_G + 1e-8), +-10); actions are clipped."""
    gamma, steps = 0.9, 12
    envs = ppo_mbrep.make_train_envs(COUNTER, 2, gamma)
    raw = gym.vector.SyncVectorEnv(
        [lambda: gym.make(COUNTER) for _ in range(2)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    obs, _ = envs.reset(seed=3)
    raw_obs, _ = raw.reset(seed=3)
    seen = [[o] for o in raw_obs]  # what each sub-env's observation normaliser must have seen
    accumulator, accumulated = np.zeros(2), [[], []]
    ends = {"term": 0, "trunc": 0}
    rng = np.random.default_rng(0)
    for _ in range(steps):
        action = rng.uniform(-2.0, 2.0, (2, 1)).astype(np.float32)  # half of them out of bounds
        obs, reward, term, trunc, infos = envs.step(action)
        raw_obs, raw_reward, raw_term, raw_trunc, raw_infos = raw.step(np.clip(action, -1.0, 1.0))
        assert (term == raw_term).all() and (trunc == raw_trunc).all()
        ends["term"] += int(term.sum())
        ends["trunc"] += int(trunc.sum())
        for i in range(2):
            if term[i] or trunc[i]:
                seen[i].append(raw_infos["final_obs"][i])
                mean, var = stats_with_prior(np.array(seen[i]))
                expected_final = np.clip(np.float32((seen[i][-1] - mean) / np.sqrt(var + 1e-8)), -10, 10)
                np.testing.assert_allclose(infos["final_obs"][i], expected_final, rtol=1e-6, atol=1e-6)
            seen[i].append(raw_obs[i])
            mean, var = stats_with_prior(np.array(seen[i]))
            expected_obs = np.clip(np.float32((raw_obs[i] - mean) / np.sqrt(var + 1e-8)), -10, 10)
            np.testing.assert_allclose(obs[i], expected_obs, rtol=1e-6, atol=1e-6)

            accumulator[i] = gamma * (1.0 - raw_term[i]) * accumulator[i] + raw_reward[i]
            accumulated[i].append(accumulator[i])
            _, var_g = stats_with_prior(np.array(accumulated[i]))
            expected_reward = np.clip(raw_reward[i] / np.sqrt(var_g + 1e-8), -10.0, 10.0)
            assert reward[i] == pytest.approx(expected_reward, rel=1e-9, abs=1e-12)
    assert ends == {"term": 4, "trunc": 2}  # steps 3 and 11 terminate, step 8 truncates, on both sub-envs
    assert np.abs(np.array(accumulated)).max() > 0 and (np.abs(reward) <= 10).all()

    states = ppo_mbrep.normaliser_states(envs)
    for i, state in enumerate(states):
        mean, var = stats_with_prior(np.array(seen[i]))
        assert state["obs"]["count"] == pytest.approx(len(seen[i]) + 1e-4, rel=1e-12)
        assert len(seen[i]) == 1 + steps + 3  # three episode ends each add the final observation
        np.testing.assert_allclose(state["obs"]["mean"], mean, rtol=1e-10)
        np.testing.assert_allclose(state["obs"]["var"], var, rtol=1e-10)
        np.testing.assert_allclose(state["accumulator"], [accumulator[i]], rtol=1e-12)
        assert state["return"]["count"] == pytest.approx(steps + 1e-4, rel=1e-12)
    # evaluation's frozen statistics: both sub-envs' observations together, with both priors
    mean, var = stats_with_prior(np.array(seen[0] + seen[1]), prior_mass=2e-4)
    frozen_mean, frozen_var = ppo_mbrep.frozen_obs_statistics(envs)
    np.testing.assert_allclose(frozen_mean, mean, rtol=1e-10)
    np.testing.assert_allclose(frozen_var, var, rtol=1e-10)
    ppo_mbrep.normalize_frozen(raw_obs, frozen_mean, frozen_var)
    assert ppo_mbrep.normaliser_states(envs)[0]["obs"]["count"] == states[0]["obs"]["count"]  # frozen
    envs.close()
    raw.close()


def test_frozen_statistics_of_one_sub_env_are_its_own():
    envs = ppo_mbrep.make_train_envs(COUNTER, 1, 0.99)
    envs.reset(seed=0)
    for _ in range(4):
        envs.step(np.zeros((1, 1), np.float32))
    rms = envs.envs[0].get_wrapper_attr("obs_rms")
    mean, var = ppo_mbrep.frozen_obs_statistics(envs)
    assert np.array_equal(mean, rms.mean) and np.array_equal(var, rms.var)
    envs.close()


def run_counter(tmp_path, monkeypatch, *flags: str) -> list[dict]:
    """Runs ppo_mbrep.main in-process on CounterEnv and records, for each update, the rollout, the agent's
    values of its successor observations (taken before the update changes the agent) and what compute_gae got."""
    records: list[dict] = []
    real_gae, real_update = ppo_mbrep.compute_gae, ppo_mbrep.update

    def gae(rollout, last_value, args):
        # the rollout buffers are reused by the next iteration: keep copies
        final_values = rollout["final_values"].clone() if args.bootstrap_truncation else None
        records.append({"final_values": final_values})
        advantages, returns = real_gae(rollout, last_value, args)
        records[-1] |= {"advantages": advantages, "returns": returns}
        return advantages, returns

    def update(agent, optimizers, rollout, args):
        with torch.no_grad():
            records[-1] |= {"rollout": {k: v.clone() for k, v in rollout.items()}}
            records[-1]["successor_values"] = agent.value(rollout["next_obs"])
        return real_update(agent, optimizers, rollout, args)

    monkeypatch.setattr(ppo_mbrep, "compute_gae", gae)
    monkeypatch.setattr(ppo_mbrep, "update", update)
    sizes = ("--num-envs", "2", "--num-steps", "16", "--num-minibatches", "4", "--update-epochs", "1")
    budget = ("--total-timesteps", "64", "--eval-episodes", "1", "--device", "cpu")
    ppo_mbrep.main(["--env-id", COUNTER, *sizes, *budget, "--run-dir", str(tmp_path), *flags])
    return records


@pytest.mark.parametrize("bootstrap", [False, True])
def test_truncated_return_is_bootstrapped_only_with_the_flag(tmp_path, monkeypatch, bootstrap):
    flag = "--bootstrap-truncation" if bootstrap else "--no-bootstrap-truncation"
    records = run_counter(tmp_path, monkeypatch, flag)
    assert len(records) == 2
    for record in records:
        rollout, returns = record["rollout"], record["returns"]
        trunc = rollout["truncations"].bool()
        assert trunc.any() and rollout["terminations"].bool().any()
        # the return of a truncated step: its reward alone (CleanRL), or plus gamma V(final obs) with the flag
        bootstrap_term = 0.99 * record["successor_values"][trunc]
        expected = rollout["rewards"][trunc] + (bootstrap_term if bootstrap else 0.0)
        torch.testing.assert_close(returns[trunc], expected)
        if bootstrap:
            torch.testing.assert_close(record["final_values"][trunc], record["successor_values"][trunc])
        else:
            assert record["final_values"] is None
        # a terminated step's return is its reward either way
        term = rollout["terminations"].bool()
        torch.testing.assert_close(returns[term], rollout["rewards"][term])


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
    expected1 = [0.9 * 0.72**3, 0.9 * 0.72**2, 0.9 * 0.72, 0.9]
    rollout = {"rewards": rewards, "values": values, "terminations": term, "truncations": trunc}
    rollout["final_values"] = final_values
    # --bootstrap-truncation: env 0 deltas 1+.9*.4-.5, 1-.4 (terminal), 1+.9*.9-.3 (truncated: bootstrap
    # V(final)), 1+.9*.1-.2; the recursion is cut after steps 1 and 2, so only A_0 carries A_1
    args = ppo_mbrep.Args(gamma=gamma, gae_lambda=lam, bootstrap_truncation=True)
    adv, ret = ppo_mbrep.compute_gae(rollout, last_value, args)
    expected0 = [0.86 + gamma * lam * 0.6, 0.6, 1.51, 0.89]
    torch.testing.assert_close(adv, torch.tensor([expected0, expected1]).T)
    torch.testing.assert_close(ret, adv + values)
    # default (CleanRL): the truncated step is terminal, delta 1 - .3, and its return is its reward
    args = ppo_mbrep.Args(gamma=gamma, gae_lambda=lam)
    adv, ret = ppo_mbrep.compute_gae(rollout, last_value, args)
    expected0 = [0.86 + gamma * lam * 0.6, 0.6, 0.7, 0.89]
    torch.testing.assert_close(adv, torch.tensor([expected0, expected1]).T)
    assert ret[2, 0].item() == pytest.approx(1.0)


# --- PPO losses -----------------------------------------------------------------------------------------------


def test_clipped_surrogate_and_value_clipping_values():
    new_logprob = torch.log(torch.tensor([1.5, 0.5, 1.1]))
    old_logprob = torch.zeros(3)
    adv = torch.tensor([1.0, 1.0, -1.0])
    new_value, old_value = torch.tensor([1.0, -0.1, 0.5]), torch.zeros(3)
    returns = torch.tensor([2.0, 0.0, 0.0])
    clipped = ppo_mbrep.Args(clip_coef=0.2, clip_vloss=True)
    pg, v, stats = ppo_mbrep.ppo_losses(new_logprob, old_logprob, adv, new_value, old_value, returns, clipped)
    # per sample max(-A r, -A clip(r)): max(-1.5,-1.2), max(-0.5,-0.8), max(1.1,1.1)
    assert pg.item() == pytest.approx((-1.2 - 0.5 + 1.1) / 3)
    # clipped values 0.2, -0.1, 0.2 -> squared errors max((1, 3.24), (.01, .01), (.25, .04))
    assert v.item() == pytest.approx(0.5 * (3.24 + 0.01 + 0.25) / 3)
    assert stats["clipfrac"].item() == pytest.approx(2 / 3)
    plain = ppo_mbrep.Args(clip_coef=0.2, clip_vloss=False)
    _, v_plain, _ = ppo_mbrep.ppo_losses(new_logprob, old_logprob, adv, new_value, old_value, returns, plain)
    assert v_plain.item() == pytest.approx(0.5 * (1.0 + 0.01 + 0.25) / 3)


def test_minibatches_walk_a_numpy_shuffle_as_cleanrl(monkeypatch):
    """Each epoch reshuffles one index array with numpy's global RNG; minibatches of batch // num_minibatches
    are taken in order and the remainder forms a last, smaller one (11 samples, 3 minibatches: 3, 3, 3, 2)."""
    args = ppo_mbrep.Args(num_minibatches=3, update_epochs=2)
    agent = ppo_mbrep.Agent(5, 2, "small", False, True)
    rollout = fake_rollout(num_steps=11, num_envs=1)
    rollout["obs"][:, 0, 0] = torch.arange(11.0)  # each sample's obs carries its flat index
    with torch.no_grad():
        actions, logprobs, _, values = agent.get_action_and_value(rollout["obs"])
    rollout |= {"actions": actions, "logprobs": logprobs, "values": values}
    rollout |= {"advantages": torch.randn_like(values), "returns": values + torch.randn_like(values)}
    visited = []
    real = agent.get_action_and_value

    def recording(obs, action=None):
        visited.append(obs[:, 0].long().tolist())
        return real(obs, action)

    monkeypatch.setattr(agent, "get_action_and_value", recording)
    np.random.seed(7)
    ppo_mbrep.update(agent, ppo_mbrep.make_optimizers(agent, args), rollout, args)
    np.random.seed(7)
    order, expected = np.arange(11), []
    for _ in range(2):
        np.random.shuffle(order)
        expected += [order[start : start + 3].tolist() for start in range(0, 11, 3)]
    assert visited == expected and [len(v) for v in visited] == [3, 3, 3, 2] * 2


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


def make_agent_state(mb_rep: bool, seed: int, num_envs: int = 2):
    torch.manual_seed(seed)
    args = ppo_mbrep.Args(mb_rep=mb_rep)
    agent = ppo_mbrep.Agent(2, 1, "small", mb_rep, True)
    return agent, ppo_mbrep.make_optimizers(agent, args), ppo_mbrep.make_train_envs(COUNTER, num_envs, 0.99)


@pytest.mark.parametrize("mb_rep", [False, True])
def test_checkpoint_reload_gives_identical_deterministic_actions(tmp_path, capsys, mb_rep):
    agent, optimizers, envs = make_agent_state(mb_rep, seed=0)
    envs.reset(seed=0)
    for _ in range(7):  # moves both sub-envs' statistics and reward accumulators off their initial values
        envs.step(np.full((2, 1), 0.5, np.float32))
    identity = {"env_id": COUNTER, "model_size": "small", "mb_rep": mb_rep}
    meta = {"identity": identity, "global_step": 7, "iteration": 1, "wallclock_s": 1.0}
    path = tmp_path / "checkpoints" / "latest.pt"
    ppo_mbrep.save_checkpoint(path, agent, optimizers, ppo_mbrep.normaliser_states(envs), meta)
    assert not path.with_suffix(".tmp").exists()

    agent2, optimizers2, envs2 = make_agent_state(mb_rep, seed=1)
    state = ppo_mbrep.load_checkpoint(str(path), agent2, optimizers2, envs2, identity)
    assert state["global_step"] == 7
    for saved, loaded in zip(
        ppo_mbrep.normaliser_states(envs), ppo_mbrep.normaliser_states(envs2), strict=True
    ):
        for key in ("obs", "return"):
            assert np.array_equal(saved[key]["mean"], loaded[key]["mean"])
            assert np.array_equal(saved[key]["var"], loaded[key]["var"])
            assert saved[key]["count"] == loaded[key]["count"] > 1
        assert np.array_equal(saved["accumulator"], loaded["accumulator"]) and saved["accumulator"][0] != 0
    stats, stats2 = ppo_mbrep.frozen_obs_statistics(envs), ppo_mbrep.frozen_obs_statistics(envs2)
    raw = np.random.default_rng(0).normal(3.0, 5.0, (16, 2))
    with torch.no_grad():
        before = agent.mean_action(torch.as_tensor(ppo_mbrep.normalize_frozen(raw, *stats)))
        after = agent2.mean_action(torch.as_tensor(ppo_mbrep.normalize_frozen(raw, *stats2)))
    assert torch.equal(before, after)
    _, _, envs3 = make_agent_state(mb_rep, seed=1, num_envs=3)
    old_format = torch.load(path, weights_only=False)
    del old_format["normalisers"]
    torch.save(old_format, tmp_path / "old.pt")
    refused = [
        (path, envs2, identity | {"model_size": "large"}, "model_size"),
        (path, envs3, identity, "--num-envs 2"),
        (tmp_path / "old.pt", envs2, identity, "older ppo_mbrep.py"),
    ]
    for checkpoint, vec, expected_identity, needle in refused:  # one line on stderr, exit 2
        with pytest.raises(SystemExit) as exc:
            ppo_mbrep.load_checkpoint(str(checkpoint), agent2, optimizers2, vec, expected_identity)
        err = capsys.readouterr().err.strip().splitlines()
        assert exc.value.code == 2 and len(err) == 1 and needle in err[0]


# --- bad input ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--env-id", "NoSuchEnv-v9"], "HalfCheetah-v4"),
        (["--env-id", "CartPole-v1"], "continuous Box action space"),
        (["--total-timesteps", "-5"], "--total-timesteps"),
        (["--num-steps", "4", "--num-minibatches", "1", "--rep-horizon", "5", "--mb-rep"], "--rep-horizon"),
        (["--eval-only"], "--checkpoint"),
        (["--num-steps", "7", "--num-minibatches", "2", "--total-timesteps", "7"], "fewer than 2 samples"),
        (["--bootstrap-truncation", "maybe"], "cannot parse the command line '--bootstrap-truncation maybe'"),
        (["--num-step", "64"], "unknown flag --num-step; did you mean --num-steps?"),
        (["--target-kl", "small"], "--target-kl takes a number, got 'small'"),
        (["--device", "tpu"], "invalid --device 'tpu'; valid: auto, cpu, cuda"),
    ],
)
def test_bad_input_exits_2_with_one_line(capsys, flags, needle):
    with pytest.raises(SystemExit) as exc:
        ppo_mbrep.main(flags)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_device_cuda_without_cuda_exits_2_with_one_line(monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(sys, "argv", ["ppo_mbrep.py", "--device", "cuda"])
    with pytest.raises(SystemExit) as exc:
        ppo_mbrep.main()
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "CUDA is not available" in err[0] and "auto, cpu" in err[0]


def test_bad_model_size_exits_2(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["ppo_mbrep.py", "--model-size", "huge"])  # main() reads sys.argv
    with pytest.raises(SystemExit) as exc:
        ppo_mbrep.main()
    assert exc.value.code == 2


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--rep-horizn", "3"], "error: unknown flag --rep-horizn; did you mean --rep-horizon? (see --help)"),
        (["--mb-rep", "yes"], "error: cannot parse the command line '--mb-rep yes' (see --help)"),
    ],
    ids=["misspelled-flag", "refused-by-tyro"],
)
def test_cli_errors_are_one_line_in_a_narrow_ascii_terminal(flags, needle):
    """The whole stderr is one line, however narrow the terminal or plain tyro's boxes: check_flags answers
    before tyro, and tyro's own refusals (here a value after a switch) come with its console output off."""
    env = {"PYTHON_TYRO_UTF8_BOXES": "False", "COLUMNS": "40"}
    out = subprocess.run(
        [sys.executable, "ppo_mbrep.py", *flags],
        cwd=REPO,
        env=os.environ | {"OMP_NUM_THREADS": "1"} | env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.strip() == needle


# --- smoke runs -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "env_id, mb_rep",
    [("HalfCheetah-v4", "--no-mb-rep"), ("Humanoid-v4", "--no-mb-rep"), ("Humanoid-v4", "--mb-rep")],
)
def test_smoke_runs(tmp_path, env_id, mb_rep):
    flags = ("--total-timesteps", "2048", "--eval-episodes", "1", "--run-dir", str(tmp_path))
    out = run_script("--env-id", env_id, mb_rep, *TINY, *flags)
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
    run = ("--env-id", "InvertedPendulum-v4", "--total-timesteps", "50000", "--save-every", "0")
    evaluations = ("--eval-every", "10000", "--eval-episodes", "5", "--run-dir", str(tmp_path))
    out = run_script(*run, *evaluations, timeout=1800)
    assert out.returncode == 0, out.stderr[-2000:]
    returns = [float(r["episode_return"]) for r in read_csv(tmp_path / "eval.csv") if int(r["step"]) <= 50000]
    assert max(returns) >= 500, returns
