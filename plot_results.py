"""Figures of the paper's evidence from run folders: learning curves, wall-clock, scaling, representation metrics.

    python plot_results.py runs/ --out figures/

Reads every run folder under the given roots (a folder holding `config.json` and `eval.csv`, as the training
scripts write them) and draws, as PNG and PDF:

| file | content |
|---|---|
| `score_vs_steps_<suite>` | suite-average normalised score against env steps, mean over seeds with a 95% bootstrap band, one line per algorithm (MR.Q solid, Newt dashed) |
| `score_vs_hours_<suite>` | the same against wall-clock hours |
| `per_task_<suite>` | one panel per task of the suite |
| `representation_<metric>` | SRank, 95%-d and dormant-neuron fractions from `train.csv` over training, one panel per feature or network |
| `score_vs_model_size`, `score_vs_utd`, `score_vs_data` | final score (95% bootstrap CI over seeds) of runs that differ only in model size, in UTD, or in `--total-timesteps` (data scaling) |
| `ppo_return_vs_model_size` | final PPO evaluation return against model size, with and without `--mb-rep` |
| `pca_<run>` | 2-D PCA of the features a run saved with `--save-features`, coloured by task |

A run folder with no finished evaluation is skipped with a warning. Algorithms are told apart by the run's
`exp_name` (the script name by default).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

LABELS = {
    "mrq_multitask": "MR.Q",
    "newt_multitask": "Newt",
    "td3_multitask": "TD3 (no encoder)",
    "ppo_mbrep": "PPO",
}
STYLES = {"mrq_multitask": "-", "newt_multitask": "--", "td3_multitask": ":", "ppo_mbrep": "-."}
MODEL_SIZES = ["small", "medium", "base", "large", "xlarge"]
SETTING_KEYS = ("suite", "tasks", "env_id", "preset", "model_size", "utd", "mb_rep", "mpc", "encoder", "obs",
                "frame_stack", "total_timesteps")  # fmt: skip
SETTING_DEFAULTS = {"obs": "state", "frame_stack": 1}  # runs written before the flags existed
METRIC_PREFIXES = {
    "srank_": "SRank",
    "pca95_": "95%-d (principal components)",
    "dormant_": "dormant-neuron fraction",
}


@dataclass
class Run:
    path: Path
    config: dict
    # (step, wallclock_s, task, suite, episode_return, score)
    evals: list[tuple[int, float, str, str, float, float]]
    train: dict[str, np.ndarray] = field(default_factory=dict)
    repr: dict[str, np.ndarray] = field(default_factory=dict)  # repr.csv (train.csv's own rows in older runs)

    @property
    def algo(self) -> str:
        return str(self.config.get("exp_name", self.path.name.split("__")[0]))

    @property
    def label(self) -> str:
        return LABELS.get(self.algo, self.algo)

    def setting(self, *exclude: str) -> tuple:
        """The settings that define an experiment (seeds of one setting are pooled), less the `exclude` keys."""
        return tuple(
            (k, json.dumps(self.config.get(k, SETTING_DEFAULTS.get(k)), sort_keys=True))
            for k in SETTING_KEYS
            if k not in exclude
        )


def _float(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan


def load_run(path: Path) -> Run | None:
    try:
        config = json.loads((path / "config.json").read_text())
        config = config.get("args", config) | {k: v for k, v in config.items() if k != "args"}
        with open(path / "eval.csv", newline="") as f:
            rows = [
                (int(r["step"]), _float(r["wallclock_s"]), r["task"], r["suite"], _float(r["episode_return"]),
                 _float(r["score"]))
                for r in csv.DictReader(f)
            ]  # fmt: skip
    except (OSError, ValueError, KeyError) as exc:
        warnings.warn(f"skipping {path}: unreadable run ({type(exc).__name__}: {exc})", stacklevel=2)
        return None
    if not rows:
        warnings.warn(f"skipping {path}: no finished evaluation", stacklevel=2)
        return None
    train = read_table(path / "train.csv")
    return Run(path, config, rows, train, read_table(path / "repr.csv") or train)


def read_table(path: Path) -> dict[str, np.ndarray]:
    """column -> values of a CSV's numeric columns (an empty cell: NaN); {} for a missing file."""
    if not path.exists():
        return {}
    with open(path, newline="") as f:
        table = list(csv.DictReader(f))
    columns = {}
    for key in table[0].keys() if table else ():
        try:
            columns[key] = np.array([_float(r[key]) for r in table])
        except ValueError:
            continue
    return columns


def find_runs(roots: list[Path]) -> list[Run]:
    folders = sorted({p.parent for root in roots for p in root.rglob("config.json")})
    return [run for run in map(load_run, folders) if run is not None]


def bootstrap_band(
    samples: np.ndarray, n: int = 1000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and 95% bootstrap interval over the first axis (seeds) of a (seeds, points) array, NaN-aware."""
    rng = np.random.default_rng(seed)
    mean = np.nanmean(samples, axis=0)
    if samples.shape[0] < 2:
        return mean, mean, mean
    idx = rng.integers(0, samples.shape[0], (n, samples.shape[0]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        boots = np.nanmean(samples[idx], axis=1)
    return mean, np.nanpercentile(boots, 2.5, axis=0), np.nanpercentile(boots, 97.5, axis=0)


def curve(run: Run, tasks: set[str] | None = None, value: int = 5) -> dict[int, tuple[float, float]]:
    """step -> (mean over tasks of column `value`, wall-clock s) for one run."""
    by_step: dict[int, list] = defaultdict(list)
    for row in run.evals:
        if tasks is None or row[2] in tasks:
            by_step[row[0]].append(row)
    return {s: (float(np.nanmean([r[value] for r in rs])), rs[0][1]) for s, rs in sorted(by_step.items())}


def _save(fig, out: Path, name: str, written: list[Path]) -> None:
    fig.tight_layout()
    for ext in ("png", "pdf"):
        fig.savefig(out / f"{name}.{ext}", dpi=120)
        written.append(out / f"{name}.{ext}")
    plt.close(fig)


def _draw_band(ax, runs: list[Run], tasks: set[str] | None, x_hours: bool, label: str, style: str) -> None:
    curves = [curve(r, tasks) for r in runs]
    steps = sorted({s for c in curves for s in c})
    scores = np.array([[c.get(s, (math.nan, math.nan))[0] for s in steps] for c in curves])
    x = np.array(steps, dtype=float)
    if x_hours:
        x = np.nanmean([[c.get(s, (math.nan, math.nan))[1] for s in steps] for c in curves], axis=0) / 3600
    mean, lo, hi = bootstrap_band(scores)
    (line,) = ax.plot(x, mean, style, label=f"{label} ({len(runs)} seed{'s' * (len(runs) > 1)})")
    ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2)
    for c in curves if len(runs) > 1 else ():  # each seed, thin, on its own clock
        xs = [c[s][1] / 3600 if x_hours else s for s in c]
        ax.plot(xs, [score for score, _ in c.values()], color=line.get_color(), alpha=0.4, linewidth=0.7)


def plot_learning_curves(runs: list[Run], out: Path, written: list[Path]) -> None:
    suites = sorted({row[3] for r in runs if r.algo != "ppo_mbrep" for row in r.evals})
    for suite in suites:
        tasks = {row[2] for r in runs for row in r.evals if row[3] == suite}
        groups = _group(r for r in runs if r.algo != "ppo_mbrep" and any(row[3] == suite for row in r.evals))
        for x_hours, name in ((False, "steps"), (True, "hours")):
            fig, ax = plt.subplots(figsize=(6, 4))
            for (algo, _), members in groups.items():
                _draw_band(ax, members, tasks, x_hours, _label(members), STYLES.get(algo, "-"))
            ax.set_xlabel("wall-clock hours" if x_hours else "environment steps (all tasks)")
            ax.set_ylabel("normalised score (mean over tasks)")
            ax.set_title(f"{suite}: {len(tasks)} tasks, mean and 95% bootstrap CI over seeds")
            ax.legend(fontsize=7)
            _save(fig, out, f"score_vs_{name}_{suite}", written)
        cols = min(4, len(tasks))
        rows = math.ceil(len(tasks) / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 2.4 * rows), squeeze=False)
        for ax, task in zip(axes.flat, sorted(tasks), strict=False):
            for (algo, _), members in groups.items():
                _draw_band(ax, members, {task}, False, _label(members), STYLES.get(algo, "-"))
            ax.set_title(task, fontsize=8)
            ax.set_xlabel("env steps", fontsize=7)
            ax.set_ylabel("score", fontsize=7)
        for ax in list(axes.flat)[len(tasks) :]:
            ax.axis("off")
        axes.flat[0].legend(fontsize=6)
        fig.suptitle(f"{suite}: per-task normalised score")
        _save(fig, out, f"per_task_{suite}", written)


def _group(runs) -> dict[tuple, list[Run]]:
    groups: dict[tuple, list[Run]] = defaultdict(list)
    for run in runs:
        groups[(run.algo, run.setting())].append(run)
    return groups


def _label(members: list[Run]) -> str:
    c = members[0].config
    extra = [f"{k}={c[k]}" for k in ("model_size", "utd", "preset") if k in c]
    extra += ["obs=rgb"] if c.get("obs") == "rgb" else []
    return f"{members[0].label} " + " ".join(extra)


def plot_representation_metrics(runs: list[Run], out: Path, written: list[Path]) -> None:
    """One figure per metric family, one panel per measured feature or network, one line per run."""
    for prefix, title in METRIC_PREFIXES.items():
        keys = sorted(
            {k for r in runs for k in r.repr if k.startswith(prefix) and np.isfinite(r.repr[k]).any()}
        )
        if not keys:
            continue
        cols = min(3, len(keys))
        rows = -(-len(keys) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 3.4 * rows), squeeze=False)
        for ax, key in zip(axes.flat, keys, strict=False):  # spare panels are switched off below
            for run in runs:
                values = run.repr.get(key)
                if values is None or not np.isfinite(values).any():
                    continue
                finite = np.isfinite(values)
                ax.plot(run.repr["step"][finite], values[finite], STYLES.get(run.algo, "-"),
                        label=f"{_label([run])} (seed {run.config.get('seed')})")  # fmt: skip
            ax.set_title(key[len(prefix) :], fontsize=9)
            ax.set_xlabel("environment steps")
            ax.set_ylabel(title)
            ax.legend(fontsize=5)
        for ax in axes.flat[len(keys) :]:
            ax.axis("off")
        fig.suptitle(f"{title} over training")
        fig.tight_layout()
        _save(fig, out, f"representation_{prefix.rstrip('_')}", written)


def _final(run: Run, value: int) -> float:
    c = curve(run, None, value)
    return list(c.values())[-1][0]


# the scaling figures: key -> (file name, axis label, title)
SCALING = {
    "model_size": ("score_vs_model_size", "model size", "model size"),
    "utd": ("score_vs_utd", "updates per environment step (UTD)", "UTD"),
    "total_timesteps": (
        "score_vs_data",
        "training budget (environment steps, --total-timesteps)",
        "training data",
    ),
}


def scaling_points(runs: list[Run], key: str) -> dict[tuple, tuple[list, np.ndarray, np.ndarray, np.ndarray]]:
    """(algo, setting) -> (values of `key`, mean final score, 95% bootstrap low, high) over the seeds of runs whose
    settings differ only in `key` (groups with a single value of `key` are left out)."""
    groups: dict[tuple, list[Run]] = defaultdict(list)
    for run in runs:
        if key in run.config and run.algo != "ppo_mbrep":
            groups[(run.algo, run.setting(key))].append(run)
    points = {}
    for group, members in groups.items():
        values = sorted({r.config[key] for r in members}, key=_order(key))
        if len(values) > 1:
            bands = [
                bootstrap_band(np.array([[_final(r, 5)] for r in members if r.config[key] == v]))
                for v in values
            ]
            points[group] = (values, *(np.array([band[i][0] for band in bands]) for i in range(3)))
    return points


def plot_scaling(runs: list[Run], key: str, out: Path, written: list[Path]) -> None:
    """Final score against `key` (`scaling_points`): mean over seeds, 95% bootstrap interval (none for one seed)."""
    points = scaling_points(runs, key)
    if not points:
        return
    name, axis_label, title = SCALING[key]
    fig, ax = plt.subplots(figsize=(6, 4))
    for (algo, _), (values, mean, low, high) in points.items():
        x = np.arange(len(values)) if key == "model_size" else np.array(values, dtype=float)
        ax.errorbar(x, mean, yerr=[mean - low, high - mean], fmt="o" + STYLES.get(algo, "-"), capsize=3,
                    label=LABELS.get(algo, algo))  # fmt: skip
        if key == "model_size":
            ax.set_xticks(x, values)
    if key == "total_timesteps":
        ax.set_xscale("log")
    ax.set_xlabel(axis_label)
    ax.set_ylabel("final normalised score (mean over tasks)")
    ax.set_title(f"Final score against {title} (mean, 95% bootstrap CI over seeds)")
    ax.legend(fontsize=7)
    _save(fig, out, name, written)


def _order(key: str):
    return (
        (lambda v: MODEL_SIZES.index(v) if v in MODEL_SIZES else len(MODEL_SIZES))
        if key == "model_size"
        else float
    )


def plot_ppo_sizes(runs: list[Run], out: Path, written: list[Path]) -> None:
    ppo = [r for r in runs if r.algo == "ppo_mbrep" and "model_size" in r.config]
    if not ppo:
        return
    env_ids = sorted({str(r.config.get("env_id")) for r in ppo})
    fig, axes = plt.subplots(1, len(env_ids), figsize=(5 * len(env_ids), 4), squeeze=False)
    for ax, env_id in zip(axes.flat, env_ids, strict=True):
        for mb_rep, style in ((False, "o--"), (True, "o-")):
            members = [
                r
                for r in ppo
                if str(r.config.get("env_id")) == env_id and bool(r.config.get("mb_rep")) == mb_rep
            ]
            sizes = sorted({r.config["model_size"] for r in members}, key=_order("model_size"))
            if not sizes:
                continue
            finals = [[_final(r, 4) for r in members if r.config["model_size"] == s] for s in sizes]
            ax.errorbar(range(len(sizes)), [np.mean(f) for f in finals], yerr=[np.std(f) for f in finals], fmt=style,
                        capsize=3, label="PPO + model-based representation" if mb_rep else "PPO")  # fmt: skip
            ax.set_xticks(range(len(sizes)), sizes)
        ax.set_xlabel("model size")
        ax.set_ylabel("final evaluation return")
        ax.set_title(env_id)
        ax.legend(fontsize=7)
    _save(fig, out, "ppo_return_vs_model_size", written)


def pca_2d(features: np.ndarray) -> np.ndarray:
    centred = features - features.mean(0, keepdims=True)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return centred @ vt[:2].T


def plot_pca(runs: list[Run], out: Path, written: list[Path]) -> None:
    for run in runs:
        path = run.path / "features.npz"
        if not path.exists():
            continue
        data = np.load(path)
        names = [str(n) for n in data["task_names"]] if "task_names" in data else None
        keys = [k for k in data.files if k not in ("task_ids", "task_names") and data[k].ndim == 2]
        fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 4.5), squeeze=False)
        for ax, key in zip(axes.flat, keys, strict=True):
            xy = pca_2d(data[key].astype(np.float64))
            for t in np.unique(data["task_ids"]):
                sel = data["task_ids"] == t
                ax.scatter(xy[sel, 0], xy[sel, 1], s=4, label=names[t] if names else f"task {t}")
            ax.set_xlabel("PC 1")
            ax.set_ylabel("PC 2")
            ax.set_title(f"{run.label}: {key}")
        axes.flat[0].legend(fontsize=6, markerscale=3)
        _save(fig, out, f"pca_{run.path.name}", written)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Draw the paper's figures from run folders.")
    parser.add_argument(
        "roots", nargs="+", type=Path, help="folders to search for run folders (config.json + eval.csv)"
    )
    parser.add_argument("--out", type=Path, default=Path("figures"), help="where the PNG and PDF files go")
    args = parser.parse_args(argv)
    missing = [str(r) for r in args.roots if not r.is_dir()]
    if missing:
        print(f"error: not a folder: {', '.join(missing)}", file=sys.stderr)
        return 2
    runs = find_runs(args.roots)
    if not runs:
        print(
            f"error: no run with a finished evaluation under {', '.join(map(str, args.roots))}",
            file=sys.stderr,
        )
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    plot_learning_curves(runs, args.out, written)
    plot_representation_metrics(runs, args.out, written)
    plot_scaling(runs, "model_size", args.out, written)
    plot_scaling(runs, "utd", args.out, written)
    plot_scaling(runs, "total_timesteps", args.out, written)
    plot_ppo_sizes(runs, args.out, written)
    plot_pca(runs, args.out, written)
    print(f"{len(runs)} runs, {len(written)} files written to {args.out}:")
    for path in written:
        print(f"  {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
