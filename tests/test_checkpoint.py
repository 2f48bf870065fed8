"""Checkpoints, --resume and SIGTERM (Issue 6), end to end: real signals sent to subprocesses.

The contract: on the CPU, a run killed at any point after its first checkpoint and resumed writes an
evaluations.csv byte-identical to the same run never interrupted, and the same final weights. The runs are
tiny (TINY_ARGS, 400 Hopper steps, learning from 50, an evaluation every 50, a checkpoint every 100). One run goes
the whole way in one process (the reference); another (the chain) is run to 200 steps, extended to 400 with
--resume, killed, resumed and stopped by SIGTERM, and resumed to the end; a third gets SIGTERM without checkpoints.
No check depends on when a signal lands: each asserts what must hold wherever it landed (the exit code by the
state the run was in, the CSV a prefix of the reference's, the resumed run equal to the reference).
Refusals, the resume's safeguards and the pieces (EpisodeRecorder, the buffer's state, the atomic write) are
checked in process.
"""
import csv
import gc
import json
import select
import shutil
import signal
import subprocess
import sys
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

import prestarted
from aeq_utils import device
from aeq_utils.checkpoint import EpisodeRecorder
from aeq_utils.errors import UsageError
from conftest import DEADLINE_S, ROOT, SCRIPT_TINY_ARGS, main_in_process, run_main, subprocess_env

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


def final(run_dir):
    path = Path(run_dir) / "final.json"
    return json.loads(path.read_text()) if path.exists() else None


def progressed_past_its_checkpoint(run_dir):
    """A condition, made before the process starts, that holds once that process has written an evaluation past
    the checkpoint it resumes from (or past step 0): a row of its own, in the evaluations.csv it rewrote when it
    started (a new file), not a row the previous process left."""
    path = Path(run_dir) / "evaluations.csv"
    old_file = path.stat().st_ino if path.exists() else None
    start = checkpoint(run_dir)["global_step"] if has_checkpoint(run_dir) else 0

    def condition(run_dir):
        try:
            rewritten = path.stat().st_ino != old_file
        except FileNotFoundError:
            return False
        rows = csv_steps(run_dir)
        return rewritten and bool(rows) and rows[-1] > start

    return condition


def scalars(run_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.fixture(scope="module")
def base_args(script_name, tiny_args):
    args = with_flags(tiny_args, ["--total-timesteps", TOTAL, "--learning-starts", 50, "--eval-frequency", 50,
                                  "--checkpoint-frequency", EVERY])
    # the instruments too, measuring at the checkpoint steps: their CSVs and scalars must resume exactly as well
    instruments = ["--bias-eval-frequency", EVERY, "--bias-eval-states", 4, "--track-indices", 0, 7, 300,
                   "--track-frequency", 30]
    return args + SCRIPT_TINY_ARGS.get(script_name, []) + ["--save-model"] + [str(a) for a in instruments]


def run_until(popen_script, script_name, args, cwd, run_dir, sig, condition=None, deadline_s=DEADLINE_S):
    """Runs the script and sends `sig` once condition(run_dir) holds (by default: once it has progressed past
    its checkpoint); returns the process and what the run folder held when it had stopped. The signal may land
    any time after the condition held, or after the run ended (then it does nothing)."""
    condition = condition or progressed_past_its_checkpoint(run_dir)
    proc = popen_script(script_name, args, cwd)
    fired, deadline = False, time.monotonic() + deadline_s
    try:
        while not fired and proc.poll() is None:
            assert time.monotonic() < deadline, f"{sig.name} not sent within {deadline_s} s"
            if condition(run_dir):
                proc.send_signal(sig)  # nothing if the process has just ended
                fired = True
            else:
                time.sleep(0.02)
        out, err = proc.communicate(timeout=DEADLINE_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return subprocess.CompletedProcess(args, proc.returncode, out, err), {
        "rows": csv_steps(run_dir), "csv": (run_dir / "evaluations.csv").read_bytes(), "final": final(run_dir),
        "checkpoint": checkpoint(run_dir) if has_checkpoint(run_dir) else None}


# The chain after its first 200 steps: each stage resumes with the same full command plus --resume and gets its
# signal once it has written an evaluation past the checkpoint it resumed from
CHAIN = [("kill", signal.SIGKILL), ("term", signal.SIGTERM)]
SHORT = 200  # the chain's first run, then extended to TOTAL


@pytest.fixture(scope="module")
def runs(algo, script_name, base_args, popen_script, run_script, tmp_path_factory):
    """In parallel: the reference run (never interrupted, a process of its own); the chain; a run without
    checkpoints that gets SIGTERM. The chain's first and last runs, which no signal reaches, run in this process
    (main() installs its handlers, so on this thread), its two stopped stages as real processes."""
    cwd = tmp_path_factory.mktemp("ckpt")
    dirs = {name: cwd / "runs" / name for name in ("reference", "chain", "no_checkpoints")}
    args = {name: with_flags(base_args, ["--run-name", name]) for name in dirs}
    resume = args["chain"] + ["--resume", "runs/chain"]

    with ThreadPoolExecutor(2) as pool:
        reference = pool.submit(run_script, script_name, args["reference"], cwd)
        no_checkpoints = pool.submit(run_until, popen_script, script_name,
                                     with_flag(args["no_checkpoints"], "--checkpoint-frequency", 0), cwd,
                                     dirs["no_checkpoints"], signal.SIGTERM, has_row(100))
        first = run_main(algo, with_flag(args["chain"], "--total-timesteps", SHORT), cwd)
        assert first.returncode == 0, first.stderr
        short = {"final": final(dirs["chain"]), "checkpoint": checkpoint(dirs["chain"])}
        stops = {stage: run_until(popen_script, script_name, resume, cwd, dirs["chain"], sig) for stage, sig in CHAIN}
        last = run_main(algo, resume, cwd)
        out = {"reference": reference.result(), "no_checkpoints": no_checkpoints.result()}
    for proc in [out["reference"], last]:
        assert proc.returncode == 0, f"{proc.args}:\n{proc.stdout}\n{proc.stderr}"
        assert "Traceback" not in proc.stderr and "torch threads" not in proc.stderr, proc.stderr
    return {"dirs": dirs, "short": short, "stops": stops, "no_checkpoints": out["no_checkpoints"]}


def test_resumed_run_matches_the_uninterrupted_run(runs, script_name):
    ref, run = runs["dirs"]["reference"], runs["dirs"]["chain"]
    assert (run / "evaluations.csv").read_bytes() == (ref / "evaluations.csv").read_bytes()
    model = f"{script_name}.cleanrl_model"
    a, b = (torch.load(d / model, map_location="cpu", weights_only=True) for d in (ref, run))
    assert a["sizes"] == b["sizes"]
    assert_equal_tensors({k: v for k, v in a.items() if k not in ("args", "sizes")},
                         {k: v for k, v in b.items() if k not in ("args", "sizes")})
    final_ref, final_run = final(ref), final(run)
    assert final_run["global_step"] == TOTAL and final_run["final_score"] == final_ref["final_score"]
    assert json.loads((run / "args.json").read_text())["args"]["total_timesteps"] == TOTAL


def test_resumed_instruments_match_the_uninterrupted_run(runs):
    ref, run = runs["dirs"]["reference"], runs["dirs"]["chain"]
    for csv_name in ("bias.csv", "familiarity.csv"):
        assert (run / csv_name).read_bytes() == (ref / csv_name).read_bytes(), csv_name
    with open(ref / "bias.csv", newline="") as f:
        assert [int(r[0]) for r in list(csv.reader(f))[1:]] == list(range(EVERY, TOTAL + 1, EVERY))


def test_the_extended_run_resumed_inside_an_episode_from_a_finished_run(runs):
    # the first 200 steps ended as a finished run; the resume that extended it replayed an episode under way
    short = runs["short"]
    assert short["final"]["global_step"] == SHORT and short["checkpoint"]["global_step"] == SHORT
    assert len(short["checkpoint"]["env"]["actions"]) > 0, "the checkpoint is at an episode boundary"


def test_every_interruption_left_a_prefix_of_the_uninterrupted_csv(runs):
    ref = (runs["dirs"]["reference"] / "evaluations.csv").read_bytes()
    for stage, (_, stop) in [*runs["stops"].items(), ("no_checkpoints", runs["no_checkpoints"])]:
        complete = stop["csv"][: stop["csv"].rfind(b"\n") + 1]  # a SIGKILL may cut the last row short
        assert ref.startswith(complete), stage


def assert_finished(proc, stop):
    """The signal landed after the run's last step: it ended as an uninterrupted run does."""
    assert proc.returncode == 0, proc.stderr
    assert stop["final"]["global_step"] == TOTAL and stop["rows"] == list(range(50, TOTAL + 1, 50))


def test_a_sigkill_anywhere_leaves_the_last_checkpoint_and_no_stale_final_json(runs):
    proc, stop = runs["stops"]["kill"]
    if proc.returncode == 0:
        return assert_finished(proc, stop)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    step = stop["checkpoint"]["global_step"]
    assert SHORT <= step <= TOTAL and (step % EVERY == 0 or step == TOTAL)  # a SIGKILL writes no checkpoint
    assert set(range(50, step + 1, 50)) <= set(stop["rows"])  # every evaluation up to the checkpoint is kept
    # the finished short run's final.json went when the resume started: a killed resume is not a finished run
    assert stop["final"] is None or stop["final"]["global_step"] == TOTAL


def test_a_sigterm_anywhere_checkpoints_the_step_it_stopped_at_and_exits_75(runs):
    proc, stop = runs["stops"]["term"]
    if proc.returncode == 0:
        return assert_finished(proc, stop)
    assert proc.returncode == EXIT_REQUEUE, proc.stderr
    assert "--resume runs/chain" in proc.stderr and "Traceback" not in proc.stderr
    resumed_from = runs["stops"]["kill"][1]["checkpoint"]["global_step"]
    step = stop["checkpoint"]["global_step"]  # any step, not only a checkpoint step
    assert resumed_from < step <= TOTAL
    # the logs were flushed: every evaluation up to the checkpoint is in the CSV, none after it
    assert stop["rows"] == list(range(50, step + 1, 50)) and stop["final"] is None
    assert [row[0] for row in stop["checkpoint"]["loop"]["evaluations"]] == stop["rows"]


def test_sigterm_without_checkpoints_exits_143_and_keeps_the_logs(runs):
    proc, stop = runs["no_checkpoints"]
    if proc.returncode == 0:
        return assert_finished(proc, stop)
    assert proc.returncode == EXIT_SIGTERM, proc.stderr
    assert "no checkpoint" in proc.stderr and "Traceback" not in proc.stderr
    assert stop["checkpoint"] is None and stop["final"] is None
    assert stop["rows"] == list(range(50, stop["rows"][-1] + 1, 50)) and stop["rows"][-1] >= 100


def test_finished_run_keeps_its_checkpoint_and_marks_itself_done(runs):
    run = runs["dirs"]["reference"]
    assert checkpoint(run)["global_step"] == TOTAL  # what lets --resume --total-timesteps LARGER extend it
    assert sorted(p.name for p in run.glob("*.tmp")) == []
    done = final(run)
    assert set(done) == {"final_score", "global_step", "wall_time_s"} and done["global_step"] == TOTAL
    with open(run / "evaluations.csv", newline="") as f:
        returns = [float(r[1]) for r in list(csv.reader(f))[1:]]
    assert done["final_score"] == pytest.approx(np.mean(returns[-10:]))


def test_tensorboard_continues_without_gaps_or_duplicates(runs):
    ref, run = scalars(runs["dirs"]["reference"]), scalars(runs["dirs"]["chain"])
    for tag in ("eval/return_mean", "losses/qf_loss", "charts/episodic_return", "eval/final_score",
                "bias/bias_mean", "aeq/familiarity_p50"):
        assert [s for s, _ in run[tag]] == [s for s, _ in ref[tag]], tag
        assert [v for _, v in run[tag]] == [v for _, v in ref[tag]], tag  # an exact resume logs the same values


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


def _env_that_does_not_replay(run_dir):
    # what a resume finds when the env's episode, replayed from its reset, ends elsewhere than it did (an env
    # whose reset or steps depend on more than its RNG and the actions)
    ckpt = checkpoint(run_dir)
    env = ckpt["env"]
    if env["actions"] is None:  # the checkpoint is between episodes: give it an episode to replay
        env["actions"] = torch.zeros((2, 3))
    env["obs"] = torch.full((11,), 7.0, dtype=torch.float64)
    torch.save(ckpt, run_dir / "checkpoint.pt")


# name: (how to change a copy of the finished reference run (None: no copy), extra flags, text in the error)
REFUSALS = {
    "env-does-not-replay": (_env_that_does_not_replay, [], "Hopper-v5 did not replay to its saved state"),
    "no-such-folder": (False, [], "runs/reference: no such folder"),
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
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        exit_ = _main(algo, flags, tmp_path, monkeypatch)
        gc.collect()
    assert isinstance(exit_.code, str) and exit_.code.startswith("error: ") and needle in exit_.code, exit_.code
    assert "\n" not in exit_.code
    assert {p.name: p.read_bytes() for p in run_dir.glob("*")} == before
    # the run's files are closed too (a refusal after the instruments opened their CSVs left them to the GC)
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)], [str(w.message) for w in caught]


@pytest.mark.parametrize("extra,flag", [(["--checkpoint-frequency", "-1"], "--checkpoint-frequency"),
                                        (["--capture-video"], "--capture-video")], ids=["negative", "video"])
def test_bad_checkpoint_flags_fail_before_training(algo, base_args, tmp_path, monkeypatch, extra, flag):
    exit_ = _main(algo, base_args + extra, tmp_path, monkeypatch)
    assert isinstance(exit_.code, str) and exit_.code.startswith("error: ") and flag in exit_.code, exit_.code
    assert not (tmp_path / "runs").exists()


# ------------------------------------------------------------------------------- the resume's safeguards

def resume_flags(base_args, *extra):
    return with_flags(base_args, ["--run-name", "reference", *extra]) + ["--resume", "runs/reference"]


def test_a_resume_with_another_torch_thread_count_warns(runs, algo, base_args, tmp_path, monkeypatch, capsys):
    threads = torch.get_num_threads()

    def other_thread_count(run_dir):
        ckpt = checkpoint(run_dir)
        assert ckpt["torch_threads"] == threads  # the subprocesses' and this process's (conftest): 1
        ckpt["torch_threads"] = threads + 2
        torch.save(ckpt, run_dir / "checkpoint.pt")

    _copy_run(runs, "reference", tmp_path, other_thread_count)
    proc = main_in_process(algo, resume_flags(base_args), tmp_path, monkeypatch, capsys)  # nothing left to run
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.splitlines() == [f"warning: the run used {threads + 2} torch threads and resumes with "
                                        f"{threads}: on the CPU it will not match an uninterrupted run"]


def test_a_resume_on_another_device_warns(runs, algo, base_args, tmp_path, monkeypatch, capsys):
    # a checkpoint records the device that computed it; floats round differently on a GPU
    def made_on_a_gpu(run_dir):
        ckpt = checkpoint(run_dir)
        assert ckpt["device"] == "cpu" and ckpt["rng"]["cuda"] == []  # CUDA's RNG only for a CUDA run
        ckpt["device"] = "cuda (NVIDIA H100 80GB HBM3)"
        torch.save(ckpt, run_dir / "checkpoint.pt")

    _copy_run(runs, "reference", tmp_path, made_on_a_gpu)
    proc = main_in_process(algo, resume_flags(base_args), tmp_path, monkeypatch, capsys)  # nothing left to run
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.splitlines() == ["warning: the run computed on cuda (NVIDIA H100 80GB HBM3) and resumes on "
                                        "cpu: floats round differently there, so it will not match an "
                                        "uninterrupted run"]


def test_a_cuda_resume_on_another_gpu_count_warns_that_cuda_draws_start_anew(monkeypatch, capsys):
    # without a GPU here: the state of one GPU's generator, restored for a "cuda" run on a machine with two
    from aeq_utils.checkpoint import global_rng_state, set_global_rng_state
    state = {**global_rng_state("cpu"), "cuda": [torch.zeros(16, dtype=torch.uint8)]}
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", lambda states: pytest.fail("restored the wrong count"))
    capsys.readouterr()
    set_global_rng_state(state, "cuda")
    assert capsys.readouterr().err == ("warning: the checkpoint holds the CUDA random state of 1 GPUs and this "
                                       "machine has 2: CUDA's random draws are not those of an uninterrupted run\n")
    restored = []
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", restored.append)
    set_global_rng_state(state, "cuda")
    assert restored == [state["cuda"]] and capsys.readouterr().err == ""


def test_a_resume_under_other_library_versions_warns_and_records_them(runs, algo, base_args, tmp_path,
                                                                       monkeypatch, capsys):
    # args.json's "versions" is what a same-seed rerun needs; a resume under others is not the run it continues
    def made_under_mujoco_3(run_dir):
        saved = json.loads((run_dir / "args.json").read_text())
        assert [entry["from_step"] for entry in saved["versions"]] == [0]
        saved["versions"][0]["mujoco"] = "3.0.0"
        (run_dir / "args.json").write_text(json.dumps(saved))

    run_dir = _copy_run(runs, "reference", tmp_path, made_under_mujoco_3)
    now = json.loads((run_dir / "args.json").read_text())["versions"][0]
    proc = main_in_process(algo, resume_flags(base_args), tmp_path, monkeypatch, capsys)  # nothing left to run
    assert proc.returncode == 0, proc.stderr
    assert [line for line in proc.stderr.splitlines() if "versions" in line] == [
        f"warning: resumed at step {TOTAL} under other versions (mujoco 3.0.0 -> {mujoco.__version__}): the steps "
        "from here on are not the ones the run would have taken"]
    versions = json.loads((run_dir / "args.json").read_text())["versions"]
    assert versions == [{**now, "mujoco": "3.0.0"}, {**now, "from_step": TOTAL, "mujoco": mujoco.__version__}]


def test_a_resume_on_another_machine_appends_its_own_and_keeps_the_start_time(runs, algo, base_args, tmp_path,
                                                                              monkeypatch, capsys):
    # args.json records each machine a run computed on: the same seed gives other numbers on another CPU
    def made_elsewhere(run_dir):
        saved = json.loads((run_dir / "args.json").read_text())
        saved["versions"][0] |= {"cpu": "Another CPU", "cpu_capability": "AVX512"}
        (run_dir / "args.json").write_text(json.dumps(saved))

    run_dir = _copy_run(runs, "reference", tmp_path, made_elsewhere)
    before = json.loads((run_dir / "args.json").read_text())
    proc = main_in_process(algo, resume_flags(base_args), tmp_path, monkeypatch, capsys)
    assert proc.returncode == 0, proc.stderr
    after = json.loads((run_dir / "args.json").read_text())
    here = device.machine("cpu")
    assert here["cpu"] == device.cpu_model() and here["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert after["versions"] == [before["versions"][0], {**before["versions"][0], **here, "from_step": TOTAL}]
    assert after["started"] == before["started"]


def test_a_resume_of_a_run_that_recorded_no_machine_records_this_one(runs, algo, base_args, tmp_path, monkeypatch,
                                                                     capsys):
    # a run made before args.json held the machine and the start time (results/'s early ones) still resumes
    def made_before_machines_were_recorded(run_dir):
        saved = json.loads((run_dir / "args.json").read_text())
        del saved["started"]
        saved["versions"] = [{k: v for k, v in saved["versions"][0].items() if k not in device.machine("cpu")}]
        (run_dir / "args.json").write_text(json.dumps(saved))

    run_dir = _copy_run(runs, "reference", tmp_path, made_before_machines_were_recorded)
    old = json.loads((run_dir / "args.json").read_text())["versions"][0]
    proc = main_in_process(algo, resume_flags(base_args), tmp_path, monkeypatch, capsys)
    assert proc.returncode == 0, proc.stderr
    after = json.loads((run_dir / "args.json").read_text())
    assert after["versions"] == [old, {**old, **device.machine("cpu"), "from_step": TOTAL}]
    assert "started" not in after  # unknown, so not made up


def test_a_resume_under_the_same_versions_keeps_one_record(runs, algo, base_args, tmp_path, monkeypatch, capsys):
    run_dir = _copy_run(runs, "reference", tmp_path)
    before = json.loads((run_dir / "args.json").read_text())["versions"]
    proc = main_in_process(algo, resume_flags(base_args), tmp_path, monkeypatch, capsys)
    assert proc.returncode == 0 and "versions" not in proc.stderr, proc.stderr
    assert json.loads((run_dir / "args.json").read_text())["versions"] == before


def test_a_resume_of_a_finished_run_that_crashes_leaves_no_final_json(runs, algo, base_args, tmp_path, monkeypatch,
                                                                       capsys):
    # final.json marks a run done (the sweep skips it): the resume removes it when it starts, so a crash after
    # that cannot leave the extended run looking finished
    run_dir = _copy_run(runs, "reference", tmp_path)
    assert final(run_dir)["global_step"] == TOTAL

    def crash(*args):
        raise RuntimeError("a crash in the extended run")

    monkeypatch.setattr(algo, "evaluate", crash)  # the first evaluation after the resume, at TOTAL + 50
    with pytest.raises(RuntimeError, match="a crash in the extended run"):
        main_in_process(algo, resume_flags(base_args, "--total-timesteps", TOTAL + EVERY), tmp_path, monkeypatch,
                        capsys)
    assert final(run_dir) is None
    assert checkpoint(run_dir)["global_step"] == TOTAL and csv_steps(run_dir) == list(range(50, TOTAL + 1, 50))


class CountingResets(gym.Env):
    """An env whose reset depends on how often it was reset, not on its RNG: its episodes do not replay."""
    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    resets = 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.resets += 1
        self.x = np.array([self.resets, 0.0])
        return self.x.copy(), {}

    def step(self, action):
        self.x = self.x + [0.0, float(action[0])]
        return self.x.copy(), 0.0, False, False, {}


def test_an_episode_that_does_not_replay_to_its_saved_state_is_refused():
    env = EpisodeRecorder(CountingResets())
    env.reset(seed=1)
    env.reset(seed=1)  # the second episode starts at [2, 0]; a fresh env's replay of it starts at [1, 0]
    env.step(np.array([0.5], dtype=np.float32))
    state = env.state_dict()
    with pytest.raises(UsageError, match="did not replay to its saved state"):
        EpisodeRecorder(CountingResets()).load_state_dict(state)
    # the check is no false alarm: an env that did replay loads
    again = EpisodeRecorder(CountingResets())
    again.reset(seed=0)
    again.load_state_dict(state)
    np.testing.assert_array_equal(again.step(np.array([0.0], dtype=np.float32))[0], [2.0, 0.5])


# ------------------------------------------------------------------------------- the pieces, in process

CHILD = """
import os, sys, time, torch
sys.path.insert(0, {root!r})
from aeq_utils import checkpoint as m
m.save_checkpoint(sys.argv[1], {{"version": 1, "w": torch.arange(10)}})
def stall(fd):  # the second checkpoint's bytes are in the temporary file, not yet synced or renamed
    print("writing", flush=True)
    time.sleep({deadline})
os.fsync = stall
m.save_checkpoint(sys.argv[1], {{"version": 2, "w": torch.zeros(10**6)}})
"""


def test_kill_during_a_checkpoint_write_leaves_the_previous_one_loadable(tmp_path):
    path = tmp_path / "checkpoint.pt"
    child = prestarted.popen(["-c", CHILD.format(root=str(ROOT), deadline=DEADLINE_S), path], tmp_path,
                             subprocess_env())
    try:
        ready, _, _ = select.select([child.stdout], [], [], DEADLINE_S)  # a deadline on the wait
        assert ready, f"the child did not start its second checkpoint within {DEADLINE_S} s"
        assert child.stdout.readline().strip() == "writing", child.stderr.read()
        child.kill()
        child.communicate(timeout=DEADLINE_S)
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
