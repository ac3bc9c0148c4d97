"""Every script answers a bad choice, an unknown task or flag, or an unparsable value with one line on stderr
and exit status 2, whatever the terminal's width and box style (the flags are checked before tyro parses them)."""

import importlib
import os
import subprocess
import sys

import pytest

from conftest import ROOT

SCRIPTS = ["mrq_multitask.py", "td3_multitask.py", "newt_multitask.py", "ppo_mbrep.py"]
NARROW = {"PYTHON_TYRO_UTF8_BOXES": "False", "COLUMNS": "40"}


def _run(*argv, **env_vars):
    env = os.environ | {"OMP_NUM_THREADS": "1"} | env_vars
    return subprocess.run(
        [sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, env=env, timeout=300
    )


def _main_error(script: str, argv: list[str], capsys, monkeypatch) -> str:
    """The script's main(argv) in this process: it must exit 2 and print exactly one line on stderr."""
    for key, value in NARROW.items():
        monkeypatch.setenv(key, value)
    module = importlib.import_module(script.removesuffix(".py"))
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        module.main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert "╭" not in err and "+--" not in err  # no tyro box, in either style
    return err


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize(
    "argv, needles",
    [
        (["--model-size", "huge"], ["huge", "small"]),
        (["--bogus-flag", "3"], ["--bogus-flag"]),
        (["--total-timestep", "5"], ["did you mean --total-timesteps?"]),
        (["--no-such-switch"], ["--no-such-switch"]),
        (["--seed", "abc"], ["--seed", "abc"]),
        (["--seed", "1.5"], ["--seed", "1.5"]),
    ],
    ids=[
        "bad-choice",
        "unknown-flag",
        "misspelled-flag",
        "unknown-switch",
        "bad-integer",
        "float-for-integer",
    ],
)
def test_parse_errors_are_one_line(script, argv, needles, capsys, monkeypatch):
    err = _main_error(script, argv, capsys, monkeypatch)
    assert all(needle in err for needle in needles), err


@pytest.mark.parametrize("script", SCRIPTS[:3])
def test_unknown_task_is_one_line(script, capsys, monkeypatch):
    err = _main_error(script, ["--tasks", "walker-wlak", "--total-timesteps", "10"], capsys, monkeypatch)
    assert "walker-walk" in err


@pytest.mark.parametrize("script", SCRIPTS[:3])
def test_vision_bf16_is_refused_off_cuda_alike(script, capsys, monkeypatch):
    argv = ["--tasks", "cartpole-balance", "--obs", "rgb", "--vision-bf16", "--device", "cpu"]
    assert "for CUDA only" in _main_error(script, argv, capsys, monkeypatch)


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_real_process_in_a_narrow_ascii_terminal(script):
    out = _run(script, "--total-timestep", "5", **NARROW)
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert out.stderr.startswith("error: ") and "did you mean --total-timesteps?" in out.stderr


TINY_RUN = {
    "mrq_multitask.py": "--tasks cartpole-balance --batch-size 32 --learning-starts 300 --utd 0.05",
    "newt_multitask.py": "--tasks cartpole-balance --batch-size 32 --learning-starts 300 --utd 0.05 --no-mpc",
    "td3_multitask.py": "--tasks cartpole-balance --batch-size 32 --learning-starts 300 --utd 0.05",
    "ppo_mbrep.py": "--env-id InvertedPendulum-v4 --num-envs 1 --num-steps 200 --num-minibatches 2",
}


@pytest.mark.parametrize("script", SCRIPTS)
def test_progress_bar_is_quiet_in_a_log_file(script, tmp_path):
    """stderr is a pipe here, as in a cluster's log file: the bar draws a handful of frames (start, the logged
    postfixes, the end), not tqdm's ten a second over the run."""
    flags = TINY_RUN[script].split() + [
        "--total-timesteps",
        "1200",
        "--eval-every",
        "0",
        "--eval-episodes",
        "1",
    ]
    out = _run(script, *flags, "--model-size", "small", "--device", "cpu", "--run-dir", str(tmp_path))
    assert out.returncode == 0, out.stderr[-2000:]
    frames = out.stderr.count("%|")  # each frame draws its bar once (text mode turns \r into \n)
    assert 1 <= frames <= 8, (frames, out.stderr[-500:])


def test_help_still_prints():
    out = _run("td3_multitask.py", "--help")
    assert out.returncode == 0 and "--total-timesteps" in out.stdout


@pytest.mark.parametrize("script", SCRIPTS[:3])
def test_suite_choices_are_the_registry(script, capsys, monkeypatch):
    """--suite takes exactly the registry's suites and mixtures, so its --help and its error never go stale."""
    import envs

    err = _main_error(script, ["--suite", "nosuch"], capsys, monkeypatch)
    assert err.split("valid: ")[1].strip().split(", ") == [*envs.SUITES, *envs.MIXTURES]


@pytest.mark.parametrize("script", SCRIPTS)
def test_cleanrl_flag_names(script):
    """CleanRL's names work in every script beside its own (tyro aliases; check_flags takes them too)."""
    module = importlib.import_module(script.removesuffix(".py"))
    lr = "learning_rate" if script == "ppo_mbrep.py" else "lr"
    args = module.parse_args(["--learning-rate", "1e-3", "--wandb-project", "p", "--wandb-entity", "e",
                              "--no-torch-deterministic"])  # fmt: skip
    assert (getattr(args, lr), args.wandb_project_name, args.wandb_entity, args.torch_deterministic) == (
        1e-3,
        "p",
        "e",
        False,
    )
    assert getattr(module.parse_args(["--lr=2e-3", "--wandb-project-name", "q"]), lr) == 2e-3
    discount = {"mrq_multitask.py": "discount", "ppo_mbrep.py": "gamma"}.get(
        script
    )  # Newt, TD3: per task only
    if discount is not None:
        assert getattr(module.parse_args(["--gamma", "0.9"]), discount) == 0.9
        assert getattr(module.parse_args(["--discount", "0.8"]), discount) == 0.8
