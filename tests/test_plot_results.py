"""plot_results.py draws every figure from synthetic run folders and skips unfinished ones."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

import plot_results
from conftest import ROOT

EVAL_HEADER = ["step", "wallclock_s", "task", "suite", "episode_return", "score", "success"]


def _write_run(folder, config, scores, train=None, features=False, table="train.csv"):
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(config))
    with open(folder / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(EVAL_HEADER)
        for i, step in enumerate(range(0, 3000, 1000)):
            for task, suite in (("walker-walk", "dmcontrol"), ("cartpole-balance", "dmcontrol")):
                w.writerow([step, 10.0 * i, task, suite, 1000 * scores[i], scores[i], ""])
    if train:
        with open(folder / table, "w", newline="") as f:  # repr.csv, or train.csv with them (older runs)
            w = csv.writer(f)
            w.writerow(["step", "wallclock_s", *train])
            for i in range(3):
                w.writerow([1000 * i, 10.0 * i, *[v + i for v in train.values()]])
    if features:
        rng = np.random.default_rng(0)
        np.savez(folder / "features.npz", zs=rng.normal(size=(40, 8)), task_ids=np.repeat([0, 1], 20),
                 task_names=np.array(["walker-walk", "cartpole-balance"]))  # fmt: skip


def _make_runs(root):
    metrics = {"srank_zs": 10.0, "pca95_zs": 5.0, "dormant_tau0_actor": 0.1, "value_loss": 1.0}
    for algo, size, utd, seed in [
        ("mrq_multitask", "small", 1.0, 0), ("mrq_multitask", "small", 1.0, 1), ("mrq_multitask", "base", 1.0, 0),
        ("mrq_multitask", "small", 2.0, 0), ("newt_multitask", "small", 1.0, 0), ("td3_multitask", "small", 1.0, 0),
    ]:  # fmt: skip
        config = {
            "exp_name": algo,
            "suite": "dmcontrol",
            "tasks": None,
            "model_size": size,
            "utd": utd,
            "seed": seed,
        }
        scores = [0.1, 0.3 + 0.1 * seed, 0.5 + (size == "base") * 0.1]
        table = "repr.csv" if algo == "mrq_multitask" else "train.csv"
        _write_run(
            root / f"{algo}__{size}__{utd}__{seed}", config, scores, metrics, algo == "mrq_multitask", table
        )
    for size in ("small", "medium"):
        for mb_rep in (False, True):
            config = {"exp_name": "ppo_mbrep", "env_id": "HalfCheetah-v4", "model_size": size, "mb_rep": mb_rep,
                      "seed": 0}  # fmt: skip
            _write_run(root / f"ppo__{size}__{mb_rep}", config, [0.0, 0.0, 0.0])
    (root / "unfinished").mkdir()
    (root / "unfinished" / "config.json").write_text(json.dumps({"exp_name": "mrq_multitask"}))
    with open(root / "unfinished" / "eval.csv", "w") as f:
        f.write(",".join(EVAL_HEADER) + "\n")


def test_every_figure_is_written(tmp_path):
    _make_runs(tmp_path / "runs")
    out = tmp_path / "figures"
    with pytest.warns(UserWarning, match="no finished evaluation"):
        assert plot_results.main([str(tmp_path / "runs"), "--out", str(out)]) == 0
    expected = [
        "score_vs_steps_dmcontrol", "score_vs_hours_dmcontrol", "per_task_dmcontrol", "representation_srank",
        "representation_pca95", "representation_dormant", "score_vs_model_size", "score_vs_utd",
        "ppo_return_vs_model_size", "pca_mrq_multitask__small__1.0__0",
    ]  # fmt: skip
    for name in expected:
        for ext in ("png", "pdf"):
            assert (out / f"{name}.{ext}").stat().st_size > 1000, f"{name}.{ext}"


def test_seeds_of_one_setting_are_pooled(tmp_path):
    _make_runs(tmp_path / "runs")
    with pytest.warns(UserWarning):
        runs = plot_results.find_runs([tmp_path / "runs"])
    groups = plot_results._group(r for r in runs if r.algo == "mrq_multitask")
    assert sorted(len(m) for m in groups.values()) == [1, 1, 2]
    by_algo = {r.algo: r for r in runs}  # repr.csv; an older run's metrics come from its train.csv
    assert by_algo["mrq_multitask"].repr["srank_zs"].tolist() == [10.0, 11.0, 12.0]
    newt = by_algo["newt_multitask"]
    assert not by_algo["mrq_multitask"].train and newt.repr is newt.train


def test_score_vs_data_pools_seeds_per_budget(tmp_path):
    """Data scaling: runs that differ only in --total-timesteps, one point per budget, seeds pooled into a CI."""
    finals = {
        ("mrq_multitask", 1000, 0): 0.4,
        ("mrq_multitask", 1000, 1): 0.6,
        ("mrq_multitask", 4000, 0): 0.8,
        ("mrq_multitask", 4000, 1): 0.9,
        ("newt_multitask", 1000, 0): 0.3,
        ("newt_multitask", 4000, 0): 0.5,
    }
    for (algo, budget, seed), final in finals.items():
        config = {"exp_name": algo, "suite": "dmcontrol", "total_timesteps": budget, "seed": seed}
        _write_run(tmp_path / "runs" / f"{algo}__{budget}__{seed}", config, [0.0, 0.1, final])
    runs = plot_results.find_runs([tmp_path / "runs"])
    points = {algo: p for (algo, _), p in plot_results.scaling_points(runs, "total_timesteps").items()}
    values, mean, low, high = points["mrq_multitask"]
    assert values == [1000, 4000]
    np.testing.assert_allclose(mean, [0.5, 0.85])
    assert low[0] < 0.5 < high[0] and 0.4 <= low[0] and high[0] <= 0.6
    np.testing.assert_allclose(points["newt_multitask"][1:], [[0.3, 0.5]] * 3)  # one seed: no interval
    written = []
    (tmp_path / "figures").mkdir()
    plot_results.plot_scaling(runs, "total_timesteps", tmp_path / "figures", written)
    assert [p.name for p in written] == ["score_vs_data.png", "score_vs_data.pdf"]


def test_bootstrap_band_brackets_the_mean():
    samples = np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]])
    mean, lo, hi = plot_results.bootstrap_band(samples)
    np.testing.assert_allclose(mean, [1.0, 1.0])
    assert lo[0] < 1.0 < hi[0] and lo[1] == hi[1] == 1.0


def test_no_runs_is_an_error(tmp_path):
    out = subprocess.run(
        [sys.executable, "plot_results.py", str(tmp_path)], cwd=ROOT, capture_output=True, text=True
    )
    assert out.returncode == 2 and out.stderr.count("\n") == 1


def test_the_committed_cpu_results_redraw(tmp_path):
    """README's Results figures come from the committed CSVs of results/cpu-dmc-mini (MR.Q, Newt, TD3)."""
    runs = plot_results.find_runs([ROOT / "results" / "cpu-dmc-mini"])
    assert sorted(r.algo for r in runs) == ["mrq_multitask"] * 2 + ["newt_multitask"] + ["td3_multitask"] * 2
    assert plot_results.main([str(ROOT / "results" / "cpu-dmc-mini"), "--out", str(tmp_path)]) == 0
    for name in ("score_vs_steps_dmcontrol", "score_vs_hours_dmcontrol", "per_task_dmcontrol"):
        assert (tmp_path / f"{name}.png").stat().st_size > 1000
