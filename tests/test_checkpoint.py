"""Checkpoints, --resume and SIGTERM (Issue 6), end to end: real signals sent to subprocesses.

The contract: on the CPU, a run killed at any point after its first checkpoint and resumed writes an
evaluations.csv byte-identical to the same run never interrupted, and the same final weights. The runs are
tiny (TINY_ARGS, 400 Hopper steps, learning from 50, an evaluation every 50, a checkpoint every 100); one of
them is interrupted three ways in turn (CHAIN) while the others run beside it. Refusals and the pieces
(EpisodeRecorder, the buffer's state, the atomic write) are checked in process.
"""
import csv
import json
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import ROOT, subprocess_env

TOTAL, EVERY = 400, 100
EXIT_REQUEUE, EXIT_SIGTERM = 75, 143


def with_flag(args, flag, value):
    args = list(args)
    if flag in args:
        args[args.index(flag) + 1] = str(value)
    else:
        args += [flag, str(value)]
    return args


def with_flags(args, flags):
    for i in range(0, len(flags), 2):
        args = with_flag(args, flags[i], flags[i + 1])
    return args


def assert_equal_tensors(a, b, where="model"):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_equal_tensors(a[k], b[k], f"{where}.{k}")
    else:
        assert torch.equal(a, b), where


def csv_steps(run_dir):
    path = Path(run_dir) / "evaluations.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        rows = list(csv.reader(f))[1:]
    return [int(r[0]) for r in rows if r and r[0].isdigit() and len(r) == 4]


def checkpoint(run_dir):
    return torch.load(Path(run_dir) / "checkpoint.pt", map_location="cpu", weights_only=True)


def has_row(step):
    return lambda run_dir: step in csv_steps(run_dir)


def has_checkpoint(run_dir):
    return (Path(run_dir) / "checkpoint.pt").exists()


def scalars(run_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


# SAC's 20 critic updates per step would make these runs 10 times slower; 2 still make several per step
SCRIPT_ARGS = {"aeq_sac": ["--utd-ratio", "2"]}

# One run interrupted three ways in turn, each time resumed with the same full command plus --resume:
# (name, when to signal, which signal)
CHAIN = [
    ("kill_after_checkpoint", has_checkpoint, signal.SIGKILL),  # as soon as the first checkpoint (100) is in place
    ("kill_mid", has_row(250), signal.SIGKILL),  # past the checkpoint at 200 (inside an episode), before 300
    ("term", has_row(350), signal.SIGTERM),  # checkpoints the step it is in, exits 75
]


@pytest.fixture(scope="module")
def base_args(script_name, tiny_args):
    args = with_flags(tiny_args, ["--total-timesteps", TOTAL, "--learning-starts", 50, "--eval-frequency", 50,
                                  "--checkpoint-frequency", EVERY])
    # the instruments too, measuring at the checkpoint steps: their CSVs and scalars must resume exactly as well
    instruments = ["--bias-eval-frequency", EVERY, "--bias-eval-states", 4, "--track-indices", 0, 7, 300,
                   "--track-frequency", 30]
    return args + SCRIPT_ARGS.get(script_name, []) + ["--save-model"] + [str(a) for a in instruments]


def run_until(popen_script, script_name, args, cwd, run_dir, condition, sig):
    """Runs the script, sends `sig` as soon as condition(run_dir) holds; returns the process and what the run
    folder held when it had stopped."""
    proc = popen_script(script_name, args, cwd)
    fired, deadline = False, time.monotonic() + 300
    try:
        while not fired and proc.poll() is None and time.monotonic() < deadline:
            if condition(run_dir):
                proc.send_signal(sig)
                fired = True
            time.sleep(0.005)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert fired, f"the run ended before its signal:\n{err}"
    return subprocess.CompletedProcess(args, proc.returncode, out, err), {
        "rows": csv_steps(run_dir), "csv": (run_dir / "evaluations.csv").read_bytes(),
        "done": (run_dir / "final.json").exists(),
        "checkpoint": checkpoint(run_dir) if has_checkpoint(run_dir) else None}


@pytest.fixture(scope="module")
def runs(script_name, base_args, popen_script, run_script, tmp_path_factory):
    """In parallel: the reference run (never interrupted); the CHAIN run; a run of 200 steps then extended to
    TOTAL; a run without checkpoints that gets SIGTERM."""
    cwd = tmp_path_factory.mktemp("ckpt")
    dirs = {name: cwd / "runs" / name for name in ("reference", "chain", "short", "no_checkpoints")}
    args = {name: with_flags(base_args, ["--run-name", name]) for name in dirs}
    resume = {name: flags + ["--resume", f"runs/{name}"] for name, flags in args.items()}

    def chain():
        stops = {}
        for i, (stage, condition, sig) in enumerate(CHAIN):
            stops[stage] = run_until(popen_script, script_name, resume["chain"] if i else args["chain"], cwd,
                                     dirs["chain"], condition, sig)
        return stops, run_script(script_name, resume["chain"], cwd)

    def short():
        first = run_script(script_name, with_flag(args["short"], "--total-timesteps", 200), cwd)
        return first, (dirs["short"] / "final.json").read_text(), run_script(script_name, resume["short"], cwd)

    with ThreadPoolExecutor(4) as pool:
        reference = pool.submit(run_script, script_name, args["reference"], cwd)
        chained, extended = pool.submit(chain), pool.submit(short)
        no_checkpoints = pool.submit(run_until, popen_script, script_name,
                                     with_flag(args["no_checkpoints"], "--checkpoint-frequency", 0), cwd,
                                     dirs["no_checkpoints"], has_row(100), signal.SIGTERM)
        out = {"reference": reference.result(), "chain": chained.result(), "short": extended.result(),
               "no_checkpoints": no_checkpoints.result()}
    finished = [out["reference"], out["chain"][1], out["short"][0], out["short"][2]]
    for proc in finished:
        assert proc.returncode == 0, f"{proc.args}:\n{proc.stdout}\n{proc.stderr}"
        assert "Traceback" not in proc.stderr and "torch threads" not in proc.stderr, proc.stderr
    return {"dirs": dirs, "stops": out["chain"][0], "short": out["short"], "no_checkpoints": out["no_checkpoints"]}


@pytest.mark.parametrize("name", ["chain", "short"])
def test_resumed_run_matches_the_uninterrupted_run(runs, script_name, name):
    ref, run = runs["dirs"]["reference"], runs["dirs"][name]
    assert (run / "evaluations.csv").read_bytes() == (ref / "evaluations.csv").read_bytes()
    model = f"{script_name}.cleanrl_model"
    a, b = (torch.load(d / model, map_location="cpu", weights_only=True) for d in (ref, run))
    assert_equal_tensors({k: v for k, v in a.items() if k != "args"}, {k: v for k, v in b.items() if k != "args"})
    final_ref, final_run = (json.loads((d / "final.json").read_text()) for d in (ref, run))
    assert final_run["global_step"] == TOTAL and final_run["final_score"] == final_ref["final_score"]
    assert json.loads((run / "args.json").read_text())["args"]["total_timesteps"] == TOTAL


@pytest.mark.parametrize("name", ["chain", "short"])
def test_resumed_instruments_match_the_uninterrupted_run(runs, name):
    ref, run = runs["dirs"]["reference"], runs["dirs"][name]
    for csv_name in ("bias.csv", "familiarity.csv"):
        assert (run / csv_name).read_bytes() == (ref / csv_name).read_bytes(), csv_name
    with open(ref / "bias.csv", newline="") as f:
        assert [int(r[0]) for r in list(csv.reader(f))[1:]] == list(range(EVERY, TOTAL + 1, EVERY))


def test_every_interruption_left_a_prefix_of_the_uninterrupted_csv(runs):
    ref = (runs["dirs"]["reference"] / "evaluations.csv").read_bytes()
    for stage, (_, stop) in runs["stops"].items():
        complete = stop["csv"][: stop["csv"].rfind(b"\n") + 1]  # a SIGKILL may cut the last row short
        assert ref.startswith(complete), stage


def test_sigkill_right_after_the_first_checkpoint(runs):
    proc, stop = runs["stops"]["kill_after_checkpoint"]
    assert proc.returncode == -signal.SIGKILL
    assert stop["checkpoint"]["global_step"] == EVERY


def test_sigkill_inside_an_episode_drops_the_rows_after_the_checkpoint(runs):
    proc, stop = runs["stops"]["kill_mid"]
    assert proc.returncode == -signal.SIGKILL
    step = stop["checkpoint"]["global_step"]
    assert step == 2 * EVERY and stop["rows"][-1] > step  # rows past the checkpoint were written, then redone
    assert len(stop["checkpoint"]["env"]["actions"]) > 0, "the checkpoint is at an episode boundary"


def test_sigterm_checkpoints_the_current_step_and_exits_75(runs):
    proc, stop = runs["stops"]["term"]
    assert proc.returncode == EXIT_REQUEUE, proc.stderr
    assert "--resume runs/chain" in proc.stderr and "Traceback" not in proc.stderr
    step = stop["checkpoint"]["global_step"]
    assert 350 <= step < TOTAL
    # the logs were flushed: every evaluation up to the checkpoint is in the CSV, none after it
    assert stop["rows"] == list(range(50, step + 1, 50)) and not stop["done"]


def test_sigterm_without_checkpoints_exits_143_and_keeps_the_logs(runs):
    proc, stop = runs["no_checkpoints"]
    assert proc.returncode == EXIT_SIGTERM, proc.stderr
    assert "no checkpoint" in proc.stderr and "Traceback" not in proc.stderr
    assert stop["checkpoint"] is None and stop["rows"][:2] == [50, 100]


def test_finished_run_keeps_its_checkpoint_and_marks_itself_done(runs):
    run = runs["dirs"]["reference"]
    assert checkpoint(run)["global_step"] == TOTAL  # what lets --resume --total-timesteps LARGER extend it
    assert sorted(p.name for p in run.glob("*.tmp")) == []
    final = json.loads((run / "final.json").read_text())
    assert set(final) == {"final_score", "global_step", "wall_time_s"} and final["global_step"] == TOTAL
    with open(run / "evaluations.csv", newline="") as f:
        returns = [float(r[1]) for r in list(csv.reader(f))[1:]]
    assert final["final_score"] == pytest.approx(np.mean(returns[-10:]))
    assert json.loads(runs["short"][1])["global_step"] == 200  # the short run was done before it was extended


def test_tensorboard_continues_without_gaps_or_duplicates(runs):
    ref, run = scalars(runs["dirs"]["reference"]), scalars(runs["dirs"]["chain"])
    for tag in ("eval/return_mean", "losses/qf_loss", "charts/episodic_return", "eval/final_score",
                "bias/bias_mean", "aeq/familiarity_p50"):
        assert [s for s, _ in run[tag]] == [s for s, _ in ref[tag]], tag
        np.testing.assert_allclose([v for _, v in run[tag]], [v for _, v in ref[tag]], err_msg=tag)


# ------------------------------------------------------------------------------- refusals

def _copy_run(runs, name, tmp_path, edit=None):
    dst = tmp_path / "runs" / name
    shutil.copytree(runs["dirs"]["reference"], dst)
    if edit:
        edit(dst)
    return dst


def _other_script_checkpoint(run_dir):
    ckpt = checkpoint(run_dir)
    ckpt["script"] = "aeq_other"
    torch.save(ckpt, run_dir / "checkpoint.pt")


def _other_script_args(run_dir):
    saved = json.loads((run_dir / "args.json").read_text())
    saved["script"] = "aeq_other"
    (run_dir / "args.json").write_text(json.dumps(saved))


# name: (how to change a copy of the finished reference run (None: no copy), extra flags, text in the error)
REFUSALS = {
    "no-such-folder": (False, [], "no args.json"),
    "no-checkpoint": (lambda d: (d / "checkpoint.pt").unlink(), [], "no checkpoint.pt"),
    "other-script-run": (_other_script_args, [], "aeq_other"),
    "other-script-checkpoint": (_other_script_checkpoint, [], "aeq_other"),
    "other-seed": (None, ["--seed", "2"], "--seed"),
    "other-num-q": (None, ["--num-q", "5"], "--num-q"),
    "fewer-total-timesteps": (None, ["--total-timesteps", "300"], "--total-timesteps"),
    "other-run-name": (None, ["--run-name", "elsewhere"], "--run-name"),
}


def _main(algo, argv, cwd, monkeypatch):
    """algo.main() in this process (a subprocess per refusal would cost a Python + torch start each); returns the
    SystemExit it raised."""
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", [f"{algo.SCRIPT}.py", *argv])
    handler = signal.getsignal(signal.SIGTERM)
    try:
        with pytest.raises(SystemExit) as exit_info:
            algo.main()
    finally:
        signal.signal(signal.SIGTERM, handler)
    return exit_info.value


@pytest.mark.parametrize("name", list(REFUSALS))
def test_resume_refusals_fail_cleanly_and_touch_nothing(runs, algo, base_args, tmp_path, monkeypatch, name):
    edit, extra, needle = REFUSALS[name]
    run_dir = tmp_path / "runs" / "reference"
    if edit is not False:
        _copy_run(runs, "reference", tmp_path, edit)
    before = {p.name: p.read_bytes() for p in run_dir.glob("*")}
    flags = with_flags(base_args, ["--run-name", "reference"] + extra) + ["--resume", "runs/reference"]
    exit_ = _main(algo, flags, tmp_path, monkeypatch)
    assert isinstance(exit_.code, str) and exit_.code.startswith("error: ") and needle in exit_.code, exit_.code
    assert "\n" not in exit_.code
    assert {p.name: p.read_bytes() for p in run_dir.glob("*")} == before


@pytest.mark.parametrize("extra,flag", [(["--checkpoint-frequency", "-1"], "--checkpoint-frequency"),
                                        (["--capture-video"], "--capture-video")], ids=["negative", "video"])
def test_bad_checkpoint_flags_fail_before_training(algo, base_args, tmp_path, monkeypatch, extra, flag):
    exit_ = _main(algo, base_args + extra, tmp_path, monkeypatch)
    assert isinstance(exit_.code, str) and exit_.code.startswith("error: ") and flag in exit_.code, exit_.code
    assert not (tmp_path / "runs").exists()


# ------------------------------------------------------------------------------- the pieces, in process

CHILD = """
import os, sys, time, torch
sys.path.insert(0, {root!r})
from aeq_utils import checkpoint as m
m.save_checkpoint(sys.argv[1], {{"version": 1, "w": torch.arange(10)}})
def stall(fd):  # the second checkpoint's bytes are in the temporary file, not yet synced or renamed
    print("writing", flush=True)
    time.sleep(120)
os.fsync = stall
m.save_checkpoint(sys.argv[1], {{"version": 2, "w": torch.zeros(10**6)}})
"""


def test_kill_during_a_checkpoint_write_leaves_the_previous_one_loadable(tmp_path):
    path = tmp_path / "checkpoint.pt"
    child = subprocess.Popen([sys.executable, "-c", CHILD.format(root=str(ROOT)), str(path)],
                             env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "writing", child.stderr.read()
        child.kill()
        child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    assert (tmp_path / "checkpoint.pt.tmp").stat().st_size > 0  # the new one was under way
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["version"] == 1 and torch.equal(ckpt["w"], torch.arange(10))


def _rollout(env, actions):
    out = []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated, truncated, info.get("episode")))
        if terminated or truncated:
            out.append(env.reset())
    return out


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            if isinstance(u, dict):
                assert u.keys() == v.keys() and all(np.array_equal(u[k], v[k]) for k in u if k != "t"), (u, v)
            else:
                np.testing.assert_array_equal(u, v)


@pytest.mark.parametrize("steps_before", [0, 7, 40])
def test_env_state_restores_mid_episode_exactly(algo, steps_before):
    # 0: right after a reset; 7: inside Hopper's first episode; 40: inside a later one (random episodes end by ~30)
    env = algo.make_env("Hopper-v5", 3)()
    env.reset(seed=3)
    _rollout(env, [env.action_space.sample() for _ in range(steps_before)])
    state = env.state_dict()
    actions = [np.random.default_rng(0).uniform(-1, 1, 3).astype(np.float32) for _ in range(60)]
    fresh = algo.make_env("Hopper-v5", 3)()
    fresh.reset(seed=99)  # what train() does before restoring: a different seed, overwritten by the state
    fresh.load_state_dict(state)
    assert np.array_equal(fresh.action_space.sample(), env.action_space.sample())
    _assert_same(_rollout(fresh, actions), _rollout(env, actions))  # every step, reset and episode statistic


def test_env_state_between_episodes_restores_the_next_reset(algo):
    env = algo.make_env("Hopper-v5", 5)()
    env.reset(seed=5)
    done = False
    while not done:  # evaluate()'s pattern: the episode ends and nothing resets until the next evaluation
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    state = env.state_dict()
    assert state["actions"] is None  # nothing to replay
    fresh = algo.make_env("Hopper-v5", 5)()
    fresh.reset(seed=0)
    fresh.load_state_dict(state)
    np.testing.assert_array_equal(fresh.reset()[0], env.reset()[0])


def test_replay_buffer_state_holds_only_the_filled_rows_and_restores_sampling(algo):
    for stored in (37, 130):  # partly filled; full and wrapped around (capacity 100)
        rb = algo.ReplayBuffer(100, 4, 2, "cpu")
        rng = np.random.default_rng(stored)
        for _ in range(stored):
            rb.add(rng.normal(size=4), rng.normal(size=2), rng.normal(), rng.normal(size=4), rng.random() < 0.1)
            if len(rb) >= 8:
                rb.sample(8)
        state = rb.state_dict()
        assert state["rows"].shape[0] == min(stored, 100) == state["size"]
        copy = algo.ReplayBuffer(100, 4, 2, "cpu")
        copy.load_state_dict(state)
        assert copy.ptr == rb.ptr and copy.max_count == rb.max_count
        for buf in (rb, copy):
            torch.manual_seed(0)
            buf.add(np.ones(4), np.ones(2), 1.0, np.ones(4), False)
            buf.batches = [buf.sample(16) for _ in range(3)]
        for x, y in zip(rb.batches, copy.batches):
            for u, v in zip(x, y):
                assert torch.equal(u, v)
        assert torch.equal(rb.counts, copy.counts) and torch.equal(rb.storage, copy.storage)
