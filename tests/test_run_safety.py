"""How a run ends early and what it leaves behind (issues 15, 26): exit codes and one-line errors, one writer per
run folder (two runs never share one; a second writer stops before writing, a dead one leaves none behind), sizes
that cannot fit refused in a line, status lines without a terminal, a full disk, and the flags a resume may change.

Runs are tiny and in process where a subprocess adds nothing; the real disk-full case writes into a small tmpfs.
"""
import errno
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

import prestarted
from aeq_utils import checkpoint, console, errors, folder_lock, memory, run_folder, training_run
from conftest import DEADLINE_S, ROOT, TINY_ARGS, run_main, subprocess_env

STATUS = re.compile(r"^\[status\] step (\d+)/(\d+) \((\d+)%\)  ([\d.]+) steps/s  ETA (\S+) \((.+)\)  last eval (.+)$")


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


def test_a_mistyped_flag_gets_the_closest_flags_not_its_value_as_a_flag(algo, tmp_path, monkeypatch, capsys):
    assert main_in_process(algo, [*TINY_ARGS, "--beta", "1.0"], tmp_path, monkeypatch) == 2
    assert one_error_line(capsys) == "error: unrecognized option --beta (did you mean --beta-b or --beta-s?)"
    assert main_in_process(algo, [*TINY_ARGS, "--total-timestep", "100", "--beta", "2"], tmp_path, monkeypatch) == 2
    assert one_error_line(capsys) == ("error: unrecognized options --total-timestep (did you mean --total-timesteps?), "
                                      "--beta (did you mean --beta-b or --beta-s?)")


def test_every_problem_of_a_command_line_is_reported_at_once(algo, tmp_path, monkeypatch, capsys):
    """Each on its own line, starting with "error:" (the sweep's ledger reads them), exit 1, no run folder."""
    bad = ["--learning-starts", "5000", "--total-timesteps", "100", "--env-id", "Pendulum-v0", "--gamma", "2"]
    assert main_in_process(algo, [*TINY_ARGS, *bad], tmp_path, monkeypatch) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == ["error: --gamma must lie in (0, 1], got 2.0",
                     "error: --learning-starts 5000 is not before the last step (--total-timesteps 100): nothing "
                     "would be learned",
                     "error: --env-id Pendulum-v0: Environment version v0 for `Pendulum` is deprecated. Please use "
                     "`Pendulum-v1` instead."], lines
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
    assert capsys.readouterr().err.strip() == (
        "interrupted: the logs and evaluations.csv written so far are kept in runs/r; the run cannot be resumed, it "
        "wrote no checkpoints (--checkpoint-frequency K would have allowed it)")
    rows = (tmp_path / "runs" / "r" / "evaluations.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].startswith("100,")  # the first evaluation, flushed before the interrupt


def test_ctrl_c_with_checkpoints_writes_one_and_says_how_to_go_on(td3, checkpointed, tmp_path, monkeypatch,
                                                                   capsys):
    """A real Ctrl-C (SIGINT) in the middle of a run that writes checkpoints: the step in progress ends, a
    checkpoint of it is written, the resume command printed (exit 130); that command continues the run to the
    files of the run never interrupted (both in this process: one torch thread, as the subprocess had)."""
    cwd = copy_of(checkpointed, tmp_path)
    budget = 500  # a resume keeps it: the run is still going when the Ctrl-C comes, after step 300
    run = prestarted.popen(resume_command(budget), cwd, subprocess_env())
    csv = cwd / "runs" / "r" / "evaluations.csv"
    wait_for(lambda: csv.read_text().count("\n") >= 4, "evaluation at step 300", run)  # the header, 100 ... 300
    run.send_signal(signal.SIGINT)
    out, err = run.communicate(timeout=DEADLINE_S)
    assert run.returncode == errors.EXIT_INTERRUPTED == 130, err
    step = int(re.fullmatch(r"interrupted \(Ctrl-C\) after step (\d+): checkpoint written; continue with: python "
                            rf"{re.escape(str(ROOT / 'aeq_td3.py'))} --resume runs/r", err.strip())[1])
    assert torch.load(cwd / "runs" / "r" / "checkpoint.pt", weights_only=True)["global_step"] == step >= 300
    assert main_in_process(td3, resume_command(budget)[1:], cwd, monkeypatch) == 0
    assert f"resumed from step {step} (of {budget})" in capsys.readouterr().out
    straight = tmp_path / "straight"
    straight.mkdir()
    assert main_in_process(td3, [*TINY_ARGS, "--run-name", "r", "--total-timesteps", str(budget)], straight,
                           monkeypatch) == 0
    assert csv.read_bytes() == (straight / "runs" / "r" / "evaluations.csv").read_bytes()


def test_a_second_ctrl_c_stops_at_once_and_the_messages_say_what_is_left(tmp_path, monkeypatch):
    monkeypatch.setattr(checkpoint.Stop, "requested", None)
    monkeypatch.setattr(checkpoint.Stop, "folder", run_folder.RunFolder(tmp_path))
    monkeypatch.setattr(checkpoint.Stop, "resume", None)
    with pytest.raises(KeyboardInterrupt):  # no checkpoints: nothing to wait for
        checkpoint.Stop.handle(signal.SIGINT, None)
    assert checkpoint.Stop.interrupted().endswith("the run cannot be resumed, it wrote no checkpoints "
                                                  "(--checkpoint-frequency K would have allowed it)")
    monkeypatch.setattr(checkpoint.Stop, "resume", "python aeq_td3.py --resume runs/r")
    checkpoint.Stop.handle(signal.SIGINT, None)  # the first: the loop stops after its step, with a checkpoint
    assert checkpoint.Stop.requested == signal.SIGINT
    with pytest.raises(KeyboardInterrupt):  # the second: at once
        checkpoint.Stop.handle(signal.SIGINT, None)
    assert checkpoint.Stop.interrupted() == "interrupted again, before the first checkpoint: the run cannot be resumed"
    (tmp_path / "checkpoint.pt").touch()
    assert checkpoint.Stop.interrupted() == ("interrupted again: the previous checkpoint is kept; continue with: "
                                             "python aeq_td3.py --resume runs/r")


def test_a_taken_run_name_with_a_checkpoint_points_to_resume(td3, checkpointed, tmp_path, monkeypatch, capsys):
    cwd = copy_of(checkpointed, tmp_path)
    assert main_in_process(td3, [*TINY_ARGS, "--run-name", "r"], cwd, monkeypatch) == 1
    assert one_error_line(capsys) == ("error: runs/r already exists; it holds a checkpoint at step 200: --resume "
                                      "runs/r continues it (or choose another --run-name)")


def test_track_writes_wandbs_files_inside_the_run_folder(td3, tmp_path, monkeypatch):
    """wandb.init's dir is the run folder, so --track writes wandb/ there, not beside runs/ (a stand-in wandb
    records the call)."""
    calls = []
    monkeypatch.setitem(sys.modules, "wandb", SimpleNamespace(init=lambda **kw: calls.append(kw)))
    assert main_in_process(td3, [*TINY_ARGS, "--run-name", "r", "--track"], tmp_path, monkeypatch) == 0
    assert len(calls) == 1 and Path(calls[0]["dir"]) == Path("runs/r")


# ------------------------------------------------------------------------------- never two runs in one folder

def test_a_taken_default_name_gets_a_suffix_even_when_runs_race(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(run_folder.time, "time", lambda: 1700000000.0)  # every run starts in the same second
    names, barrier = [], threading.Barrier(8)

    def start():
        barrier.wait()
        folder, lock = run_folder.RunFolder.make(None, run_folder.default_name("Pendulum-v1", "aeq_td3", 1))
        names.append(folder.name)
        lock.close()

    threads = [threading.Thread(target=start) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    base = "Pendulum-v1__aeq_td3__1__1700000000"
    assert sorted(names) == sorted([base] + [f"{base}-{k}" for k in range(2, 9)])
    assert sorted(p.name for p in (tmp_path / "runs").iterdir() if p.is_dir()) == sorted(names)


def test_two_runs_given_one_run_name_never_share_its_folder(script_name, tmp_path):
    cmd = [ROOT / f"{script_name}.py", *TINY_ARGS, "--run-name", "same"]
    if script_name == "aeq_sac":
        cmd += ["--utd-ratio", "2", "--policy-frequency", "2"]
    procs = [prestarted.popen(cmd, tmp_path, subprocess_env()) for _ in range(2)]
    results = [p.communicate(timeout=DEADLINE_S) + (p.returncode,) for p in procs]
    codes = sorted(code for _, _, code in results)
    # whichever made the folder first runs; the other stops before writing: 73 while the first holds the folder,
    # 1 once it has ended
    assert codes in ([0, 1], [0, errors.EXIT_BUSY]), results
    _, err, code = next(r for r in results if r[2] != 0)
    assert (err.strip() == "error: runs/same already exists (or choose another --run-name)" if code == 1 else
            err.strip().startswith("error: runs/same is being written by pid ")), err
    rows = (tmp_path / "runs" / "same" / "evaluations.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows] == ["global_step", "100", "200"]  # one run's rows, not two


def wait_for(condition, what, proc, timeout=DEADLINE_S):
    """Polls condition() until it holds; fails naming `what` if `proc` ends first or after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"no {what}: {proc.communicate()}")
        time.sleep(0.05)


def holds(path, proc):
    """Whether the lock file names `proc` as its holder."""
    return path.exists() and path.read_text().startswith(f"pid {proc.pid} ")


@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory):
    """A finished tiny TD3 run with a checkpoint at its last step, 200: resumes below extend it."""
    cwd = tmp_path_factory.mktemp("checkpointed")
    cmd = [ROOT / "aeq_td3.py", *TINY_ARGS, "--run-name", "r", "--checkpoint-frequency", "100"]
    proc = prestarted.run(cmd, cwd, subprocess_env(), DEADLINE_S)
    assert proc.returncode == 0, proc.stderr
    return cwd


def copy_of(checkpointed, tmp_path):
    shutil.copytree(checkpointed, tmp_path, dirs_exist_ok=True)
    return tmp_path


def resume_command(total):
    """`python aeq_td3.py --resume runs/r ...`, without the `python`."""
    return [str(ROOT / "aeq_td3.py"), "--resume", "runs/r", "--total-timesteps", str(total)]


def test_two_resumes_at_once_one_refuses_and_the_evaluations_are_one_series(checkpointed, tmp_path):
    """The first resume holds runs/r.lock for its whole life (stopped with SIGSTOP, it holds it all the same); the
    second stops before writing anything, naming the folder and the holder, exit 73."""
    cwd = copy_of(checkpointed, tmp_path)
    lock = cwd / "runs" / "r.lock"
    first = prestarted.popen(resume_command(600), cwd, subprocess_env())
    wait_for(lambda: holds(lock, first), "lock taken by the first resume", first)
    first.send_signal(signal.SIGSTOP)
    try:
        before = {p.name: p.read_bytes() for p in (cwd / "runs" / "r").iterdir() if p.is_file()}
        second = prestarted.run(resume_command(600), cwd, subprocess_env(), DEADLINE_S)
        after = {p.name: p.read_bytes() for p in (cwd / "runs" / "r").iterdir() if p.is_file()}
    finally:
        first.send_signal(signal.SIGCONT)
    assert second.returncode == errors.EXIT_BUSY == 73, second.stderr
    assert second.stderr.strip() == (f"error: runs/r is being written by pid {first.pid} on {socket.gethostname()} "
                                     "(it holds runs/r.lock): wait until it ends, or stop it, then run this again")
    assert after == before  # it wrote nothing
    out, err = first.communicate(timeout=DEADLINE_S)
    assert first.returncode == 0, err
    steps = [int(row.split(",")[0]) for row in (cwd / "runs" / "r" / "evaluations.csv").read_text().splitlines()[1:]]
    assert steps == list(range(100, 601, 100))


def test_a_holder_killed_with_sigkill_leaves_the_folder_free(td3, checkpointed, tmp_path, monkeypatch, capsys):
    """flock dies with its process: the lock file still names the dead holder, and a resume proceeds."""
    cwd = copy_of(checkpointed, tmp_path)
    holder = prestarted.popen(resume_command(300), cwd, subprocess_env())
    wait_for(lambda: holds(cwd / "runs" / "r.lock", holder), "lock taken", holder)
    holder.send_signal(signal.SIGSTOP)  # held, no further step
    holder.kill()
    holder.wait()
    assert holds(cwd / "runs" / "r.lock", holder)  # the file is left; the lock is not
    assert main_in_process(td3, resume_command(300)[1:], cwd, monkeypatch) == 0
    assert "resumed from step 200 (of 300)" in capsys.readouterr().out


def test_a_filesystem_without_file_locks_stops_a_run_in_one_line(td3, tmp_path, monkeypatch, capsys):
    """Lustre without -o flock: nothing would keep a second writer out, so the run does not start."""
    def no_locks(f, operation):
        raise OSError(errno.ENOSYS, os.strerror(errno.ENOSYS))

    monkeypatch.setattr(folder_lock.fcntl, "flock", no_locks)
    assert main_in_process(td3, [*TINY_ARGS, "--run-name", "r"], tmp_path, monkeypatch) == 1
    assert one_error_line(capsys).startswith("error: cannot lock runs/r.lock (Function not implemented): run from a "
                                             "folder whose filesystem has file locks")
    assert not (tmp_path / "runs" / "r").exists()


def test_a_lock_path_that_is_a_folder_or_cannot_be_opened_stops_a_run_in_one_line(td3, tmp_path, monkeypatch,
                                                                                   capsys):
    (tmp_path / "runs" / "r.lock").mkdir(parents=True)
    assert main_in_process(td3, [*TINY_ARGS, "--run-name", "r"], tmp_path, monkeypatch) == 1
    assert one_error_line(capsys) == ("error: the lock file runs/r.lock is a folder: remove it (it holds nothing a "
                                      "run needs)")
    (tmp_path / "runs" / "r.lock").rmdir()
    opened = open

    def not_permitted(path, *args, **kwargs):  # as a file of another user would be (root may open any)
        if str(path).endswith(".lock"):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
        return opened(path, *args, **kwargs)

    monkeypatch.setattr(folder_lock, "open", not_permitted, raising=False)
    assert main_in_process(td3, [*TINY_ARGS, "--run-name", "r"], tmp_path, monkeypatch) == 1
    assert one_error_line(capsys) == ("error: cannot open the lock file runs/r.lock (Permission denied): make it "
                                      "writable or remove it")
    assert not (tmp_path / "runs" / "r").exists()


# ------------------------------------------------------------------------------- sizes that cannot fit

# far beyond any machine's memory, each with what comes before it in a run small enough to fit
TOO_LARGE = {"--buffer-size": ["--buffer-size", "100000000000"], "--num-q": ["--num-q", "2000000"],
             "--batch-size": ["--buffer-size", "2000000", "--batch-size", "2000000", "--num-q", "1000"]}


@pytest.mark.parametrize("flag", list(TOO_LARGE))
def test_a_size_that_cannot_fit_is_refused_before_anything_is_written(algo, flag, tmp_path, monkeypatch, capsys):
    args = [*tiny(algo), *TOO_LARGE[flag]]
    assert main_in_process(algo, args, tmp_path, monkeypatch) == 1
    err = one_error_line(capsys)
    value = args[len(args) - 1 - args[::-1].index(flag) + 1]
    assert re.match(rf"error: {flag} {value}: .* needs [\d.]+ [kMGT]?B.*, more than the [\d.]+ [kMGT]?B available "
                    "on the CPU$", err), err
    assert not (tmp_path / "runs").exists()


def test_the_sizes_of_a_paper_run_fit_this_machine(algo):
    """The paper's settings (a 1e6 buffer, 10 critics, batch 256) need well under the 2 GB any test machine has."""
    args = algo.Args(env_id="Hopper-v5")
    needed = sum(size for _, _, size in memory.footprint(args, 11, 3, algo.CriticEnsemble, algo.ReplayBuffer))
    assert needed < 2e9 and needed < memory.cpu_available()
    memory.check_fits(args, "cpu", algo.CriticEnsemble, algo.ReplayBuffer)  # no refusal


def test_the_memory_available_is_the_smallest_of_the_kernel_and_the_cgroup(tmp_path):
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       24000000 kB\nMemAvailable:   20000000 kB\n")
    v2, v1 = tmp_path / "v2", tmp_path / "v1"
    (v1 / "memory").mkdir(parents=True)
    v2.mkdir()
    assert memory.cpu_available(meminfo, v2) == 20000000 * 1024  # no cgroup files: the kernel's figure
    (v2 / "memory.max").write_text("max\n")
    (v2 / "memory.current").write_text("1000\n")
    assert memory.cpu_available(meminfo, v2) == 20000000 * 1024  # "max": no limit
    (v2 / "memory.max").write_text("8000000000\n")
    assert memory.cpu_available(meminfo, v2) == 8000000000 - 1000  # the cgroup's room is smaller
    (v1 / "memory" / "memory.limit_in_bytes").write_text("4000000000\n")
    (v1 / "memory" / "memory.usage_in_bytes").write_text("3000000000\n")
    assert memory.cpu_available(meminfo, v1) == 1000000000
    assert memory.cpu_available(tmp_path / "none", tmp_path / "none") is None  # nothing known: nothing refused


# ------------------------------------------------------------------------------- status lines

def test_a_run_without_a_terminal_prints_a_status_line_at_each_evaluation(algo, tmp_path):
    # in process, stdout is a buffer, no terminal: as a sweep's log or Slurm's output is
    proc = run_main(algo, tiny(algo, "--run-name", "r"), tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = [STATUS.match(line) for line in proc.stdout.splitlines() if line.startswith("[status]")]
    assert all(lines) and [(m[1], m[2], m[3]) for m in lines] == [("100", "200", "50"), ("200", "200", "100")]
    first, last = lines
    assert float(first[4]) > 0 and first[5] != "-" and last[5] == "0:00:00"
    # the first, at the end of the random phase, says its ETA comes from that phase's speed
    assert first[6] == "at the random phase's speed: learning steps are slower" and last[6] == "learning phase"
    assert re.fullmatch(r"-?\d+\.\d at step 100", first[7]) and last[7].endswith("at step 200")


def test_status_lines_come_every_few_minutes_between_evaluations(td3, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(training_run, "STATUS_EVERY_S", 0.0)  # "every few minutes", made every step
    assert main_in_process(td3, [*TINY_ARGS, "--eval-frequency", "200"], tmp_path, monkeypatch) == 0
    steps = [int(m[1]) for m in map(STATUS.match, capsys.readouterr().out.splitlines()) if m]
    assert steps[:3] == [1, 2, 3] and steps[-1] == 200 and len(steps) >= 200
    assert console.status_line(10, 50, 2.0, "learning phase", None).endswith("ETA 0:00:20 (learning phase)  "
                                                                                 "last eval -")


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
    class FullDisk(run_folder.CsvLog):
        def write(self, rows):
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(run_folder, "CsvLog", FullDisk)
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
