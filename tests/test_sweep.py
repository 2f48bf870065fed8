"""scripts/sweep.py: the paper's grids expand to the right runs, a rerun skips / resumes / reruns by each run's folder,
a failed run stops no other, Ctrl-C leaves checkpoints, and the Slurm path writes the job array it should and
requeues a preempted run that then resumes (with fake sbatch / sacct / scontrol / srun on PATH). Every wait has a deadline."""
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import pytest

from scripts import sweep
from tests.conftest import ROOT, TINY_ARGS, subprocess_env

SWEEP = ROOT / "scripts" / "sweep.py"
# the sweep's tiny runs: TD3 (2 critics) on Hopper-v5 with TINY_ARGS' sizes, a checkpoint every 100 steps
TINY_SWEEP = ["--script", "aeq_td3.py", "--env-ids", "Hopper-v5", "--variants", "TD3", "--checkpoint-frequency", "100"]
TINY_EXTRA = [a for k, a in enumerate(TINY_ARGS)
              if not {a, TINY_ARGS[k - 1] if k else None} & {"--env-id", "--num-q"}]


def run_sweep(args, cwd, env=None, timeout=240, dry_run=False):
    if dry_run:  # before the extra flags
        k = args.index("--") if "--" in args else len(args)
        args = [*args[:k], "--dry-run", *args[k:]]
    return subprocess.run([sys.executable, str(SWEEP), *map(str, args)], cwd=cwd, env=env or subprocess_env(),
                          capture_output=True, text=True, timeout=timeout)


def grid(**kw):
    args = SimpleNamespace(table=None, fig=None, script=None, env_ids=None, variants=None, seeds=[1, 2, 3, 4, 5])
    args.__dict__.update(kw)
    runs, not_run = sweep.expand(args)
    return runs, not_run


def cells(runs):
    return {(r.env_id, r.variant) for r in runs}


def flags(run):
    return run.command(50_000, [])[2:]


def wait_until(condition, what, timeout=120, proc=None, poll=0.05):
    """Polls condition() until it holds; fails naming `what` after `timeout` seconds, or as soon as proc exits."""
    deadline = time.monotonic() + timeout
    while not condition():
        if proc is not None and proc.poll() is not None:
            out = proc.communicate()
            pytest.fail(f"the process exited ({proc.returncode}) before {what}: {out}")
        if time.monotonic() > deadline:
            if proc is not None:
                proc.kill()
                proc.wait()
            pytest.fail(f"no {what} after {timeout} s")
        time.sleep(poll)


def test_wait_until_fails_at_its_deadline():
    with pytest.raises(pytest.fail.Exception, match="no thing that never happens after 0.2 s"):
        wait_until(lambda: False, "thing that never happens", timeout=0.2)


# ---------------------------------------------------------------------------------------------------------------
# grid expansion


def test_table_1_is_the_td3_table_on_five_tasks_with_sac_at_2m_steps():
    runs, not_run = grid(table="1")
    envs = ["HalfCheetah-v5", "Ant-v5", "Walker2d-v5", "Hopper-v5", "Swimmer-v5"]
    assert cells(runs) == {(e, v) for e in envs for v in ("AEQ-TD3", "AEQ-TD3-N2", "TD3", "SAC-2M")}
    assert len(runs) == 4 * 5 * 5 and sorted({r.seed for r in runs}) == [1, 2, 3, 4, 5]
    assert "PPO" in not_run
    by_variant = {r.variant: r for r in runs}
    assert by_variant["AEQ-TD3"].script == "aeq_td3.py" and "--num-q" not in flags(by_variant["AEQ-TD3"])
    assert " --num-q 2 " in " ".join(flags(by_variant["AEQ-TD3-N2"])) + " "
    assert "--num-q 2 --q-target min" in " ".join(flags(by_variant["TD3"]))
    sac = " ".join(flags(by_variant["SAC-2M"]))
    assert by_variant["SAC-2M"].script == "aeq_sac.py"
    assert "--num-q 2 --q-target min --utd-ratio 1 --total-timesteps 2000000" in sac


def test_table_2_is_the_sac_table_on_walker2d_and_ant():
    runs, not_run = grid(table="2")
    assert cells(runs) == {(e, v) for e in ("Walker2d-v5", "Ant-v5") for v in ("AEQ-SAC", "SAC", "SAC20", "REDQ")}
    assert {r.script for r in runs} == {"aeq_sac.py"} and "TQC20" in not_run
    by_variant = {r.variant: " ".join(flags(r)) for r in runs}
    assert "--num-q 2 --q-target min --utd-ratio 1 " in by_variant["SAC"]
    assert "--total-timesteps" not in by_variant["SAC"]  # aeq_sac.py's default, 300k steps
    assert "--num-q 2 --q-target min --utd-ratio 20 " in by_variant["SAC20"]
    assert "--q-target redq --num-min 2 " in by_variant["REDQ"]
    assert "--q-target" not in by_variant["AEQ-SAC"]


def test_table_3_is_the_ablations_with_ten_critics_on_ant_and_walker2d():
    runs, _ = grid(table="3")
    targets = {"TD3-Min-10": "min", "TD3-Mean-10": "mean", "TD3-REDQ-10": "redq", "AEQ-TD3-RF": "rf",
               "AEQ-TD3-NF": "nf"}
    assert cells(runs) == {(e, v) for e in ("Ant-v5", "Walker2d-v5") for v in [*targets, "AEQ-TD3", "TD3"]}
    for run in runs:
        line = " ".join(flags(run))
        if run.variant in targets:
            assert f"--q-target {targets[run.variant]}" in line and "--num-q" not in line  # N = 10, the default
    assert all(r.script == "aeq_td3.py" for r in runs)


def test_fig_8_varies_one_beta_with_the_other_at_one_half():
    runs, _ = grid(fig="8", seeds=[1])
    assert {r.env_id for r in runs} == {"HalfCheetah-v5"}
    betas = {}
    for run in runs:
        f = flags(run)
        if "--beta-b" in f:
            betas[run.variant] = (f[f.index("--beta-b") + 1], f[f.index("--beta-s") + 1])
    values = ("0.1", "0.3", "0.5", "0.7")
    expected = {(b, "0.5") for b in values} | {("0.5", s) for s in values}
    assert set(betas.values()) | {("0.5", "0.5")} == expected  # (0.5, 0.5) is the AEQ-TD3 row itself
    assert all(v == f"AEQ-TD3-bb{b}-bs{s}" for v, (b, s) in betas.items())
    assert {"AEQ-TD3", "TD3"} <= {r.variant for r in runs}  # the figure's centre and its TD3 line


def test_a_run_folder_names_one_command_across_all_grids():
    """Grids share runs (Table 3's and Fig. 8's TD3 are Table 1's): a folder name must always mean the same flags,
    else a rerun would skip a run of another configuration as done (SAC at 300k vs 2M steps, say)."""
    seen = {}
    for key in sweep.GRIDS:
        kind, number = key.split()
        for run in grid(**{kind: number})[0]:
            assert seen.setdefault(run.name, run.command(50_000, [])) == run.command(50_000, [])
    assert {name.split("__")[1] for name in seen} == set(sweep.VARIANTS)  # every variant is in some grid


def test_with_a_table_env_ids_seeds_and_variants_narrow_the_grid():
    runs, _ = grid(table="1", env_ids=["Hopper-v5"], seeds=[7], variants=["TD3"])
    assert [r.name for r in runs] == ["Hopper-v5__TD3__7"]


@pytest.mark.parametrize("argv, message", [
    (["--table", "4"], "--table 4"),
    (["--fig", "3"], "--fig 3"),
    (["--table", "1", "--variants", "REDQ"], "not a row of table 1"),
    (["--script", "aeq_td3.py", "--env-ids", "Hopper-v5", "--variants", "AEQ-SAC"], "AEQ-SAC is a variant of aeq_sac.py"),
    (["--script", "aeq_td3.py", "--env-ids", "Hopper-v5", "--variants", "NoSuch"], "unknown variant NoSuch"),
    (["--script", "ppo.py", "--env-ids", "Hopper-v5", "--variants", "PPO"], "--script ppo.py"),
    (["--script", "aeq_td3.py", "--variants", "TD3"], "needs --variants and --env-ids"),
    (["--table", "3", "--fig", "8"], "exactly one of"),
    (["--table", "3", "--jobs", "0"], "--jobs must be positive"),
    (["--table", "3", "--jobs", "two"], "argument --jobs: invalid int value"),
    (["--table", "3", "--executor", "pbs"], "argument --executor: invalid choice"),
    (["--table", "3", "--partition", "gpu"], "--partition is for --executor slurm"),
    (["--table", "3", "--executor", "slurm", "--time", "1:2:3:4"], "--time"),
    (["--table", "3", "--", "--seed", "3"], "--seed is set by the sweep"),
    (["--table", "3", "--variants", "TD3", "--", "--num-q=3"], "--num-q is set by the variant TD3"),
])
def test_bad_input_is_a_one_line_error(tmp_path, argv, message):
    proc = run_sweep(argv, tmp_path, dry_run=True)
    assert proc.returncode == 1 and message in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("error: ") and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists()


def test_a_missing_script_is_a_one_line_error(tmp_path):
    (tmp_path / "scripts").mkdir()
    shutil.copy(SWEEP, tmp_path / "scripts" / "sweep.py")  # a checkout without aeq_td3.py beside it
    proc = subprocess.run([sys.executable, str(tmp_path / "scripts" / "sweep.py"), "--table", "3", "--dry-run"],
                          cwd=tmp_path, capture_output=True, text=True, env=subprocess_env())
    assert proc.returncode == 1 and "aeq_td3.py" in proc.stderr and "Traceback" not in proc.stderr


def test_local_runs_split_the_cores(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)))
    for jobs, threads in [(1, "8"), (3, "2"), (16, "1")]:
        env = sweep.job_env(SimpleNamespace(executor="local", jobs=jobs))
        assert env["OMP_NUM_THREADS"] == threads


@pytest.mark.parametrize("visible", ["0", None])
def test_a_local_run_sees_the_gpus_the_sweep_sees(tmp_path, monkeypatch, visible):
    """submitit's local executor sets CUDA_VISIBLE_DEVICES="" (no GPU) for every job; the sweep's runs get the
    sweep's own value back, so on a GPU machine they train on the GPU."""
    monkeypatch.chdir(tmp_path)
    if visible is None:
        monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    else:
        monkeypatch.setenv("CUDA_VISIBLE_DEVICES", visible)
    args = SimpleNamespace(executor="local", jobs=1)
    sweep.LOGS.mkdir(parents=True)
    show = [sys.executable, "-c", "import os; print('seen:', os.environ.get('CUDA_VISIBLE_DEVICES'))"]
    job = sweep.RunJob("x", show, tmp_path, sweep.LOGS / "x.log", sweep.job_env(args))
    with pytest.raises(Exception, match="without writing final.json"):  # the command is no training script
        sweep.submit_local(sweep.make_executor(args), job).result()
    assert f"seen: {visible}" in (sweep.LOGS / "x.log").read_text()


def test_slurm_time_limits_read_as_minutes():
    assert [sweep.parse_time(t) for t in ("90", "1:30", "12:00:00", "2-00", "1-01:30", "1-00:00:59")] == \
        [90, 1, 720, 2880, 1530, 1440]


# ---------------------------------------------------------------------------------------------------------------
# local sweeps of tiny real runs


def read_final(run_dir):
    return json.loads((run_dir / "final.json").read_text())


def test_a_rerun_skips_done_runs_resumes_unfinished_ones_reruns_failed_ones(tmp_path):
    runs = tmp_path / "runs"
    # seed -1 fails (the script refuses it) before it makes a folder
    first = [*TINY_SWEEP, "--seeds", "1", "2", "-1", "--jobs", "2", "--", *TINY_EXTRA]
    proc = run_sweep(first, tmp_path)
    # a failed run stops no other, and the summary shows the end of its log
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "2 done" in proc.stdout and "1 failed" in proc.stdout
    score = read_final(runs / "Hopper-v5__TD3__1")["final_score"]
    assert f"done     Hopper-v5__TD3__1  final score {score:.1f}  wall " in proc.stdout
    assert "failed: Hopper-v5__TD3__-1" in proc.stdout and "    error: --seed must lie in" in proc.stdout
    log = (runs / "sweep" / "Hopper-v5__TD3__1.log").read_text()
    assert "fresh, OMP_NUM_THREADS=1" in log  # the 2 cores split between --jobs 2

    # seed 1 unfinished (its checkpoint, no final.json); seed 2 failed before its first checkpoint (a folder
    # with logs only)
    (runs / "Hopper-v5__TD3__1" / "final.json").unlink()
    for name in ("final.json", "checkpoint.pt"):
        (runs / "Hopper-v5__TD3__2" / name).unlink()
    failed_files = sorted(p.name for p in (runs / "Hopper-v5__TD3__2").iterdir())

    again = [*TINY_SWEEP, "--seeds", "1", "2", "--jobs", "2", "--", *TINY_EXTRA, "--total-timesteps", "300"]
    dry = run_sweep(again, tmp_path, dry_run=True)
    assert "# resume: Hopper-v5__TD3__1" in dry.stdout and "--resume runs/Hopper-v5__TD3__1" in dry.stdout
    assert "# rerun, moving the failed runs/Hopper-v5__TD3__2 to runs/Hopper-v5__TD3__2.failed-1" in dry.stdout
    assert not (runs / "Hopper-v5__TD3__2.failed-1").exists()  # a dry run changes nothing

    proc = run_sweep(again, tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "2 done (1 resumed, 1 rerun after a failure), 0 already done, 0 failed" in proc.stdout
    assert "(resumed)" in next(line for line in proc.stdout.splitlines() if "Hopper-v5__TD3__1" in line)
    assert read_final(runs / "Hopper-v5__TD3__1")["global_step"] == 300  # continued to the grown budget
    assert read_final(runs / "Hopper-v5__TD3__2")["global_step"] == 300
    assert sorted(p.name for p in (runs / "Hopper-v5__TD3__2.failed-1").iterdir()) == failed_files  # kept
    assert "--resume runs/Hopper-v5__TD3__1" in (runs / "sweep" / "Hopper-v5__TD3__1.log").read_text()

    mtimes = [(runs / f"Hopper-v5__TD3__{seed}" / "final.json").stat().st_mtime for seed in (1, 2)]
    proc = run_sweep(again, tmp_path)
    assert proc.returncode == 0 and "0 done (0 resumed, 0 rerun after a failure), 2 already done" in proc.stdout
    assert [(runs / f"Hopper-v5__TD3__{seed}" / "final.json").stat().st_mtime for seed in (1, 2)] == mtimes


def test_ctrl_c_stops_the_runs_with_a_checkpoint_and_the_same_command_resumes_them(tmp_path):
    args = [*TINY_SWEEP, "--seeds", "1", "--", *TINY_EXTRA, "--total-timesteps", "100000", "--eval-frequency", "50000"]
    runs = tmp_path / "runs"
    # its own process group, as a terminal's foreground job: Ctrl-C sends SIGINT to every process in it
    proc = subprocess.Popen([sys.executable, str(SWEEP), *args], cwd=tmp_path, env=subprocess_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    wait_until(lambda: (runs / "Hopper-v5__TD3__1" / "checkpoint.pt").exists(), "first checkpoint (step 100)",
               proc=proc)
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == sweep.EXIT_REQUEUE, out + err
    assert "stopped  Hopper-v5__TD3__1" in out and "Traceback" not in err
    assert not (runs / "Hopper-v5__TD3__1" / "final.json").exists()
    assert f"=== exit {sweep.EXIT_REQUEUE}" in (runs / "sweep" / "Hopper-v5__TD3__1.log").read_text()

    dry = run_sweep(args, tmp_path, dry_run=True)
    assert "# resume: Hopper-v5__TD3__1" in dry.stdout


def test_a_run_another_sweep_is_running_is_left_alone(tmp_path):
    logs = tmp_path / "runs" / "sweep"
    logs.mkdir(parents=True)
    # a live process that looks like a local job's controller; a pid above any pid_max (no such process);
    # a live process that is no controller (the job's pid, reused)
    controller = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", "submitit.local._local"])
    try:
        for seed, pid in [(1, controller.pid), (2, 2**22 + 1), (3, os.getpid())]:
            (logs / f"Hopper-v5__TD3__{seed}.job").write_text(json.dumps(
                {"executor": "local", "job_id": str(pid), "host": os.uname().nodename}))
        proc = run_sweep([*TINY_SWEEP, "--seeds", "1", "2", "3"], tmp_path, dry_run=True)
    finally:
        controller.kill()
        controller.wait()
    assert f"# running in another sweep on this machine (pid {controller.pid}): Hopper-v5__TD3__1" in proc.stdout
    assert "# new: Hopper-v5__TD3__2" in proc.stdout and "# new: Hopper-v5__TD3__3" in proc.stdout


# ---------------------------------------------------------------------------------------------------------------
# Slurm, without a cluster

FAKE_SBATCH = """#!/bin/bash
n=$(ls "$FAKE_SLURM" | grep -c '^job')
cp "$1" "$FAKE_SLURM/job$n.sh"
echo "Submitted batch job $((1234 + n))"
"""
FAKE_SACCT = """#!/bin/bash
echo "JobID|State|NodeList"
cat "$FAKE_SLURM/states" 2>/dev/null
exit 0
"""
FAKE_SCONTROL = """#!/bin/bash
echo "$@" >> "$FAKE_SLURM/scontrol"
"""


@pytest.fixture
def fake_slurm(tmp_path):
    bin_dir, record = tmp_path / "bin", tmp_path / "slurm"
    bin_dir.mkdir()
    record.mkdir()
    for name, text in [("sbatch", FAKE_SBATCH), ("sacct", FAKE_SACCT), ("scontrol", FAKE_SCONTROL),
                       ("srun", "#!/bin/bash\nexit 0\n"), ("squeue", "#!/bin/bash\nexit 0\n")]:
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    env = subprocess_env()
    env["PATH"] = f"{bin_dir}{os.pathsep}{env['PATH']}"
    env["FAKE_SLURM"] = str(record)
    return env, record


SLURM_ARGS = ["--executor", "slurm", "--partition", "gpu", "--time", "4:00:00", "--gpus-per-run", "1",
              "--array-parallelism", "2", "--no-wait"]


def test_slurm_submits_one_job_array_with_the_resources_and_commands(tmp_path, fake_slurm):
    env, record = fake_slurm
    proc = run_sweep([*TINY_SWEEP, "--seeds", "1", "2", "3", *SLURM_ARGS, "--cpus-per-run", "3", "--",
                      *TINY_EXTRA], tmp_path, env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "submitted Slurm job array 1234 (3 runs)" in proc.stdout
    script = (record / "job0.sh").read_text()
    assert not (record / "job1.sh").exists()  # one sbatch call for all the runs
    for line in ["#SBATCH --array=0-2%2", "#SBATCH --partition=gpu", "#SBATCH --time=240",
                 "#SBATCH --cpus-per-task=3", "#SBATCH --gpus-per-node=1", "#SBATCH --requeue"]:
        assert line in script.splitlines()
    assert "#SBATCH --signal=USR2@" in script and "submitit.core._submit" in script

    folder = tmp_path / "runs" / "sweep" / "submitit"
    for k, seed in enumerate((1, 2, 3)):
        with open(folder / f"1234_{k}_submitted.pkl", "rb") as f:
            job = pickle.load(f).function
        name = f"Hopper-v5__TD3__{seed}"
        assert job.name == name and job.env["OMP_NUM_THREADS"] == "3"
        assert job.command == [sys.executable, str(ROOT / "aeq_td3.py"), "--run-name", name, "--exp-name", "TD3",
                               "--env-id", "Hopper-v5", "--seed", str(seed), "--num-q", "2", "--q-target", "min",
                               "--checkpoint-frequency", "100", *TINY_EXTRA]

    # the same sweep again: queued or running jobs are left alone, a failed one is submitted again
    (record / "states").write_text("1234_0|RUNNING|node1\n1234_1|PENDING|\n1234_2|FAILED|node2\n")
    again = run_sweep([*TINY_SWEEP, "--seeds", "1", "2", "3", *SLURM_ARGS, "--cpus-per-run", "3", "--",
                       *TINY_EXTRA], tmp_path, env)
    assert "left alone: Hopper-v5__TD3__1 (running on Slurm (job 1234_0))" in again.stdout
    assert "left alone: Hopper-v5__TD3__2 (pending on Slurm (job 1234_1))" in again.stdout
    assert "submitted Slurm job array 1235 (1 runs)" in again.stdout
    assert "--array" not in (record / "job1.sh").read_text()  # one run: a plain job


def test_a_preempted_slurm_job_requeues_and_resumes_and_the_sweep_follows_it(tmp_path, fake_slurm):
    """Plays Slurm's part by hand: runs the array's tasks as Slurm would, sends task 0 submitit's timeout /
    preemption signal while its script trains, then runs the requeued task; the sweep follows both to the end."""
    env, record = fake_slurm
    args = [*TINY_SWEEP, "--seeds", "1", "2", *[a for a in SLURM_ARGS if a != "--no-wait"], "--",
            *TINY_EXTRA, "--total-timesteps", "400"]
    follower = subprocess.Popen([sys.executable, str(SWEEP), *args], cwd=tmp_path, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    folder = tmp_path / "runs" / "sweep" / "submitit"
    wait_until(lambda: (folder / "1234_1_submitted.pkl").exists(), "submitted job array", proc=follower)
    task = dict(env, SUBMITIT_EXECUTOR="slurm", SLURM_ARRAY_JOB_ID="1234", SLURM_PROCID="0", SLURM_NTASKS="1",
                SLURM_LOCALID="0", SLURM_NODEID="0")
    command = [sys.executable, "-u", "-m", "submitit.core._submit", str(folder)]
    task0 = dict(task, SLURM_JOB_ID="1236", SLURM_ARRAY_TASK_ID="0")
    run_dir = tmp_path / "runs" / "Hopper-v5__TD3__1"
    job = subprocess.Popen(command, cwd=tmp_path, env=task0, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
    wait_until(lambda: (run_dir / "checkpoint.pt").exists(), "checkpoint at step 100 of 400", proc=job)
    job.send_signal(signal.SIGUSR2)  # what Slurm sends --signal's seconds before the time limit
    out, _ = job.communicate(timeout=120)
    assert "requeue 1234_0" in (record / "scontrol").read_text(), out
    log = tmp_path / "runs" / "sweep" / "Hopper-v5__TD3__1.log"
    assert f"=== exit {sweep.EXIT_REQUEUE}" in log.read_text()  # the script wrote its checkpoint on SIGTERM
    assert not (run_dir / "final.json").exists()

    for k in (0, 1):  # the requeued task 0, and task 1
        ran = subprocess.run(command, cwd=tmp_path, env=dict(task, SLURM_JOB_ID=str(1236 + k),
                                                           SLURM_ARRAY_TASK_ID=str(k)),
                             capture_output=True, text=True, timeout=180)
        assert ran.returncode == 0, ran.stdout + ran.stderr
    assert "resume, OMP_NUM_THREADS=1" in log.read_text() and "--resume runs/Hopper-v5__TD3__1" in log.read_text()
    assert read_final(run_dir)["global_step"] == 400
    out, err = follower.communicate(timeout=120)
    assert follower.returncode == 0, out + err
    assert "done     Hopper-v5__TD3__1  final score" in out and "(resumed)" in out
    assert "done     Hopper-v5__TD3__2  final score" in out
    assert "2 done (1 resumed, 0 rerun after a failure)" in out
