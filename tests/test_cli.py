"""Every script answers a bad choice, an unknown task or flag, or an unparsable value with one line on stderr
and exit status 2."""

import os
import subprocess
import sys

import pytest

from conftest import ROOT

SCRIPTS = ["mrq_multitask.py", "td3_multitask.py", "newt_multitask.py", "ppo_mbrep.py"]


def _run(*argv, **env_vars):
    env = os.environ | {"OMP_NUM_THREADS": "1"} | env_vars
    return subprocess.run(
        [sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, env=env, timeout=300
    )


@pytest.mark.parametrize("script", SCRIPTS)
def test_bad_model_size_is_one_line(script):
    out = _run(script, "--model-size", "huge")
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "huge" in out.stderr and "small" in out.stderr


@pytest.mark.parametrize("script", SCRIPTS[:3])
def test_unknown_task_is_one_line(script):
    out = _run(script, "--tasks", "walker-wlak", "--total-timesteps", "10")
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "walker-walk" in out.stderr


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize(
    "argv, needle",
    [(["--bogus-flag", "3"], "--bogus-flag"), (["--seed", "abc"], "abc")],
    ids=["unknown-flag", "bad-value"],
)
def test_parse_errors_are_one_line(script, argv, needle):
    out = _run(script, *argv)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and needle in out.stderr and "Traceback" not in out.stderr
    assert "╭" not in out.stderr  # tyro's box squeezed to its message


@pytest.mark.parametrize("script", SCRIPTS)
def test_errors_stay_one_line_in_a_narrow_ascii_terminal(script):
    """No tyro box reaches the screen, whatever its width and box style: the flags are checked before tyro."""
    narrow = dict(PYTHON_TYRO_UTF8_BOXES="False", COLUMNS="40")
    out = _run(script, "--total-timestep", "5", **narrow)
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert "did you mean --total-timesteps?" in out.stderr
    for argv, needle in [
        (["--model-size", "huge"], "small"),
        (["--seed", "1.5"], "1.5"),
        (["--no-such"], "--no-such"),
    ]:
        out = _run(script, *argv, **narrow)
        assert out.returncode == 2 and out.stderr.count("\n") == 1 and needle in out.stderr, (
            argv,
            out.stderr,
        )


def test_help_still_prints():
    out = _run("td3_multitask.py", "--help")
    assert out.returncode == 0 and "--total-timesteps" in out.stdout
