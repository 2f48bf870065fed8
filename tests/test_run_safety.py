"""How a run ends early and what it leaves behind (issue 15): exit codes and one-line errors, two runs never
sharing a folder, status lines without a terminal, a full disk, and the flags a resume may change.

Runs are tiny and in process where a subprocess adds nothing; the real disk-full case writes into a small tmpfs.
"""
import re
import shutil
import signal
import subprocess
import sys
import threading
from types import SimpleNamespace

import pytest
import torch

from aeq_utils import errors, runs
from conftest import DEADLINE_S, ROOT, TINY_ARGS, subprocess_env

STATUS = re.compile(r"^\[status\] step (\d+)/(\d+) \((\d+)%\)  ([\d.]+) steps/s  ETA (\S+)  last eval (.+)$")


def main_in_process(algo, argv, cwd, monkeypatch):
    """algo.main() in this process; returns its SystemExit code (0 when it returned)."""
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", [f"{algo.SCRIPT}.py", *map(str, argv)])
    handler = signal.getsignal(signal.SIGTERM)
    try:
        algo.main()
        return 0
    except SystemExit as e:
        if isinstance(e.code, str):  # what the interpreter does with sys.exit("message")
            print(e.code, file=sys.stderr)
            return 1
        return e.code
    finally:
        signal.signal(signal.SIGTERM, handler)


def one_error_line(capsys):
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("error: "), err
    return err


def tiny(algo, *extra):
    args = [*TINY_ARGS, *extra]
    return args + (["--utd-ratio", "2", "--policy-frequency", "2"] if algo.SCRIPT == "aeq_sac" else [])


# ------------------------------------------------------------------------------- exit codes, one line each

def test_a_flag_tyro_cannot_parse_is_one_line_and_exit_2(algo, tmp_path, monkeypatch, capsys):
    for bad, flag in ((["--q-target", "median"], "--q-target"), (["--total-timesteps", "abc"], "--total-timesteps"),
                      (["--no-such-flag", "3"], "--no-such-flag")):
        assert main_in_process(algo, [*TINY_ARGS, *bad], tmp_path, monkeypatch) == 2
        assert flag in one_error_line(capsys)
    assert not (tmp_path / "runs").exists()


def test_divergence_exits_65_and_keeps_the_logs(algo, tmp_path, monkeypatch, capsys):
    # a penalty weight of 1e38 turns the target into inf: the critics' loss is not finite from the first update
    code = main_in_process(algo, tiny(algo, "--beta-b", "1e38", "--run-name", "r"), tmp_path, monkeypatch)
    assert code == errors.EXIT_DIVERGED == 65
    assert "training diverged by step 100" in one_error_line(capsys)
    run_dir = tmp_path / "runs" / "r"
    assert (run_dir / "evaluations.csv").read_text().startswith("global_step,")  # written before, kept
    assert not (run_dir / "final.json").exists()


def test_ctrl_c_exits_130_and_keeps_the_logs(td3, tmp_path, monkeypatch, capsys):
    evaluate = td3.evaluate
    calls = []

    def interrupted_second_evaluation(*a):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return evaluate(*a)

    monkeypatch.setattr(td3, "evaluate", interrupted_second_evaluation)
    assert main_in_process(td3, [*TINY_ARGS, "--run-name", "r"], tmp_path, monkeypatch) == errors.EXIT_INTERRUPTED
    assert capsys.readouterr().err.strip() == "interrupted: the logs and evaluations.csv written so far are kept"
    rows = (tmp_path / "runs" / "r" / "evaluations.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].startswith("100,")  # the first evaluation, flushed before the interrupt


# ------------------------------------------------------------------------------- never two runs in one folder

def test_a_taken_default_name_gets_a_suffix_even_when_runs_race(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(runs.time, "time", lambda: 1700000000.0)  # every run starts in the same second
    args = SimpleNamespace(run_name=None, env_id="Pendulum-v1", exp_name="aeq_td3", seed=1)
    names, barrier = [], threading.Barrier(8)

    def start():
        barrier.wait()
        names.append(runs.make_run_folder(args)[0])

    threads = [threading.Thread(target=start) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    base = "Pendulum-v1__aeq_td3__1__1700000000"
    assert sorted(names) == sorted([base] + [f"{base}-{k}" for k in range(2, 9)])
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == sorted(names)


def test_two_runs_given_one_run_name_never_share_its_folder(script_name, tmp_path):
    cmd = [sys.executable, str(ROOT / f"{script_name}.py"), *TINY_ARGS, "--run-name", "same"]
    if script_name == "aeq_sac":
        cmd += ["--utd-ratio", "2", "--policy-frequency", "2"]
    procs = [subprocess.Popen(cmd, cwd=tmp_path, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    results = [p.communicate(timeout=DEADLINE_S) + (p.returncode,) for p in procs]
    codes = sorted(code for _, _, code in results)
    assert codes == [0, 1], results  # whichever made the folder first runs; the other stops before writing
    _, err, _ = next(r for r in results if r[2] == 1)
    assert err.strip() == "error: runs/same already exists: choose another --run-name"
    rows = (tmp_path / "runs" / "same" / "evaluations.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows] == ["global_step", "100", "200"]  # one run's rows, not two


# ------------------------------------------------------------------------------- status lines

def test_a_run_without_a_terminal_prints_a_status_line_at_each_evaluation(script_name, tmp_path):
    log = tmp_path / "run.log"
    cmd = [sys.executable, str(ROOT / f"{script_name}.py"), *TINY_ARGS, "--run-name", "r"]
    if script_name == "aeq_sac":
        cmd += ["--utd-ratio", "2", "--policy-frequency", "2"]
    with open(log, "w") as out:  # stdout on a file, as in a sweep's log or Slurm's output
        assert subprocess.run(cmd, cwd=tmp_path, env=subprocess_env(), stdout=out, timeout=DEADLINE_S).returncode == 0
    lines = [STATUS.match(line) for line in log.read_text().splitlines() if line.startswith("[status]")]
    assert all(lines) and [(m[1], m[2], m[3]) for m in lines] == [("100", "200", "50"), ("200", "200", "100")]
    first, last = lines
    assert float(first[4]) > 0 and first[5] != "-" and last[5] == "0:00:00"
    assert re.fullmatch(r"-?\d+\.\d at step 100", first[6]) and last[6].endswith("at step 200")


def test_status_lines_come_every_few_minutes_between_evaluations(td3, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(runs, "STATUS_EVERY_S", 0.0)  # "every few minutes", made every step
    assert main_in_process(td3, [*TINY_ARGS, "--eval-frequency", "200"], tmp_path, monkeypatch) == 0
    steps = [int(m[1]) for m in map(STATUS.match, capsys.readouterr().out.splitlines()) if m]
    assert steps[:3] == [1, 2, 3] and steps[-1] == 200 and len(steps) >= 200
    assert runs.status_line(10, 50, 2.0, None).endswith("ETA 0:00:20  last eval -")


# ------------------------------------------------------------------------------- a full disk

@pytest.fixture
def small_disk(tmp_path):
    mount = tmp_path / "disk"
    mount.mkdir()

    def mount_of(size):
        if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount)],
                          capture_output=True).returncode != 0:
            pytest.skip("cannot mount a tmpfs here (needs root)")
        return mount

    yield mount_of
    subprocess.run(["umount", str(mount)], capture_output=True)


def test_a_checkpoint_on_a_full_disk_is_one_line_leaves_no_temporary_file_and_resumes(
        td3, tmp_path, monkeypatch, capsys, small_disk):
    args = [*TINY_ARGS, "--total-timesteps", "300", "--checkpoint-frequency", "100", "--run-name", "r"]
    reference = tmp_path / "reference"
    reference.mkdir()
    assert main_in_process(td3, args, reference, monkeypatch) == 0
    size = (reference / "runs" / "r" / "checkpoint.pt").stat().st_size
    # room for the logs and one checkpoint, not for the second one beside it
    disk = small_disk(f"{size * 3 // 2 // 1024}k")
    code = main_in_process(td3, args, disk, monkeypatch)
    assert code == errors.EXIT_DISK_FULL == 74
    err = one_error_line(capsys)
    assert "no space left on the disk of runs/r/checkpoint.pt" in err and "MB free, it needs about" in err
    run_dir = disk / "runs" / "r"
    assert not (run_dir / "checkpoint.pt.tmp").exists()
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["global_step"] == 100  # the previous one
    # with room again, the run resumes from it and ends as the uninterrupted run did
    moved = tmp_path / "moved"
    shutil.copytree(disk, moved)
    assert main_in_process(td3, ["--resume", "runs/r"], moved, monkeypatch) == 0
    assert ((moved / "runs" / "r" / "evaluations.csv").read_bytes()
            == (reference / "runs" / "r" / "evaluations.csv").read_bytes())


def test_a_csv_row_on_a_full_disk_is_one_line_and_exit_74(td3, tmp_path, monkeypatch, capsys):
    import errno

    class FullDisk:
        def write(self, rows):
            raise OSError(errno.ENOSPC, "No space left on device")

    original = runs.open_evaluations
    monkeypatch.setattr(runs, "open_evaluations", lambda d, rows: (original(d, rows), FullDisk())[1])
    assert main_in_process(td3, TINY_ARGS, tmp_path, monkeypatch) == errors.EXIT_DISK_FULL
    assert "no space left on the disk of" in one_error_line(capsys)


# ------------------------------------------------------------------------------- what a resume may change

def test_a_resume_may_change_the_flags_that_do_not_change_the_learning(algo, tmp_path, monkeypatch, capsys):
    first = tmp_path / "first"
    first.mkdir()
    base = tiny(algo, "--run-name", "r")
    assert main_in_process(algo, [*base, "--checkpoint-frequency", "100"], first, monkeypatch) == 0
    assert main_in_process(algo, ["--resume", "runs/r", "--total-timesteps", "400", "--checkpoint-frequency", "50",
                                  "--save-model"], first, monkeypatch) == 0
    saved = __import__("json").loads((first / "runs" / "r" / "args.json").read_text())["args"]
    assert saved["checkpoint_frequency"] == 50 and saved["save_model"] and saved["total_timesteps"] == 400
    straight = tmp_path / "straight"
    straight.mkdir()
    assert main_in_process(algo, [*base, "--total-timesteps", "400"], straight, monkeypatch) == 0
    assert ((first / "runs" / "r" / "evaluations.csv").read_bytes()
            == (straight / "runs" / "r" / "evaluations.csv").read_bytes())
    capsys.readouterr()
    # a flag that changes the learning is still refused, in one line
    assert main_in_process(algo, ["--resume", "runs/r", "--learning-rate", "0.1"], first, monkeypatch) == 1
    assert "--learning-rate 0.1 contradicts the run's 0.0003" in one_error_line(capsys)
