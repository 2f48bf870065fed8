"""The command line, end to end (cwd = a temporary directory).

Every check runs over each script in SCRIPTS. Real subprocesses (the script's absolute path) where the check needs
a fresh interpreter or a real process: the runs compared byte for byte, a signal, a video, one bad input each;
the other bad inputs run main() in process (a subprocess costs a Python + torch start for a check that ends
before training). Training runs are few and tiny (200 Hopper steps) and run in parallel where they are independent.
"""
import csv
import datetime
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

from aeq_utils.device import cpu_model
from conftest import DEADLINE_S, EPS32, F64_TOL, main_in_process, run_main

AEQ_SCALARS = ["aeq/penalty", "aeq/familiarity", "aeq/max_count", "aeq/uncertainty", "aeq/ensemble_mean_q"]


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def scalars(run_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def assert_clean_failure(proc, needle):
    """The README's promise for bad input: a line on stderr per problem, "error: ..." naming it (the first one
    `needle`; a value can break several checks at once), a non-zero exit."""
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0, out
    lines = proc.stderr.strip().splitlines()
    assert lines and all(line.startswith("error: ") for line in lines) and needle in lines[0], proc.stderr
    assert "Traceback" not in out, out


def arg_value(args, flag):
    """The flag's value as the script reads it: the last one given."""
    return int(args[len(args) - 1 - args[::-1].index(flag) + 1])


# ------------------------------------------------------------------------------- smoke and reproducibility

# 13 evaluations in 200 steps, 7 of them after learning starts at step 100: more than the 10 of the final score
EVAL_EVERY = 15


@pytest.fixture(scope="module")
def run_args(script_args):
    return script_args + ["--eval-frequency", str(EVAL_EVERY)]


@pytest.fixture(scope="module")
def runs(algo, run_args, find_run_dir, tmp_path_factory):
    """Three tiny runs in this process, one after another: seed 1 twice (with --save-model) and seed 2 (real
    processes run below: the bad inputs, Ctrl-C, the video)."""
    specs = {"a": ["--seed", "1", "--save-model"], "b": ["--seed", "1", "--save-model"], "c": ["--seed", "2"]}
    cwds = {k: tmp_path_factory.mktemp(f"run_{k}") for k in specs}
    procs = {k: run_main(algo, run_args + extra, cwds[k]) for k, extra in specs.items()}
    for k, proc in procs.items():
        assert proc.returncode == 0, f"run {k} failed:\n{proc.stdout}\n{proc.stderr}"
        assert "Traceback" not in proc.stderr
    return {k: (procs[k], find_run_dir(cwds[k])) for k in specs}


def test_smoke_run_writes_evaluations_csv(runs, run_args):
    _, run_dir = runs["a"]
    header, rows = read_csv(run_dir / "evaluations.csv")
    assert header[:3] == ["global_step", "return_mean", "return_std"]
    total, freq = arg_value(run_args, "--total-timesteps"), arg_value(run_args, "--eval-frequency")
    assert [int(r[0]) for r in rows] == list(range(freq, total + 1, freq))  # one row per evaluation
    for r in rows:
        assert len(r) == len(header)
        assert math.isfinite(float(r[1])) and float(r[2]) >= 0


def test_final_score_is_the_mean_of_the_last_10_evaluations(runs):
    import json

    proc, run_dir = runs["a"]
    steps, returns = zip(*[(int(r[0]), float(r[1])) for r in read_csv(run_dir / "evaluations.csv")[1]])
    expected = np.mean(returns[-10:])  # the paper's score: the mean of the last 10 evaluations
    # the run tells the last 10 from the first 10 and from all of them
    assert len(returns) > 10
    assert abs(np.mean(returns[:10]) - expected) > 0.01 and abs(np.mean(returns) - expected) > 0.01, returns
    final = json.loads((run_dir / "final.json").read_text())
    assert final["final_score"] == pytest.approx(expected, rel=F64_TOL)
    lines = [line for line in proc.stdout.splitlines() if "final score" in line]
    # and says which evaluations it averages
    assert lines == [f"final score (mean of the last 10 evaluations, steps {steps[-10]} to {steps[-1]}): "
                     f"{expected:.2f}"], proc.stdout
    [(step, logged)] = scalars(run_dir)["eval/final_score"]
    assert step == final["global_step"] and logged == pytest.approx(expected, rel=EPS32)  # TensorBoard keeps float32


def test_smoke_run_logs_aeq_scalars(runs):
    _, run_dir = runs["a"]
    assert list(run_dir.glob("events.out.tfevents.*"))
    logged = scalars(run_dir)
    for tag in AEQ_SCALARS:
        assert logged.get(tag), f"{tag} missing from TensorBoard logs: {sorted(logged)}"
        assert all(math.isfinite(v) for _, v in logged[tag]), tag
    assert all(0 <= v < 1 for _, v in logged["aeq/familiarity"])
    assert all(v >= 1 and v == int(v) for _, v in logged["aeq/max_count"])
    assert all(v >= 0 for _, v in logged["aeq/uncertainty"])
    assert all(v >= 0 for _, v in logged["aeq/penalty"])  # aeq's default betas are >= 0
    # the evaluations are in TensorBoard too, at the CSV's steps
    _, rows = read_csv(run_dir / "evaluations.csv")
    assert [s for s, _ in logged["eval/return_mean"]] == [int(r[0]) for r in rows]
    np.testing.assert_allclose([v for _, v in logged["eval/return_mean"]], [float(r[1]) for r in rows], rtol=EPS32)


def test_run_folder_records_script_and_args(runs, script_name, run_args):
    import json

    _, run_dir = runs["a"]
    saved = json.loads((run_dir / "args.json").read_text())
    assert saved["script"] == script_name
    assert saved["args"]["seed"] == 1 and saved["args"]["env_id"] == "Hopper-v5"
    assert saved["args"]["total_timesteps"] == arg_value(run_args, "--total-timesteps")
    assert saved["args"]["eval_frequency"] == EVAL_EVERY
    # what a same-seed rerun needs: the numeric libraries' versions and this checkout's commit
    commit = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=Path(__file__).parent,
                            capture_output=True, text=True)
    [versions] = saved["versions"]
    assert versions["from_step"] == 0
    assert {k: versions[k] for k in ("torch", "gymnasium", "mujoco", "numpy")} == {
        "torch": torch.__version__, "gymnasium": gym.__version__, "mujoco": mujoco.__version__,
        "numpy": np.__version__}
    if commit.returncode == 0:
        assert versions["commit"].removesuffix("-dirty") == commit.stdout.strip()
    # and the machine: the device it computed on (--no-cuda: the CPU, whatever the flag's default), the CPU and
    # torch's kernel set, the thread count; the same seed gives other numbers on another
    assert versions["device"] == "cpu" and saved["args"]["cuda"] is False
    assert versions["cpu"] == cpu_model() and versions["cpu"]
    assert versions["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert versions["torch_threads"] == torch.get_num_threads() == 1  # conftest's, for the runs in process
    started = datetime.datetime.fromisoformat(saved["started"])
    assert started.tzinfo == datetime.timezone.utc and started <= datetime.datetime.now(datetime.timezone.utc)


# each script's own scalars: SAC's entropy coefficient, its loss and the policy's entropy
SCRIPT_SCALARS = {"aeq_td3": ["losses/actor_loss", "losses/qf_loss", "charts/SPS"],
                  "aeq_sac": ["losses/actor_loss", "losses/qf_loss", "charts/SPS", "losses/alpha",
                              "losses/alpha_loss", "charts/policy_entropy"]}


def test_smoke_run_logs_the_scripts_own_scalars(runs, script_name):
    logged = scalars(runs["a"][1])
    for tag in SCRIPT_SCALARS[script_name]:
        assert logged.get(tag) and all(math.isfinite(v) for _, v in logged[tag]), tag
    if script_name == "aeq_sac":
        assert all(v > 0 for _, v in logged["losses/alpha"])


def test_same_seed_reproduces_and_other_seed_differs(runs, run_args):
    a, b, c = ((runs[k][1] / "evaluations.csv").read_bytes() for k in "abc")
    assert a == b
    # the evaluations after learning started (step 100) are compared too, not only the untrained policy's
    learning_starts = arg_value(run_args, "--learning-starts")
    later = [r for r in read_csv(runs["a"][1] / "evaluations.csv")[1] if int(r[0]) > learning_starts]
    assert len(later) >= 5
    later_c = [r for r in read_csv(runs["c"][1] / "evaluations.csv")[1] if int(r[0]) > learning_starts]
    assert a != c and [r[1] for r in later] != [r[1] for r in later_c]
    # and so are the weights learned
    # no map_location: the model is saved with CPU tensors, so it loads on a machine without a GPU whatever
    # trained it (tests/test_cuda.py saves one on CUDA)
    model_a, model_b = (torch.load(next(runs[k][1].glob("*.cleanrl_model")), weights_only=True)
                        for k in "ab")
    assert model_a.keys() == model_b.keys()
    assert model_a["sizes"] == model_b["sizes"] == {"actor": {"hidden_size": 256},
                                                    "qf": {"num_q": 3, "hidden_sizes": [256, 256]}}
    for name in model_a.keys() - {"args", "sizes"}:
        a_state, b_state = model_a[name], model_b[name]
        if isinstance(a_state, torch.Tensor):  # SAC's log_alpha
            a_state, b_state = {"": a_state}, {"": b_state}
        assert a_state.keys() == b_state.keys()
        for key in a_state:
            assert torch.equal(a_state[key], b_state[key]), f"{name}.{key}"


def test_saved_model_loads_into_actor_and_critics(runs, algo):
    # the README's reload snippet: Actor, CriticEnsemble and evaluate of the same script
    _, run_dir = runs["a"]
    models = list(run_dir.glob("*.cleanrl_model"))
    assert len(models) == 1, models
    ckpt = torch.load(models[0], map_location="cpu", weights_only=True)
    args = ckpt["args"]
    assert args["seed"] == 1 and args["num_q"] == 3 and args["env_id"] == "Hopper-v5"
    env = algo.make_env(args["env_id"], 0)()
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    actor = algo.Actor(obs_dim, act_dim, env.action_space.low, env.action_space.high, **ckpt["sizes"]["actor"])
    actor.load_state_dict(ckpt["actor"])
    qf = algo.CriticEnsemble(obs_dim=obs_dim, act_dim=act_dim, **ckpt["sizes"]["qf"])
    qf.load_state_dict(ckpt["qf"])
    env.reset(seed=0)
    returns, lengths = algo.evaluate(actor, env, 1, "cpu")
    assert returns.shape == (1,) and np.isfinite(returns).all() and lengths[0] >= 1
    obs = torch.zeros(4, obs_dim)
    assert qf(obs, actor(obs)).shape == (4, 3)
    env.close()


def test_capture_video_writes_videos(script_name, script_args, run_script, find_run_dir, tmp_path):
    # MuJoCo renders headless: the script defaults MUJOCO_GL to egl when asked for videos. 10 steps are part of
    # the first episode, which is filmed and saved when the run closes its env; learning is not what this checks,
    # and each frame costs a tenth of a second of software rendering
    short = ["--total-timesteps", "10", "--learning-starts", "5", "--eval-frequency", "10"]
    proc = run_script(script_name, script_args + ["--capture-video", *short], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert list((find_run_dir(tmp_path) / "videos").glob("*.mp4")), proc.stderr  # inside the run's own folder
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"]


# ------------------------------------------------------------------------------- bad input

BAD_INPUTS = [
    ("discrete-actions", ["--env-id", "CartPole-v1"], "--env-id"),
    ("unknown-env", ["--env-id", "NoSuchEnv-v0"], "--env-id"),
    # gymnasium's "module:EnvName" ids import the module first: a missing one is an unknown env id too
    ("unknown-env-module", ["--env-id", "no_such_module:NoSuchEnv-v0"], "--env-id"),
    ("zero-total-timesteps", ["--total-timesteps", "0"], "--total-timesteps"),
    ("negative-buffer-size", ["--buffer-size", "-1"], "--buffer-size"),
    ("zero-batch-size", ["--batch-size", "0"], "--batch-size"),
    ("zero-num-q", ["--num-q", "0"], "--num-q"),
    ("batch-larger-than-buffer", ["--batch-size", "2000", "--buffer-size", "1000"], "--batch-size"),
    ("learning-starts-at-the-end", ["--learning-starts", "200"], "--learning-starts"),
    ("aeq-with-one-critic", ["--q-target", "aeq", "--num-q", "1"], "--num-q"),
    ("nf-with-one-critic", ["--q-target", "nf", "--num-q", "1"], "--num-q"),
    ("rf-with-one-critic", ["--q-target", "rf", "--num-q", "1"], "--num-q"),
    ("redq-num-min-above-num-q", ["--q-target", "redq", "--num-q", "3", "--num-min", "4"], "--num-min"),
    ("unknown-q-target", ["--q-target", "median"], "--q-target"),
    ("gamma-zero", ["--gamma", "0"], "--gamma"),
    ("gamma-above-one", ["--gamma", "1.5"], "--gamma"),
    ("beta-b-nan", ["--beta-b", "nan"], "--beta-b"),
    ("learning-rate-inf", ["--learning-rate", "inf"], "--learning-rate"),
    ("negative-seed", ["--seed", "-1"], "--seed"),  # gymnasium's seeding would raise after runs/ was made
    ("seed-too-large", ["--seed", str(2**32)], "--seed"),
    ("run-name-with-a-slash", ["--run-name", "a/b"], "--run-name"),
]


@pytest.mark.parametrize("name,extra,flag", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_input_fails_cleanly_before_training(algo, tiny_args, name, extra, flag, tmp_path, monkeypatch, capsys):
    proc = main_in_process(algo, tiny_args + extra, tmp_path, monkeypatch, capsys)
    assert_clean_failure(proc, flag)
    assert not (tmp_path / "runs").exists(), "a run directory was created for a run that never started"


def test_bad_input_in_a_real_process_is_one_line_and_exit_1(script_name, tiny_args, run_script, tmp_path):
    # what the in-process cases stand for: the interpreter prints sys.exit's message, and nothing else comes out
    # of a fresh start (no import-time warning on stderr)
    proc = run_script(script_name, tiny_args + ["--batch-size", "0"], tmp_path, 120)
    assert_clean_failure(proc, "--batch-size")
    assert proc.returncode == 1 and proc.stdout == ""
    assert not (tmp_path / "runs").exists()


def test_a_warning_tyro_prints_on_a_good_parse_reaches_stderr(algo, monkeypatch, capsys):
    # parse_flags captures tyro's stderr to turn a parse error into one line; a good parse must not swallow it
    import tyro
    from aeq_utils import flags

    def warn_and_parse(*a, **k):
        print("tyro warning: something to know", file=sys.stderr)
        return "parsed"

    monkeypatch.setattr(tyro, "cli", warn_and_parse)
    assert flags.parse_flags(algo.Args, []) == "parsed"
    assert "tyro warning: something to know" in capsys.readouterr().err


# ------------------------------------------------------------------------------- divergence and Ctrl-C

def test_diverging_training_stops_cleanly(algo, script_args, find_run_dir, tmp_path, monkeypatch, capsys):
    # Adam with lr 1e30 moves every weight by ~1e30 on the first update: the next losses overflow to inf/NaN
    proc = main_in_process(algo, script_args + ["--learning-rate", "1e30"], tmp_path, monkeypatch, capsys)
    assert_clean_failure(proc, "diverged")
    assert proc.returncode == 65
    run_dir = find_run_dir(tmp_path)
    header, rows = read_csv(run_dir / "evaluations.csv")
    assert header[:3] == ["global_step", "return_mean", "return_std"]
    freq = arg_value(script_args, "--eval-frequency")
    assert rows, "the evaluation before the divergence was lost"
    assert [int(r[0]) for r in rows] == [freq * (k + 1) for k in range(len(rows))]
    assert all(len(r) == len(header) for r in rows)
    assert math.isfinite(float(rows[0][1]))  # evaluated before learning started


def test_ctrl_c_stops_cleanly_and_keeps_logs(script_name, script_args, popen_script, find_run_dir, tmp_path):
    args = list(script_args)
    args[args.index("--total-timesteps") + 1] = "100000"
    freq = arg_value(args, "--eval-frequency")
    learning_starts = arg_value(args, "--learning-starts")
    proc = popen_script(script_name, args, tmp_path)
    try:
        # wait for an evaluation after the first logged update (at learning_starts), then interrupt
        deadline, rows = time.monotonic() + DEADLINE_S, []
        while time.monotonic() < deadline and proc.poll() is None:
            csvs = list(tmp_path.glob("runs/*/evaluations.csv"))
            if csvs:
                _, rows = read_csv(csvs[0])
                if rows and int(rows[-1][0]) > learning_starts:
                    break
            time.sleep(0.1)
        assert proc.poll() is None, "the run ended before it could be interrupted"
        assert rows, f"no evaluation row within {DEADLINE_S} s"
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=DEADLINE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130  # 128 + SIGINT
    assert "interrupted" in stderr, stderr
    assert "Traceback" not in stdout + stderr, stderr
    run_dir = find_run_dir(tmp_path)
    header, rows = read_csv(run_dir / "evaluations.csv")
    assert header[:3] == ["global_step", "return_mean", "return_std"]
    assert len(rows) >= 2
    assert [int(r[0]) for r in rows] == [freq * (k + 1) for k in range(len(rows))]
    assert all(len(r) == len(header) and math.isfinite(float(r[1])) for r in rows)
    # the events file was flushed on the way out: it reads back, holds the updates' scalars, and the
    # evaluations in the CSV (the signal may land between an evaluation's CSV row and its scalar: one may lack)
    logged = scalars(run_dir)
    for tag in AEQ_SCALARS:
        assert logged.get(tag), tag
    tb_steps = [s for s, _ in logged["eval/return_mean"]]
    csv_steps = [int(r[0]) for r in rows]
    assert len(tb_steps) >= len(csv_steps) - 1 and tb_steps == csv_steps[: len(tb_steps)]
