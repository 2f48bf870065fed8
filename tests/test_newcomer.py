"""What a newcomer meets first: a run that writes only into its folder and prints only our lines, a resume that
says where it starts, and the README's short command (its flags still valid, its budget still short)."""
import ctypes
import importlib
import math
import re
import shlex
import subprocess
import sys
import warnings
from dataclasses import fields

import pytest

import aeq_td3
from aeq_utils.flags import parse_flags
from aeq_utils.mujoco_warnings import mujoco_warnings_held
from aeq_utils.run_folder import MUJOCO_WARNINGS
from conftest import ROOT, _find_run_dir, main_in_process, subprocess_env, tiny_args_for

# HalfCheetah-v5's XML sets the deprecated `settotalmass`: MuJoCo warns each time an env is made of it
HALF_CHEETAH = ["--env-id", "HalfCheetah-v5", "--total-timesteps", "200", "--learning-starts", "100",
                "--eval-frequency", "200"]


def main_capturing_fds(argv, cwd, monkeypatch, capfd):
    """aeq_td3.main() in cwd with argv; returns (exit code, stdout, stderr) as the file descriptors saw them, so
    what MuJoCo's C code prints counts too, and with the Python warnings that escaped main() (pytest would
    otherwise keep them from stderr) as the interpreter prints them."""
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", ["aeq_td3.py", *argv])
    capfd.readouterr()
    with warnings.catch_warnings(record=True) as escaped:
        warnings.simplefilter("always")
        try:
            aeq_td3.main()
            code = 0
        except SystemExit as e:
            code = e.code
    ctypes.CDLL(None).fflush(None)  # C's stdout buffer, which the process would flush at its exit
    out, err = capfd.readouterr()
    err += "".join(warnings.formatwarning(w.message, w.category, w.filename, w.lineno) for w in escaped)
    return code, out, err + (code if isinstance(code, str) else "")


def test_a_half_cheetah_run_writes_only_its_run_folder_and_prints_no_library_warning(tmp_path, monkeypatch, capfd):
    code, out, err = main_capturing_fds(tiny_args_for("aeq_td3", *HALF_CHEETAH), tmp_path, monkeypatch, capfd)
    assert code == 0, err
    assert [p.name for p in tmp_path.iterdir()] == ["runs"]  # no MUJOCO_LOG.TXT in the working folder
    assert "warning" not in (out + err).lower(), out + err
    assert out.splitlines()[0] == f"run folder: runs/{_find_run_dir(tmp_path).name}", out  # where it is, once
    assert out.count("run folder: ") == 1 and out.splitlines()[-1].startswith("final score"), out
    # the warning is kept, once, in the run's own folder
    warnings = (_find_run_dir(tmp_path) / MUJOCO_WARNINGS).read_text().splitlines()
    assert len(warnings) == 1 and "settotalmass" in warnings[0], warnings


@pytest.mark.parametrize("bad, message", [
    (["--eval-frequency", "0"], "error: --eval-frequency must be positive"),  # refused before an env is made
    (["--run-name", "taken"], "error: runs/taken already exists"),  # refused after the flag checks made one
    # gymnasium warns that v0 is out of date, then refuses to make it
    (["--env-id", "Pendulum-v0"], "error: --env-id Pendulum-v0: Environment version v0 for `Pendulum` is deprecated"),
])
def test_a_bad_input_prints_only_our_one_line(bad, message, tmp_path, monkeypatch, capfd):
    (tmp_path / "runs" / "taken").mkdir(parents=True)
    code, out, err = main_capturing_fds([*HALF_CHEETAH, *bad], tmp_path, monkeypatch, capfd)
    assert code not in (0, None)
    assert out == "" and len(err.splitlines()) == 1 and err.startswith(message), out + err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"]
    assert [p.name for p in (tmp_path / "runs").iterdir()] == ["taken"]


def test_a_resume_says_its_step_and_when_it_adds_no_evaluation(tmp_path, monkeypatch, capsys):
    args = tiny_args_for("aeq_td3", "--run-name", "r", "--checkpoint-frequency", "100")  # evaluations every 100
    assert main_in_process(aeq_td3, args, tmp_path, monkeypatch, capsys).returncode == 0
    # 200 -> 250 reaches no evaluation: the final score cannot move, and the resume says so
    short = main_in_process(aeq_td3, [*args, "--resume", "runs/r", "--total-timesteps", "250"], tmp_path, monkeypatch,
                            capsys)
    assert short.returncode == 0, short.stderr
    assert short.stdout.splitlines()[0] == "run folder: runs/r"  # where it is, first
    assert ("resumed from step 200 (of 250): the 50 steps left add no evaluation (one every 100 steps)"
            in short.stdout.splitlines()[1]), short.stdout
    # 250 -> 300 reaches the evaluation at 300
    longer = main_in_process(aeq_td3, [*args, "--resume", "runs/r", "--total-timesteps", "300"], tmp_path, monkeypatch,
                             capsys)
    assert longer.returncode == 0, longer.stderr
    assert longer.stdout.splitlines()[1] == "resumed from step 250 (of 300)", longer.stdout


def readme_commands():
    """Every `python aeq_td3.py ...` / `python aeq_sac.py ...` the README shows, as (script, argv)."""
    text = (ROOT / "README.md").read_text()
    found = []
    for line in re.findall(r"python (aeq_(?:td3|sac)\.py[^`\n]*)", text):
        script, *argv = shlex.split(line.split("&&")[0].split("#")[0])
        found.append((script[: -len(".py")], argv))
    return found


# what the README names as making each script's run short
SHORT_FLAGS = {"aeq_td3": ("total_timesteps", "learning_starts", "eval_frequency"),
               "aeq_sac": ("total_timesteps", "learning_starts", "eval_frequency", "utd_ratio")}


def test_the_readmes_short_command_is_short_and_its_flags_are_valid():
    commands = readme_commands()
    assert {script for script, _ in commands} == {"aeq_td3", "aeq_sac"}
    for script, argv in commands:
        algo = importlib.import_module(script)
        args = parse_flags(algo.Args, argv)  # exits 2 on a flag the script no longer has
        with mujoco_warnings_held():  # check_args makes the env: its warnings, not into the console
            algo.check_args(args)  # raises UsageError on values it refuses
    # the short tries, one per script: the flags the README names as what makes that script's run short, each
    # below the script's default, within a few minutes' budget, with enough evaluations after learning starts to
    # show a curve
    short = {script: argv for script, argv in commands if "--total-timesteps" in argv}
    assert set(short) == {"aeq_td3", "aeq_sac"}, "the README shows no short command for a script"
    readme = (ROOT / "README.md").read_text()
    for script, argv in short.items():
        algo = importlib.import_module(script)
        args, defaults = parse_flags(algo.Args, argv), {f.name: f.default for f in fields(algo.Args)}
        assert all(getattr(args, name) < defaults[name] for name in SHORT_FLAGS[script]), argv
        assert args.total_timesteps <= 30_000
        assert (args.total_timesteps - args.learning_starts) // args.eval_frequency >= 10
        assert all(f"`--{name.replace('_', '-')}`" in readme for name in SHORT_FLAGS[script])


def docs_loading_snippet(run_dir, cwd):
    """docs/aeq_td3.md's loading snippet as written, its two paths set, run in a new Python in `cwd`."""
    page = (ROOT / "docs" / "aeq_td3.md").read_text()
    snippet = re.search(r"## Loading a saved model.*?```python\n(.*?)```", page, re.S).group(1)
    snippet, n = re.subn(r'^REPO = ".*?"', f"REPO = {str(ROOT)!r}", snippet, flags=re.M)
    snippet, m = re.subn(r'^RUN_DIR = ".*?"', f"RUN_DIR = {str(run_dir)!r}", snippet, flags=re.M)
    assert n == m == 1, "the snippet's two paths to set are gone"
    cwd.mkdir()
    env = {k: v for k, v in subprocess_env().items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, "-c", snippet + "\nprint(qf.sizes, actor.sizes)"], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)


def test_the_docs_loading_snippet_loads_a_sweeps_model_from_another_folder(tmp_path, monkeypatch, capsys):
    # a sweep names the file after its row (--exp-name AEQ-TD3), not after the script
    args = tiny_args_for("aeq_td3", "--exp-name", "AEQ-TD3", "--run-name", "swept", "--save-model")
    assert main_in_process(aeq_td3, args, tmp_path, monkeypatch, capsys).returncode == 0
    assert (tmp_path / "runs" / "swept" / "AEQ-TD3.cleanrl_model").is_file()
    proc = docs_loading_snippet(tmp_path / "runs" / "swept", tmp_path / "elsewhere")
    assert proc.returncode == 0, proc.stderr
    mean, std = map(float, proc.stdout.splitlines()[0].split())
    assert math.isfinite(mean) and std >= 0


def test_a_model_of_a_changed_width_reloads_from_its_own_file(tmp_path, monkeypatch, capsys):
    """A student's 128-wide critic (and 64-wide actor), saved with --save-model, loads with the docs' snippet into
    the stock file, whose defaults are 256: the sizes go with the model."""
    monkeypatch.setattr(aeq_td3.CriticEnsemble.__init__, "__defaults__", ((128, 128),))
    monkeypatch.setattr(aeq_td3.Actor.__init__, "__defaults__", (64,))
    args = tiny_args_for("aeq_td3", "--run-name", "narrow", "--save-model")
    assert main_in_process(aeq_td3, args, tmp_path, monkeypatch, capsys).returncode == 0
    proc = docs_loading_snippet(tmp_path / "runs" / "narrow", tmp_path / "elsewhere")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[1] == "{'num_q': 3, 'hidden_sizes': [128, 128]} {'hidden_size': 64}"
