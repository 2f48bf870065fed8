"""scripts/sweep.py: the paper's grids expand to the right runs; each existing run folder is compared with the
planned command (done / extend / resume / mismatched, FREE_ON_RESUME flags no mismatch); the extra flags after --
are checked against every script before anything starts; the failure policy (a diverged run is left alone, a
run that keeps failing is given up after 3 attempts, a full disk stops the launches); the [status] lines of
running runs show; a failed run stops no other, Ctrl-C leaves checkpoints, and the Slurm path writes the job
array it should, requeues a preempted run that then resumes, and refuses to go on when sacct fails (with fake
sbatch / sacct / scontrol / srun on PATH). Every wait has a deadline."""
import dataclasses
import errno
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

import prestarted
from aeq_repro import execute, grid as grid_module, jobs, ledger, live, plan, sweep_cli, sweep_files
from aeq_repro.ledger import Outcome
from aeq_utils import folder_lock, run_folder
from aeq_utils.errors import EXIT_DISK_FULL, EXIT_REQUEUE
from aeq_utils.flags import FREE_ON_RESUME
from tests.conftest import ROOT, TINY_ARGS, subprocess_env, with_default_sigint

SWEEP = ROOT / "scripts" / "sweep.py"
MEASURE_STEP_TIMES = execute.estimate.step_times  # the real one, for the test of the measurement itself


@pytest.fixture(autouse=True)
def quick_estimates(monkeypatch):
    """A dry run measures each configuration for about a second (aeq_repro/estimate.py): in process, the dry
    runs here take fixed step times instead, as the tests of the estimate do; one test measures for real."""
    monkeypatch.setattr(execute.estimate, "step_times", lambda planned, threads: (1e-4, 1e-2))
# the sweep's tiny runs: TD3 (2 critics) on Hopper-v5 with TINY_ARGS' sizes, a checkpoint every 100 steps
TINY_SWEEP = ["--script", "aeq_td3.py", "--env-ids", "Hopper-v5", "--variants", "TD3", "--checkpoint-frequency", "100"]
SMALL = ["--learning-starts", "100", "--eval-frequency", "100"]  # what a budget of a few hundred steps needs
TINY_EXTRA = [a for k, a in enumerate(TINY_ARGS)
              if not {a, TINY_ARGS[k - 1] if k else None} & {"--env-id", "--num-q"}]


def run_sweep(args, cwd, env=None, timeout=240, dry_run=False):
    if dry_run:  # before the extra flags
        k = args.index("--") if "--" in args else len(args)
        args = [*args[:k], "--dry-run", *args[k:]]
    return prestarted.run([SWEEP, *args], cwd, env or subprocess_env(), timeout)


def grid(**kw):
    return grid_module.expand(**kw)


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
    for key in grid_module.GRIDS:
        kind, number = key.split()
        for run in grid(**{kind: number})[0]:
            assert seen.setdefault(run.name, run.command(50_000, [])) == run.command(50_000, [])
    assert {name.split("__")[1] for name in seen} == set(grid_module.VARIANTS)  # every variant is in some grid


def test_with_a_table_env_ids_seeds_and_variants_narrow_the_grid():
    runs, _ = grid(table="1", env_ids=["Hopper-v5"], seeds=[7], variants=["TD3"])
    assert [r.name for r in runs] == ["Hopper-v5__TD3__7"]


@pytest.mark.parametrize("argv, code, message", [
    (["--table", "4"], 1, "--table 4"),
    (["--fig", "3"], 1, "--fig 3"),
    (["--table", "1", "--variants", "REDQ"], 1, "not a row of table 1"),
    (["--script", "aeq_td3.py", "--env-ids", "Hopper-v5", "--variants", "AEQ-SAC"], 1,
     "AEQ-SAC is a variant of aeq_sac.py"),
    (["--script", "aeq_td3.py", "--env-ids", "Hopper-v5", "--variants", "NoSuch"], 1, "unknown variant NoSuch"),
    (["--script", "ppo.py", "--env-ids", "Hopper-v5", "--variants", "PPO"], 1, "--script ppo.py"),
    (["--script", "aeq_td3.py", "--variants", "TD3"], 1, "needs --variants and --env-ids"),
    (["--table", "3", "--fig", "8"], 1, "exactly one of"),
    (["--table", "3", "--jobs", "0"], 1, "--jobs must be positive"),
    (["--table", "3", "--jobs", "two"], 2, "--jobs"),  # tyro's message, in one line
    (["--table", "3", "--executor", "pbs"], 2, "--executor"),
    (["--table", "3", "--slurm.partition", "gpu"], 1, "--slurm.partition is for --executor slurm"),
    (["--table", "3", "--executor", "slurm", "--slurm.timeout-min", "0"], 1, "--slurm.timeout-min must be positive"),
    (["--table", "3", "--", "--seed", "3"], 1, "--seed is set by the sweep"),
    (["--table", "3", "--variants", "TD3", "--", "--num-q=3"], 1, "--num-q is set by the variant TD3"),
])
def test_bad_input_is_a_one_line_error(tmp_path, monkeypatch, capsys, argv, code, message):
    monkeypatch.chdir(tmp_path)
    k = argv.index("--") if "--" in argv else len(argv)
    got, out, err = sweep_main([*argv[:k], "--dry-run", *argv[k:]], capsys)
    assert got == code and message in err and "Traceback" not in err, (got, err)
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists()


def test_a_missing_script_is_a_one_line_error(tmp_path):
    (tmp_path / "scripts").mkdir()
    shutil.copy(SWEEP, tmp_path / "scripts" / "sweep.py")  # a checkout without aeq_td3.py or aeq_utils/
    command = [sys.executable, str(tmp_path / "scripts" / "sweep.py"), "--table", "3", "--dry-run"]
    proc = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, env=subprocess_env())
    assert proc.returncode == 1 and "aeq_repro" in proc.stderr and "Traceback" not in proc.stderr
    for package in ("aeq_utils", "aeq_repro"):  # only the script missing
        shutil.copytree(ROOT / package, tmp_path / package)
    proc = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, env=subprocess_env())
    assert proc.returncode == 1 and "aeq_td3.py" in proc.stderr and "Traceback" not in proc.stderr


def test_local_runs_split_the_cores(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)))
    for n, threads in [(1, "8"), (3, "2"), (16, "1")]:
        env = jobs.job_env(SimpleNamespace(executor="local", jobs=n))
        assert env["OMP_NUM_THREADS"] == threads


@pytest.mark.parametrize("visible", ["0", pytest.param(None, marks=pytest.mark.slow)])
def test_a_local_run_sees_the_gpus_the_sweep_sees(tmp_path, monkeypatch, visible):
    """submitit's local executor sets CUDA_VISIBLE_DEVICES="" (no GPU) for every job; the sweep's runs get the
    sweep's own value back, so on a GPU machine they train on the GPU."""
    monkeypatch.chdir(tmp_path)
    if visible is None:
        monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    else:
        monkeypatch.setenv("CUDA_VISIBLE_DEVICES", visible)
    args = SimpleNamespace(executor="local", jobs=1)
    sweep_files.FOLDER.mkdir(parents=True)
    show = [sys.executable, "-c", "import os; print('seen:', os.environ.get('CUDA_VISIBLE_DEVICES'))"]
    job = jobs.RunJob(grid_module.GridRun("x", "TD3", 1), show, tmp_path, sweep_files.FOLDER / "x.log", jobs.job_env(args),
                      plan.script_module("aeq_td3.py").Args())
    attempt = jobs.make_executor(args).submit(job).result()
    assert attempt.outcome is Outcome.CRASHED and attempt.exit == 0  # no training script: no final.json
    assert f"seen: {visible}" in (sweep_files.FOLDER / "x.log").read_text()


def test_wait_until_fails_at_its_deadline():
    with pytest.raises(pytest.fail.Exception, match="no thing that never happens after 0.2 s"):
        wait_until(lambda: False, "thing that never happens", timeout=0.2)


# ---------------------------------------------------------------------------------------------------------------
# extra flags after --: checked against every script of the grid before anything starts


def sweep_main(argv, capsys):
    """sweep.main in this process: (exit code, stdout, stderr)."""
    try:
        sweep_cli.main([str(a) for a in argv])
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("argv, message", [
    # the example: without this check every run started, and each died of tyro's "Unrecognized options"
    (["--table", "1", "--", *SMALL, "--total-timesteps", "3000", "--dry-run"],
     "--dry-run after --: aeq_td3.py has no such flag (a flag of the sweep: put it before --)"),
    # Table 1 mixes the scripts: a TD3 flag stops it, naming the script that lacks it
    (["--table", "1", "--", "--policy-noise", "0.3"], "--policy-noise after --: aeq_sac.py has no such flag"),
    (["--table", "1", "--", "--alpha=0.1"], "--alpha after --: aeq_td3.py has no such flag"),
    (["--table", "2", "--", *SMALL, "--total-timesteps", "abc"],
     "the flags after -- do not parse for aeq_sac.py (AEQ-SAC): Error parsing --total-timesteps"),
    (["--table", "3", "--", "--q-target", "max"], "is set by the variant"),  # exit 1: the grid's own flag
])
def test_a_bad_extra_flag_stops_the_sweep_before_any_run_starts(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)
    code, out, err = sweep_main(argv, capsys)  # not a dry run: nothing may start
    assert code == (1 if "variant" in message else 2) and message in err, (code, out, err)
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert out == "" and not (tmp_path / "runs").exists()


def test_extra_flags_every_script_takes_pass(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, out, err = sweep_main(["--table", "1", "--seeds", "1", "--dry-run", "--", *SMALL, "--total-timesteps", "3000",
                                 "--save-model", "--track-indices", "0", "5"], capsys)
    assert code == 0 and "# 20 runs: 0 done, 0 to extend, 0 to resume, 20 new," in out, err
    assert "--total-timesteps 3000 --save-model --track-indices 0 5" in out


# ---------------------------------------------------------------------------------------------------------------
# each run's state from its folder, compared with the planned command (hand-written folders, in this process)

TD3_ARGS = ["--script", "aeq_td3.py", "--env-ids", "Hopper-v5", "--variants", "TD3", "--seeds", "1"]
NAME = "Hopper-v5__TD3__1"


def plan_of(argv, dry_run=True):
    argv = [str(a) for a in argv]
    if dry_run:
        argv.insert(argv.index("--") if "--" in argv else len(argv), "--dry-run")
    locks = live.Locks()
    try:
        return {e.run.name: e for e in sweep_cli.prepare(argv, locks)[2]}
    finally:
        locks.release()


def write_folder(argv, final=None, checkpoint=None, **changes):
    """runs/NAME as the run planned by argv would have left it, with `changes` to its args.json: final.json at
    step `final`, checkpoint.pt (a dict with global_step, as the scripts write) at step `checkpoint`."""
    import torch

    entry = next(iter(plan_of(argv).values()))
    run = entry.run
    saved = {**json.loads(json.dumps(dataclasses.asdict(entry.planned))), "resume": None, **changes}
    folder = run_folder.RUNS / run.name
    folder.mkdir(parents=True)
    (folder / "args.json").write_text(json.dumps({"script": Path(run.script).stem, "args": saved}))
    (folder / "evaluations.csv").write_text("global_step,return_mean,return_std,length_mean\n100,1.0,0.0,10\n")
    if final is not None:
        (folder / "final.json").write_text(json.dumps({"final_score": 12.5, "global_step": final, "wall_time_s": 1}))
    if checkpoint is not None:
        torch.save({"script": Path(run.script).stem, "global_step": checkpoint, "args": saved}, folder / "checkpoint.pt")
    return folder


def test_a_finished_run_with_the_planned_flags_is_done(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_folder([*TD3_ARGS, "--", *SMALL, "--total-timesteps", "400"], final=400, checkpoint=400)
    entry = plan_of([*TD3_ARGS, "--", *SMALL, "--total-timesteps", "400"])[NAME]
    assert (str(entry.state), entry.note) == ("done", "final score 12.5 at step 400")


def test_a_larger_budget_extends_a_finished_run_through_resume(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_folder([*TD3_ARGS, "--", *SMALL, "--total-timesteps", "200"], final=200, checkpoint=200)
    entry = plan_of([*TD3_ARGS, "--", *SMALL, "--total-timesteps", "400"])[NAME]
    assert (str(entry.state), entry.note, entry.planned.total_timesteps) == ("extend", "from 200 to 400 steps", 400)
    assert entry.command[-4:] == ["--total-timesteps", "400", "--resume", f"runs/{NAME}"]


def test_the_scripts_default_budget_is_given_explicitly_on_resume(tmp_path, monkeypatch):
    """A run made with -- --total-timesteps 100000, swept again without it: the plan is the script's default
    (2M steps), which --resume would not apply if the command left the flag out (absent flags keep the run's)."""
    monkeypatch.chdir(tmp_path)
    write_folder([*TD3_ARGS, "--", "--total-timesteps", "100000"], final=100000, checkpoint=100000)
    entry = plan_of(TD3_ARGS)[NAME]
    assert (str(entry.state), entry.note) == ("extend", "from 100000 to 2000000 steps")
    assert entry.command[-4:] == ["--total-timesteps", "2000000", "--resume", f"runs/{NAME}"]


def test_an_unfinished_run_resumes_at_its_checkpoints_step(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_folder([*TD3_ARGS, "--", *SMALL, "--total-timesteps", "400"], checkpoint=300)
    entry = plan_of([*TD3_ARGS, "--", *SMALL, "--total-timesteps", "400"])[NAME]
    assert (str(entry.state), entry.note) == ("resume", "at step 300 of 400")


@pytest.mark.parametrize("run_flags, changes, sweep_flags, named", [
    ([], {"num_q": 3}, [], "--num-q 3 in the run, 2 planned"),  # a TD3 run folder with 3 critics
    # the example: a run without the bias measurement, swept with it
    ([], {}, ["--", "--bias-eval-frequency", "50000"], "--bias-eval-frequency 0 in the run, 50000 planned"),
    (["--", *SMALL, "--total-timesteps", "400"], {}, ["--", *SMALL, "--total-timesteps", "200"],
     "--total-timesteps 400 in the run, 200 planned (a run's budget only grows)"),
])
def test_a_run_with_other_flags_is_mismatched_and_left_alone(tmp_path, monkeypatch, capsys, run_flags, changes,
                                                            sweep_flags, named):
    monkeypatch.chdir(tmp_path)
    argv = [*TD3_ARGS, *sweep_flags]
    folder = write_folder([*TD3_ARGS, *run_flags], final=400, checkpoint=400, **changes)
    entry = plan_of(argv)[NAME]
    assert str(entry.state) == "mismatched" and named in entry.note and "--rerun-mismatched" in entry.note, entry.note
    code, out, _ = sweep_main(argv, capsys)  # for real: it starts nothing, and says why
    assert code == 0 and f"left alone: {NAME} (mismatched: {named}" in out
    assert "0 done now" in out and "left alone: 1 mismatched" in out
    assert not (sweep_files.FOLDER / f"{NAME}.log").exists() and folder.exists()

    entry = plan_of([*argv[:len(TD3_ARGS)], "--rerun-mismatched", *argv[len(TD3_ARGS):]])[NAME]
    assert str(entry.state) == "rerun" and f"moving runs/{NAME} to runs/{NAME}.mismatched-1" in entry.note
    jobs.make_job(entry, 100, [], {}).start_over()  # what the run's job does first
    assert not folder.exists() and Path(f"runs/{NAME}.mismatched-1/args.json").exists()


def test_a_changed_checkpoint_frequency_is_no_mismatch(tmp_path, monkeypatch):
    """--checkpoint-frequency is one of FREE_ON_RESUME: the run resumes with the sweep's value (the scripts
    accept it on --resume; this checks the sweep's plan, not the script)."""
    monkeypatch.chdir(tmp_path)
    write_folder([*TD3_ARGS, "--checkpoint-frequency", "50", "--", *SMALL, "--total-timesteps", "400"], checkpoint=100)
    entry = plan_of([*TD3_ARGS, "--checkpoint-frequency", "100", "--", *SMALL, "--total-timesteps", "400"])[NAME]
    assert (str(entry.state), entry.note) == ("resume", "at step 100 of 400, with --checkpoint-frequency 100 (was 50)")
    assert "--checkpoint-frequency" in entry.command
    assert entry.command[entry.command.index("--checkpoint-frequency") + 1] == "100"
    assert entry.command[-2:] == ["--resume", f"runs/{NAME}"]


@pytest.mark.parametrize("field, value", [("save_model", True), ("track", True), ("wandb_project_name", "other"),
                                          ("wandb_entity", "team"), ("checkpoint_frequency", 7)])
def test_the_flags_free_on_resume_never_mismatch(tmp_path, monkeypatch, field, value):
    assert field in FREE_ON_RESUME
    monkeypatch.chdir(tmp_path)
    write_folder(TD3_ARGS, final=2_000_000, checkpoint=2_000_000, **{field: value})
    assert str(plan_of(TD3_ARGS)[NAME].state) == "done"


def test_tuples_read_back_from_json_as_lists_match(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = [*TD3_ARGS, "--", "--track-indices", "0", "5"]
    folder = write_folder(argv, final=2_000_000, checkpoint=2_000_000)
    assert json.loads((folder / "args.json").read_text())["args"]["track_indices"] == [0, 5]
    assert str(plan_of(argv)[NAME].state) == "done"
    assert "--track-indices 0 5 in the run, (none) planned" in plan_of(TD3_ARGS)[NAME].note


def test_a_finished_run_without_a_checkpoint_cannot_be_extended(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_folder([*TD3_ARGS, "--", *SMALL, "--total-timesteps", "200"], final=200)
    entry = plan_of([*TD3_ARGS, "--", *SMALL, "--total-timesteps", "400"])[NAME]
    assert str(entry.state) == "mismatched" and "no checkpoint.pt to extend it from" in entry.note


def test_a_folder_whose_args_json_lacks_a_new_field_takes_its_default(tmp_path, monkeypatch):
    """As the script's own --resume does (aeq_utils.flags.saved_args): a run made before a field existed."""
    monkeypatch.chdir(tmp_path)
    folder = write_folder(TD3_ARGS, checkpoint=100)
    saved = json.loads((folder / "args.json").read_text())
    del saved["args"]["bias_eval_states"]
    (folder / "args.json").write_text(json.dumps(saved))
    assert str(plan_of(TD3_ARGS)[NAME].state) == "resume"


def test_a_folder_without_args_json_is_no_run_to_trust(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    folder = write_folder(TD3_ARGS, checkpoint=100)
    (folder / "args.json").unlink()
    entry = plan_of(TD3_ARGS)[NAME]
    assert str(entry.state) == "mismatched" and "no args.json" in entry.note


def test_the_sweep_and_the_report_judge_a_folder_finished_alike(tmp_path, monkeypatch):
    """One rule (RunFolder.finished): final.json at the budget in args.json. The sweep's done is the report's
    counted, for each way a folder can end."""
    from aeq_repro.report_runs import read_run

    monkeypatch.chdir(tmp_path)
    folder = write_folder(TD3_ARGS, checkpoint=2_000_000)
    final = folder / "final.json"
    cases = {"final.json at the budget": json.dumps({"final_score": 1.0, "global_step": 2_000_000, "wall_time_s": 1}),
             "final.json short of the budget": json.dumps({"final_score": 1.0, "global_step": 1000, "wall_time_s": 1}),
             "final.json unreadable": "{cut short", "no final.json": None}
    judged = {}
    for case, text in cases.items():
        final.unlink(missing_ok=True)
        if text is not None:
            final.write_text(text)
        judged[case] = (plan_of(TD3_ARGS)[NAME].state is plan.State.DONE, read_run(run_folder.RunFolder(folder), False).finished)
    assert judged == {"final.json at the budget": (True, True), "final.json short of the budget": (False, False),
                      "final.json unreadable": (False, False), "no final.json": (False, False)}


def test_a_sweeps_job_beside_a_hand_started_resume_of_its_run_leaves_it_alone(tmp_path, monkeypatch, capsys):
    """A resume started by hand holds the run's folder (stopped with SIGSTOP, it holds it all the same): the
    sweep's job finds it busy, runs nothing, records "busy", which counts toward no failure streak, and the
    sweep exits 75 (rerun it later). The first sweep's own run shows that a job hands its lock to its script."""
    monkeypatch.chdir(tmp_path)
    first = [*TINY_SWEEP, "--seeds", "1", "--", *TINY_EXTRA]
    code, out, err = sweep_main(first, capsys)
    assert code == 0 and "1 done now" in out, out + err  # the job's script took over the job's lock
    by_hand = prestarted.popen([ROOT / "aeq_td3.py", "--resume", f"runs/{NAME}", "--total-timesteps", "400"],
                               tmp_path, subprocess_env())
    lock = tmp_path / "runs" / f"{NAME}.lock"
    wait_until(lambda: lock.read_text().startswith(f"pid {by_hand.pid} "), "lock taken by the resume", proc=by_hand)
    by_hand.send_signal(signal.SIGSTOP)
    try:
        code, out, err = sweep_main([*first, "--total-timesteps", "400"], capsys)
    finally:
        by_hand.send_signal(signal.SIGCONT)
    assert code == EXIT_REQUEUE, out + err
    assert f"busy     {NAME}  not run: runs/{NAME} is being written by pid {by_hand.pid} on " in out, out
    assert "0 failed, 0 diverged, 0 out of disk space, 1 busy" in out
    history, open_ = ledger.read(NAME)
    assert not open_ and history[-1].outcome is Outcome.BUSY and ledger.failure_streak(history) == 0
    assert by_hand.communicate(timeout=240) and by_hand.returncode == 0
    assert str(plan_of([*first, "--total-timesteps", "400"])[NAME].state) == "done"  # the resume finished it


# ---------------------------------------------------------------------------------------------------------------
# the failure policy


@pytest.mark.parametrize("code, message, finished, stopped, outcome", [
    (0, "final score (mean of the last 2 evaluations, steps 100 to 200): 3.00", True, False, Outcome.DONE),
    (0, "evaluation return: first ...", False, False, Outcome.CRASHED),  # exit 0 but no final.json at its budget
    (65, "error: training diverged by step 150: a critic or actor loss is NaN or inf", False, False,
     Outcome.DIVERGED),
    (73, "error: runs/x is being written by pid 12 on h (it holds runs/x.lock): ...", False, False, Outcome.BUSY),
    (74, "error: cannot write runs/x/checkpoint.pt: no space left on device", False, False, Outcome.DISK_FULL),
    (75, "preempted (SIGTERM) after step 300: checkpoint written; continue with: ...", False, False, Outcome.STOPPED),
    (75, "preempted (SIGTERM) after step 300: checkpoint written; continue with: ...", False, True, Outcome.STOPPED),
    (143, "terminated (SIGTERM) after step 30, no checkpoint", False, False, Outcome.TERMINATED),
    (143, "terminated (SIGTERM) after step 30, no checkpoint", False, True, Outcome.INTERRUPTED),  # the sweep's stop
    (130, "interrupted (Ctrl-C) after step 300: checkpoint written; continue with: ...", False, False,
     Outcome.INTERRUPTED),
    (-9, "killed by SIGKILL", False, False, Outcome.KILLED),
    (-9, "killed by SIGKILL", False, True, Outcome.INTERRUPTED),
    (1, "error: --seed must lie in [0, 4294967195], got -1", False, False, Outcome.REFUSED),
    (1, "RuntimeError: CUDA error: an illegal memory access was encountered", False, False, Outcome.CRASHED),
])
def test_each_exit_of_a_script_has_one_outcome(code, message, finished, stopped, outcome):
    """By the exit code alone, and exit 1 by whether the script's last line is one of its error lines."""
    assert ledger.outcome(code, message, finished, stopped) is outcome


def write_history(name, *entries, open_attempt=None):
    sweep_files.SweepFiles(name).attempts.unlink(missing_ok=True)
    for kind, start, end in entries:
        ledger.end(name, ledger.begin(name, "resume", start, "job"), Outcome(kind), 1, end, f"error: {kind} here")
    if open_attempt is not None:
        ledger.begin(name, "resume", open_attempt["start_step"], "job")


def test_a_run_failing_without_progress_is_left_alone_after_three_attempts(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_folder(TD3_ARGS, checkpoint=100)
    write_history(NAME, ("crashed", 100, 100), ("killed", 100, 100))
    entry = plan_of(TD3_ARGS)[NAME]
    assert str(entry.state) == "resume" and "(failed 2 times without progress" in entry.note

    # progress (an attempt that got past its start step) ends a streak; a full disk neither counts nor ends one
    write_history(NAME, ("crashed", 0, 0), ("crashed", 0, 0), ("crashed", 0, 100), ("refused", 100, 100),
                  ("disk full", 100, 100), ("crashed", 100, 100))
    assert str(plan_of(TD3_ARGS)[NAME].state) == "resume"

    write_history(NAME, ("crashed", 100, 100), ("refused", 100, 100), ("disk full", 100, 100), ("crashed", 100, 100))
    entry = plan_of(TD3_ARGS)[NAME]
    assert str(entry.state) == "failed 3 times" and entry.note.startswith("failed 3 times, the last: crashed (exit 1)")
    assert "--rerun-failed" in entry.note

    entry = plan_of([*TD3_ARGS, "--rerun-failed"])[NAME]
    assert str(entry.state) == "rerun" and entry.move_aside == "failed" and f"runs/{NAME}.failed-1" in entry.note
    jobs.make_job(entry, 100, [], {}).start_over()
    assert not (run_folder.RUNS / NAME).exists() and str(plan_of(TD3_ARGS)[NAME].state) == "new"  # record starts over


def test_a_finished_run_is_done_whatever_its_record_says(tmp_path, monkeypatch):
    """Resumed by hand after it diverged, say: the folder says done."""
    monkeypatch.chdir(tmp_path)
    write_folder(TD3_ARGS, final=2_000_000, checkpoint=2_000_000)
    write_history(NAME, ("diverged", 100, 100))
    assert str(plan_of(TD3_ARGS)[NAME].state) == "done"
    (run_folder.RUNS / NAME / "final.json").unlink()
    assert str(plan_of(TD3_ARGS)[NAME].state) == "diverged"


def test_a_record_of_the_commits_that_named_an_outcome_outcome_reads_back(tmp_path, monkeypatch):
    """d43df62 to b91c6c3 wrote an ended attempt's outcome under "outcome", every other commit under "kind"."""
    monkeypatch.chdir(tmp_path)
    sweep_files.FOLDER.mkdir(parents=True)
    sweep_files.SweepFiles(NAME).attempts.write_text("".join(json.dumps(e) + "\n" for e in (
        {"event": "begin", "attempt": "a", "how": "new", "start_step": 0},
        {"event": "end", "attempt": "a", "outcome": "crashed", "exit": 1, "end_step": 0},
        {"event": "begin", "attempt": "b", "how": "resume", "start_step": 0},
        {"event": "end", "attempt": "b", "kind": "stopped", "exit": 75, "end_step": 100})))
    history, open_ = ledger.read(NAME)
    assert not open_ and [a.outcome for a in history] == [Outcome.CRASHED, Outcome.STOPPED]


def test_an_attempt_that_never_reported_counts_as_a_failure(tmp_path, monkeypatch):
    """Its job or sweep was killed (SIGKILL, a node lost) before the attempt could be recorded."""
    monkeypatch.chdir(tmp_path)
    write_folder(TD3_ARGS, checkpoint=100)
    write_history(NAME, ("crashed", 100, 100), ("crashed", 100, 100), open_attempt={"start_step": 100})
    entry = plan_of(TD3_ARGS)[NAME]
    assert str(entry.state) == "failed 3 times" and "lost" in entry.note
    assert ledger.read(NAME)[1]  # a dry run writes nothing: still open
    plan_of(TD3_ARGS, dry_run=False)
    history, open_ = ledger.read(NAME)
    assert not open_ and history[-1].outcome is Outcome.LOST


@pytest.mark.slow
def test_a_diverged_run_is_not_retried_by_later_sweeps(tmp_path, monkeypatch, capsys):
    """A real tiny run with a learning rate that makes its losses NaN by step 100, after its checkpoint there:
    the next sweep would resume it (and it would diverge again) at every call."""
    monkeypatch.chdir(tmp_path)
    args = [*TINY_SWEEP, "--seeds", "1", "--", *TINY_EXTRA, "--learning-rate", "1e30"]
    code, out, err = sweep_main(args, capsys)
    assert code == 1, out + err
    assert ("diverged Hopper-v5__TD3__1  diverged (exit 65): error: training diverged by step 100: a critic or actor "
            "loss is NaN or inf") in out and "later sweeps leave it alone (--rerun-failed)" in out
    assert "1 diverged, 0 out of disk space" in out
    assert (tmp_path / "runs" / "Hopper-v5__TD3__1" / "checkpoint.pt").exists()  # resumable, but not resumed

    code, again, err = sweep_main(args, capsys)
    assert code == 0, again + err
    assert ("left alone: Hopper-v5__TD3__1 (diverged: diverged (exit 65): error: training diverged by step 100"
            in again) and "; left alone (--rerun-failed starts it again from step 0))" in again
    assert "0 done now" in again and "1 diverged before" in again
    log = (tmp_path / "runs" / "sweep" / "Hopper-v5__TD3__1.log").read_text()
    assert log.count("=== exit") == 1  # started once

    entry = plan_of([*TINY_SWEEP, "--seeds", "1", "--rerun-failed", "--", *TINY_EXTRA, "--learning-rate", "1e30"])
    note = entry["Hopper-v5__TD3__1"].note
    assert note.startswith("--rerun-failed after it diverged (exit 65): error: training diverged by step 100")
    assert note.endswith(", moving runs/Hopper-v5__TD3__1 to runs/Hopper-v5__TD3__1.failed-1")


def test_a_full_disk_stops_the_launches_of_that_call(tmp_path, monkeypatch, capsys):
    """The first run reports a full disk (a stand-in script): the other two are not started; the summary says so
    and the sweep exits 74; the run is no failure of its own (a later call retries it)."""
    monkeypatch.chdir(tmp_path)
    full = [sys.executable, "-c", "import sys; print('error: cannot write checkpoint.pt: no space left on device');"
                                  " sys.exit(74)"]
    monkeypatch.setattr(jobs, "make_job", lambda entry, frequency, extra, env: jobs.RunJob(
        entry.run, full, Path.cwd(), sweep_files.FOLDER / f"{entry.run.name}.log", env, entry.planned))
    code, out, err = sweep_main([*TINY_SWEEP, "--seeds", "1", "2", "3"], capsys)
    assert code == EXIT_DISK_FULL, out + err
    assert "disk full (error: cannot write checkpoint.pt: no space left on device): not starting the 2 remaining" in out
    assert "0 failed, 0 diverged, 1 out of disk space, 0 busy, 2 stopped or not started" in out
    assert [p.name for p in sweep_files.FOLDER.glob("*.log")] == ["Hopper-v5__TD3__1.log"]
    assert ledger.read("Hopper-v5__TD3__1")[0][-1].outcome is Outcome.DISK_FULL
    assert str(plan_of([*TINY_SWEEP, "--seeds", "1"])["Hopper-v5__TD3__1"].state) == "new"  # retried by the next call


# ---------------------------------------------------------------------------------------------------------------
# the [status] lines of long runs

STATUS = "[status] step 12000/50000 (24%)  38.2 steps/s  ETA 0:16:35  last eval 1234.5 at step 10000"


def test_the_last_status_line_of_a_log_is_read(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sweep_files.FOLDER.mkdir(parents=True)
    log = sweep_files.FOLDER / "x.log"
    log.write_text("=== 2025-01-01 on host, fresh, ...\n[status] step 5000/50000 (10%)  40.0 steps/s  ETA 0:18:45  "
                   "last eval -\nsome warning\n" + STATUS + "\n" + "x" * 70000 + "\n")
    assert live.run_status("x") is None  # the last 64 kB only: a huge log is not read whole
    log.write_text("[status] step 5000/50000 (10%)  40.0 steps/s  ETA 0:18:45  last eval -\n")
    assert live.run_status("x") == "step 5000/50000 (10%), 40.0 steps/s, ETA 0:18:45, last eval -"
    with open(log, "a") as f:
        f.write("a warning\n" + STATUS + "\n")
    assert live.run_status("x") == ("step 12000/50000 (24%), 38.2 steps/s, ETA 0:16:35, last eval 1234.5 at step "
                                     "10000")
    assert live.run_status("x", now=time.time() + 600).endswith("(10 min ago)")
    assert live.run_status("missing") is None


def test_the_sweep_prints_every_running_runs_status(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    sweep_files.FOLDER.mkdir(parents=True)
    (sweep_files.FOLDER / "a.log").write_text(STATUS + "\n")
    progress = execute.Progress(2, status_every=3600)
    progress.status(["a", "b"])  # not due yet
    assert capsys.readouterr().out == ""
    progress.last_status_time -= 3600  # now due
    progress.status(["a", "b"])
    progress.bar.close()
    out = capsys.readouterr().out
    assert "status   a  step 12000/50000 (24%), 38.2 steps/s, ETA 0:16:35, last eval 1234.5 at step 10000" in out
    assert "status   b  no [status] line in its log yet" in out


# ---------------------------------------------------------------------------------------------------------------
# local sweeps of tiny real runs


def read_final(run_dir):
    return json.loads((run_dir / "final.json").read_text())


SCRIPT_FILES = {"args.json", "checkpoint.pt", "evaluations.csv", "final.json"}


@pytest.mark.slow
def test_a_rerun_skips_done_runs_extends_finished_ones_and_reruns_failed_ones(tmp_path, monkeypatch, capsys):
    """Tiny real runs, the sweep in this process (its runs are processes of their own, as always)."""
    monkeypatch.chdir(tmp_path)
    runs = tmp_path / "runs"
    first = [*TINY_SWEEP, "--seeds", "1", "2", "--jobs", "2", "--", *TINY_EXTRA]
    code, out, err = sweep_main(first, capsys)
    assert code == 0, out + err
    assert "2 done now" in out
    score = read_final(runs / "Hopper-v5__TD3__1")["final_score"]
    assert f"done     Hopper-v5__TD3__1  final score {score:.1f}  wall " in out
    log = (runs / "sweep" / "Hopper-v5__TD3__1.log").read_text()
    assert "new, OMP_NUM_THREADS=1" in log  # the 2 cores split between --jobs 2
    for seed in (1, 2):  # the sweep's records are in runs/sweep, never in the run folders
        assert {p.name for p in (runs / f"Hopper-v5__TD3__{seed}").iterdir() if "tfevents" not in p.name} \
            == SCRIPT_FILES

    # seed 1 finished at 200 steps and the sweep now plans 400: extended through --resume; seed 2 failed
    # before its first checkpoint (a folder with logs only): rerun
    for name in ("final.json", "checkpoint.pt"):
        (runs / "Hopper-v5__TD3__2" / name).unlink()
    failed_files = sorted(p.name for p in (runs / "Hopper-v5__TD3__2").iterdir())

    again = [*TINY_SWEEP, "--seeds", "1", "2", "--jobs", "2", "--", *TINY_EXTRA, "--total-timesteps", "400"]
    lines = sweep_main(["--dry-run", *again], capsys)[1].splitlines()
    extend = lines.index("# extend: Hopper-v5__TD3__1: from 200 to 400 steps")
    assert lines[extend + 1].endswith("--total-timesteps 400 --resume runs/Hopper-v5__TD3__1")
    assert ("# rerun: Hopper-v5__TD3__2: moving the failed runs/Hopper-v5__TD3__2 to runs/Hopper-v5__TD3__2.failed-1"
            in lines)
    assert ("# 2 runs: 0 done, 1 to extend, 0 to resume, 0 new, 1 to rerun, 0 mismatched, 0 diverged, "
            "0 failed 3 times, 0 running elsewhere") in lines
    assert not (runs / "Hopper-v5__TD3__2.failed-1").exists()  # a dry run changes nothing

    code, out, err = sweep_main(again, capsys)
    assert code == 0, out + err
    assert "2 done now (1 extended, 0 resumed, 1 rerun), 0 already done, 0 failed" in out
    assert "(extended)" in next(line for line in out.splitlines() if "done     Hopper-v5__TD3__1" in line)
    for seed in (1, 2):  # the extended run ends at the grown budget
        assert read_final(runs / f"Hopper-v5__TD3__{seed}")["global_step"] == 400
    assert sorted(p.name for p in (runs / "Hopper-v5__TD3__2.failed-1").iterdir()) == failed_files  # kept
    log = (runs / "sweep" / "Hopper-v5__TD3__1.log").read_text()
    assert ", extend, " in log and "--total-timesteps 400 --resume runs/Hopper-v5__TD3__1" in log
    rows = (runs / "Hopper-v5__TD3__1" / "evaluations.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["100", "200", "300", "400"]  # continued, not restarted

    mtimes = [(runs / f"Hopper-v5__TD3__{seed}" / "final.json").stat().st_mtime for seed in (1, 2)]
    code, out, _ = sweep_main(again, capsys)
    assert code == 0 and "0 done now (0 extended, 0 resumed, 0 rerun), 2 already done" in out
    assert [(runs / f"Hopper-v5__TD3__{seed}" / "final.json").stat().st_mtime for seed in (1, 2)] == mtimes


@pytest.mark.slow
def test_ctrl_c_stops_the_runs_with_a_checkpoint_and_the_same_command_resumes_them(tmp_path, monkeypatch):
    args = [*TINY_SWEEP, "--seeds", "1", "--", *TINY_EXTRA, "--total-timesteps", "100000", "--eval-frequency", "50000"]
    runs = tmp_path / "runs"
    # its own process group, as a terminal's foreground job: Ctrl-C sends SIGINT to every process in it
    proc = subprocess.Popen([sys.executable, str(SWEEP), *args], cwd=tmp_path, env=subprocess_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=with_default_sigint)
    wait_until(lambda: (runs / "Hopper-v5__TD3__1" / "checkpoint.pt").exists(), "first checkpoint (step 100)",
               proc=proc)
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == EXIT_REQUEUE, out + err
    assert "stopped  Hopper-v5__TD3__1" in out and "Traceback" not in err
    assert not (runs / "Hopper-v5__TD3__1" / "final.json").exists()
    assert f"=== exit {EXIT_REQUEUE}" in (runs / "sweep" / "Hopper-v5__TD3__1.log").read_text()
    monkeypatch.chdir(tmp_path)  # the record's path is relative, as the sweep's
    history, open_ = ledger.read("Hopper-v5__TD3__1")
    assert not open_ and history[-1].outcome is Outcome.STOPPED and history[-1].end_step > 0

    import torch
    step = torch.load(runs / "Hopper-v5__TD3__1" / "checkpoint.pt", weights_only=True)["global_step"]
    assert 100 <= step < 100_000 and history[-1].end_step == step
    dry = run_sweep(args, tmp_path, dry_run=True)
    lines = dry.stdout.splitlines()
    resume = lines.index(f"# resume: Hopper-v5__TD3__1: at step {step} of 100000")
    assert lines[resume + 1].endswith("--resume runs/Hopper-v5__TD3__1")


def test_a_run_another_sweep_is_running_is_left_alone_and_its_status_shows(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    logs = tmp_path / "runs" / "sweep"
    logs.mkdir(parents=True)
    (logs / "Hopper-v5__TD3__1.log").write_text(f"=== ... fresh ...\n{STATUS}\n")
    # a live process that looks like a local job's controller; a pid above any pid_max (no such process);
    # a live process that is no controller (the job's pid, reused)
    controller = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", "submitit.local._local"])
    try:
        for seed, pid in [(1, controller.pid), (2, 2**22 + 1), (3, os.getpid())]:
            (logs / f"Hopper-v5__TD3__{seed}.job").write_text(json.dumps(
                {"executor": "local", "job_id": str(pid), "host": os.uname().nodename}))
        _, out, _ = sweep_main([*TINY_SWEEP, "--seeds", "1", "2", "3", "--dry-run"], capsys)
    finally:
        controller.kill()
        controller.wait()
    assert (f"# running: Hopper-v5__TD3__1: in another sweep on this machine (pid {controller.pid}): step 12000/50000 "
            "(24%), 38.2 steps/s, ETA 0:16:35, last eval 1234.5 at step 10000") in out
    assert "# new: Hopper-v5__TD3__2" in out and "# new: Hopper-v5__TD3__3" in out
    assert "2 new, 0 to rerun, 0 mismatched, 0 diverged, 0 failed 3 times, 1 running elsewhere" in out


# ---------------------------------------------------------------------------------------------------------------
# Slurm, without a cluster

# each call claims the next jobN.sh atomically (noclobber: O_EXCL), so that two sweeps submitting in the same
# millisecond get two files and two job ids, as from Slurm
FAKE_SBATCH = """#!/bin/bash
n=0
while ! (set -o noclobber; : > "$FAKE_SLURM/job$n.sh") 2>/dev/null; do n=$((n + 1)); done
cp "$1" "$FAKE_SLURM/job$n.sh"
echo "Submitted batch job $((1234 + n))"
"""
FAKE_SACCT = """#!/bin/bash
[ -e "$FAKE_SLURM/sacct_delay" ] && sleep "$(cat "$FAKE_SLURM/sacct_delay")"
if [ -e "$FAKE_SLURM/sacct_fails" ]; then
    echo "sacct: error: Slurm accounting storage is disabled" >&2
    exit 1
fi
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


SLURM_ARGS = ["--executor", "slurm", "--slurm.partition", "gpu", "--slurm.timeout-min", "240",
              "--slurm.gpus-per-node", "1", "--slurm.array-parallelism", "2", "--no-wait"]


def test_slurm_submits_one_job_array_with_the_resources_and_commands(tmp_path, fake_slurm, monkeypatch,
                                                                     capsys):
    env, record = fake_slurm
    monkeypatch.chdir(tmp_path)
    for key in ("PATH", "FAKE_SLURM"):
        monkeypatch.setenv(key, env[key])
    argv = [*TINY_SWEEP, "--seeds", "1", "2", "3", *SLURM_ARGS, "--slurm.cpus-per-task", "3", "--", *TINY_EXTRA]
    code, out, err = sweep_main(argv, capsys)
    # --no-wait: the runs are still to do, and the sweep says so (issue 19: it exited 0)
    assert code == EXIT_REQUEUE, out + err
    assert "submitted Slurm job array 1234 (3 runs)" in out
    script = (record / "job0.sh").read_text()
    assert not (record / "job1.sh").exists()  # one sbatch call for all the runs
    for line in ["#SBATCH --array=0-2%2", "#SBATCH --partition=gpu", "#SBATCH --time=240",
                 "#SBATCH --cpus-per-task=3", "#SBATCH --gpus-per-node=1", "#SBATCH --requeue"]:
        assert line in script.splitlines()
    assert "#SBATCH --signal=USR2@" in script and "submitit.core._submit" in script
    assert f"export PYTHONPATH={ROOT}" in script  # the job unpickles aeq_repro's RunJob and the scripts' Args

    folder = tmp_path / "runs" / "sweep" / "submitit"
    for k, seed in enumerate((1, 2, 3)):
        with open(folder / f"1234_{k}_submitted.pkl", "rb") as f:
            job = pickle.load(f).function
        name = f"Hopper-v5__TD3__{seed}"
        assert job.name == name and job.env["OMP_NUM_THREADS"] == "3" and job.planned.total_timesteps == 200
        assert job.command == [sys.executable, str(ROOT / "aeq_td3.py"), "--run-name", name, "--exp-name", "TD3",
                               "--env-id", "Hopper-v5", "--seed", str(seed), "--num-q", "2", "--q-target", "min",
                               "--checkpoint-frequency", "100", *TINY_EXTRA]

    # the same sweep again: queued or running jobs are left alone (with the status a running one logged), a
    # failed one is submitted again
    (record / "states").write_text("1234_0|RUNNING|node1\n1234_1|PENDING|\n1234_2|FAILED|node2\n")
    (tmp_path / "runs" / "sweep" / "Hopper-v5__TD3__1.log").write_text(STATUS + "\n")
    _, dry, _ = sweep_main(["--dry-run", *TINY_SWEEP, "--seeds", "1", "2", "3", *SLURM_ARGS, "--", *TINY_EXTRA],
                           capsys)
    assert ("# running: Hopper-v5__TD3__1: running on Slurm (job 1234_0): step 12000/50000 (24%), 38.2 steps/s, "
            "ETA 0:16:35") in dry
    assert "# running: Hopper-v5__TD3__2: pending on Slurm (job 1234_1): no [status] line" in dry
    _, again, _ = sweep_main(argv, capsys)
    assert "left alone: Hopper-v5__TD3__1 (running: running on Slurm (job 1234_0): step 12000/50000" in again
    assert "left alone: Hopper-v5__TD3__2 (running: pending on Slurm (job 1234_1)" in again
    assert "submitted Slurm job array 1235 (1 runs)" in again
    assert "--array" not in (record / "job1.sh").read_text()  # one run: a plain job


def test_a_failed_sacct_stops_the_sweep(tmp_path, fake_slurm, monkeypatch, capsys):
    """Without sacct's answer the sweep cannot tell a live job from a finished one: it refuses rather than
    submit a run that may still be running (two jobs would write one folder)."""
    env, record = fake_slurm
    monkeypatch.chdir(tmp_path)
    for key in ("PATH", "FAKE_SLURM"):
        monkeypatch.setenv(key, env[key])
    sweep_files.FOLDER.mkdir(parents=True)
    (sweep_files.FOLDER / "Hopper-v5__TD3__1.job").write_text(json.dumps({"executor": "slurm", "job_id": "1234_0",
                                                                 "host": "x"}))
    (record / "states").write_text("1234_0|RUNNING|node1\n")
    (record / "sacct_fails").touch()
    argv = [*TINY_SWEEP, "--seeds", "1", "2", *SLURM_ARGS, "--", *TINY_EXTRA]
    for dry_run in ([], ["--dry-run"]):
        code, out, err = sweep_main([*dry_run, *argv], capsys)
        assert code == 1 and out == "", out + err
        assert err.startswith("error: sacct failed (exit 1: sacct: error: Slurm accounting storage is disabled): "
                              "cannot tell whether the Slurm jobs of earlier sweeps still run")
        assert len(err.strip().splitlines()) == 1
    assert not list(record.glob("job*.sh")) and not (sweep_files.FOLDER / "submitit").exists()  # nothing submitted
    (record / "sacct_fails").unlink()
    code, out, err = sweep_main(["--dry-run", *argv], capsys)
    assert code == 0 and "# running: Hopper-v5__TD3__1: running on Slurm (job 1234_0)" in out, out + err


@pytest.mark.slow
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
    # PYTHONPATH: what the job script's setup line exports (the job imports aeq_repro and the scripts' Args)
    task = dict(env, SUBMITIT_EXECUTOR="slurm", SLURM_ARRAY_JOB_ID="1234", SLURM_PROCID="0", SLURM_NTASKS="1",
                SLURM_LOCALID="0", SLURM_NODEID="0", PYTHONPATH=str(ROOT))
    command = [sys.executable, "-u", "-m", "submitit.core._submit", str(folder)]
    task0 = dict(task, SLURM_JOB_ID="1236", SLURM_ARRAY_TASK_ID="0")
    run_dir = tmp_path / "runs" / "Hopper-v5__TD3__1"
    job = subprocess.Popen(command, cwd=tmp_path, env=task0, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
    try:
        wait_until(lambda: (run_dir / "checkpoint.pt").exists(), "checkpoint at step 100 of 400", proc=job)
        job.send_signal(signal.SIGUSR2)  # what Slurm sends --signal's seconds before the time limit
        out, _ = job.communicate(timeout=120)
        assert "requeue 1234_0" in (record / "scontrol").read_text(), out
        log = tmp_path / "runs" / "sweep" / "Hopper-v5__TD3__1.log"
        assert f"=== exit {EXIT_REQUEUE}" in log.read_text()  # the script wrote its checkpoint on SIGTERM
        assert not (run_dir / "final.json").exists()
        monkeypatch_free_read = (tmp_path / "runs" / "sweep" / "Hopper-v5__TD3__1.attempts.jsonl").read_text()
        assert monkeypatch_free_read.splitlines()[-1].count('"kind": "stopped"') == 1

        for k in (0, 1):  # the requeued task 0, and task 1
            ran = subprocess.run(command, cwd=tmp_path, env=dict(task, SLURM_JOB_ID=str(1236 + k),
                                                               SLURM_ARRAY_TASK_ID=str(k)),
                                 capture_output=True, text=True, timeout=180)
            assert ran.returncode == 0, ran.stdout + ran.stderr
        assert "resume, OMP_NUM_THREADS=1" in log.read_text()
        assert "--resume runs/Hopper-v5__TD3__1" in log.read_text()
        assert read_final(run_dir)["global_step"] == 400
        out, err = follower.communicate(timeout=120)
    finally:
        for p in (job, follower):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert follower.returncode == 0, out + err
    assert "done     Hopper-v5__TD3__1  final score" in out and "(resumed)" in out
    assert "done     Hopper-v5__TD3__2  final score" in out
    assert "2 done now (0 extended, 1 resumed, 0 rerun)" in out


# ---------------------------------------------------------------------------------------------------------------
# issue 19's bugs: each of these failed on 2fb704e


@pytest.mark.parametrize("extra, message", [
    (["--num_q", "3"], "--num_q is set by the variant TD3"),  # tyro takes underscores too
    (["--run_name", "X"], "--run_name is set by the sweep"),
    (["--exp_name=X"], "--exp_name is set by the sweep"),
    (["--env_id", "Ant-v5"], "--env_id is set by the sweep"),
])
def test_an_identity_flag_in_any_spelling_stops_the_sweep(tmp_path, monkeypatch, capsys, extra, message):
    monkeypatch.chdir(tmp_path)
    code, out, err = sweep_main([*TD3_ARGS, "--dry-run", "--", *extra], capsys)
    assert code == 1 and message in err and len(err.strip().splitlines()) == 1, (code, out, err)
    assert out == "" and not (tmp_path / "runs").exists()


@pytest.mark.parametrize("dry_run, extra, message", [
    (True, ["--total-timesteps", "1000"], "--learning-starts 25000 is not before the last step"),
    (True, ["--eval-frequency", "0"], "--eval-frequency must be positive"),
    (False, ["--eval-frequency", "0"], "--eval-frequency must be positive"),  # for real: nothing launched
])
def test_a_value_the_script_refuses_stops_the_sweep_before_any_run(tmp_path, monkeypatch, capsys, dry_run, extra,
                                                                    message):
    monkeypatch.chdir(tmp_path)
    code, out, err = sweep_main([*TD3_ARGS, *["--dry-run"] * dry_run, "--", *extra], capsys)
    lines = err.strip().splitlines()  # a line per problem the script finds
    assert code == 2 and all(line.startswith("error: aeq_td3.py refuses the planned run Hopper-v5__TD3__1: ")
                             for line in lines), err
    assert message in lines[0] and out == ""
    assert not (tmp_path / "runs").exists()


def test_planning_a_halfcheetah_run_prints_no_mujoco_warning_and_writes_no_log(tmp_path, monkeypatch, capfd):
    # the planner makes the env (check_args): MuJoCo's own handler would print HalfCheetah-v5's deprecation
    # warning (twice) and append it to MUJOCO_LOG.TXT in the working folder
    monkeypatch.chdir(tmp_path)
    argv = ["--script", "aeq_td3.py", "--env-ids", "HalfCheetah-v5", "--variants", "TD3", "--seeds", "1", "--dry-run",
            "--", "--total-timesteps", "1000", "--learning-starts", "100", "--eval-frequency", "100"]
    sweep_cli.main(argv)
    out, err = capfd.readouterr()
    assert "# new: HalfCheetah-v5__TD3__1" in out
    assert "WARNING" not in out + err and not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_a_run_another_sweep_has_planned_is_left_alone(tmp_path, monkeypatch, capsys):
    """Two sweeps started at once: the first holds each run's lock from its plan on, so the second, planning
    before the first has submitted anything (no marker yet), leaves the run alone and exits 0."""
    monkeypatch.chdir(tmp_path)
    first = live.Locks()
    assert first.take([NAME]) == set()
    try:
        code, out, err = sweep_main([*TD3_ARGS, "--", *TINY_EXTRA[2:]], capsys)
    finally:
        first.release()
    assert code == 0 and f"left alone: {NAME} (running: planned or run by another sweep" in out, out + err
    assert not (sweep_files.FOLDER / f"{NAME}.log").exists() and not (run_folder.RUNS / NAME).exists()


def test_a_filesystem_without_file_locks_stops_the_sweep_in_one_line(tmp_path, monkeypatch, capsys):
    """Lustre without -o flock refuses flock (ENOSYS); a sweep there could not keep a second one off its runs."""
    monkeypatch.chdir(tmp_path)

    def no_locks(f, operation):
        raise OSError(errno.ENOSYS, os.strerror(errno.ENOSYS))

    monkeypatch.setattr(folder_lock.fcntl, "flock", no_locks)
    code, out, err = sweep_main([*TD3_ARGS, "--", *TINY_EXTRA[2:]], capsys)
    assert code == 1 and err.startswith(f"error: cannot lock runs/sweep/{NAME}.lock (Function not implemented)")
    assert len(err.strip().splitlines()) == 1 and out == "" and not (run_folder.RUNS / NAME).exists()


def test_a_sweep_lock_path_that_is_a_folder_stops_the_sweep_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (sweep_files.FOLDER / f"{NAME}.lock").mkdir(parents=True)
    code, out, err = sweep_main([*TD3_ARGS, "--", *TINY_EXTRA[2:]], capsys)
    assert (code, out) == (1, "") and not (run_folder.RUNS / NAME).exists()
    assert err.splitlines() == [f"error: the lock file runs/sweep/{NAME}.lock is a folder: remove it (it holds "
                                "nothing a run needs)"]


def test_two_sweeps_planning_at_once_submit_each_run_once(tmp_path, fake_slurm):
    """Both sweeps read the runs' earlier Slurm jobs (a slow sacct: 5 s) before either submits: each plans the
    runs as to be done. The first to plan holds the runs' locks, so the other leaves them alone."""
    env, record = fake_slurm
    logs = tmp_path / "runs" / "sweep"
    logs.mkdir(parents=True)
    for seed in (1, 2):  # a finished earlier job each
        (logs / f"Hopper-v5__TD3__{seed}.job").write_text(json.dumps({"executor": "slurm", "job_id": f"999_{seed}",
                                                                      "host": "x"}))
    (record / "states").write_text("999_1|COMPLETED|n1\n999_2|COMPLETED|n1\n")
    (record / "sacct_delay").write_text("5")
    argv = [*TINY_SWEEP, "--seeds", "1", "2", *SLURM_ARGS, "--", *TINY_EXTRA]
    procs = [subprocess.Popen([sys.executable, str(SWEEP), *argv], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=240) for p in procs]
    assert len(list(record.glob("job*.sh"))) == 1, outs  # one submission of the two runs
    assert sorted(p.returncode for p in procs) == [0, EXIT_REQUEUE], outs  # 75: --no-wait, the runs on Slurm
    assert any("left alone: Hopper-v5__TD3__1 (running: planned or run by another sweep" in out for out, _ in outs)


@pytest.mark.slow
def test_two_sweeps_started_together_run_each_run_once(tmp_path):
    argv = [*TINY_SWEEP, "--seeds", "1", "2", "--", *TINY_EXTRA]
    procs = [subprocess.Popen([sys.executable, str(SWEEP), *argv], cwd=tmp_path, env=subprocess_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    for seed in (1, 2):
        name = f"Hopper-v5__TD3__{seed}"
        assert (tmp_path / "runs" / name / "final.json").exists()
        log = (tmp_path / "runs" / "sweep" / f"{name}.log").read_text()
        assert log.count("=== exit") == 1, log  # started once
    assert not list((tmp_path / "runs").glob("*.failed-*"))
    assert "failed" not in (tmp_path / "runs" / "sweep" / "Hopper-v5__TD3__1.attempts.jsonl").read_text()


def test_a_stop_before_the_script_started_is_not_missed(tmp_path, monkeypatch):
    """Ctrl-C right after a submit: the job has not written its pid file yet; it must not start the script
    (which ignores SIGINT and would train to the end) once the sweep asked it to stop."""
    monkeypatch.chdir(tmp_path)
    sweep_files.FOLDER.mkdir(parents=True)
    started = tmp_path / "started"
    command = [sys.executable, "-c", f"open({str(started)!r}, 'w')"]
    job = jobs.RunJob(grid_module.GridRun("Hopper-v5", "TD3", 1), command, tmp_path, sweep_files.FOLDER / f"{NAME}.log", {},
                      plan.script_module("aeq_td3.py").Args())
    jobs.stop_local([NAME])  # before the job's pid file exists
    assert job().outcome is Outcome.STOPPED
    assert not started.exists() and not (run_folder.RUNS / NAME).exists()


def test_a_local_run_on_another_host_is_live_while_its_heartbeat_is(tmp_path, monkeypatch, capsys):
    """A shared filesystem: a job started from another host's sweep. Its pid means nothing here; its heartbeat
    file, fresh by the filesystem's clock, says it runs; stale, its open attempt is closed as lost."""
    monkeypatch.chdir(tmp_path)
    write_folder(TD3_ARGS, checkpoint=100)
    ledger.begin(NAME, "resume", 100, "job")  # the attempt the other host's job opened
    (sweep_files.FOLDER / f"{NAME}.job").write_text(json.dumps({"executor": "local", "job_id": "4242",
                                                         "host": "another-host"}))
    (sweep_files.FOLDER / f"{NAME}.alive").touch()
    code, out, _ = sweep_main([*TD3_ARGS, "--dry-run"], capsys)
    assert f"# running: {NAME}: in a sweep on another-host (pid 4242" in out, out
    assert not (sweep_files.FOLDER / ".now").exists()  # a dry run writes nothing, not even to read the filesystem's clock
    stale = time.time() - 2 * live.STALE_S
    os.utime(sweep_files.FOLDER / f"{NAME}.alive", (stale, stale))
    code, out, _ = sweep_main([*TD3_ARGS, "--dry-run"], capsys)
    assert f"# resume: {NAME}: at step 100 of 2000000 (failed once without progress, the last: lost" in out, out


def test_the_help_says_the_budget_goes_after_the_double_dash(capsys):
    code, out, _ = sweep_main(["--help"], capsys)
    assert code == 0 and "The budget and the scripts' other flags go after --, to every run" in " ".join(out.split())
    assert "--slurm.timeout-min" in out and "AEQ-TD3-bb0.5-bs0.7" in out  # Hydra's names; the rows
    assert "--wait, --no-wait" in out and "--no-no-wait" not in out


# ------------------------------------------------------------------------------- what a dry run says it will cost

def test_a_dry_run_gives_each_runs_expected_time_from_its_steps_left_and_the_total_for_its_jobs(tmp_path,
                                                                                                monkeypatch, capsys):
    """Each configuration measured once (both seeds of TD3 share one), each run's time its random steps and
    learning steps at the measured rates; a resumed run counts only the steps after its checkpoint."""
    import torch

    monkeypatch.chdir(tmp_path)
    measured = []

    def step_times(planned, threads):
        measured.append((planned.seed, threads))
        return 0.001, 0.1  # s per random step, per learning step

    monkeypatch.setattr(execute.estimate, "step_times", step_times)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    argv = ["--script", "aeq_td3.py", "--env-ids", "Hopper-v5", "--variants", "TD3", "AEQ-TD3-N2", "--seeds", "1",
            "2", "--jobs", "2", "--checkpoint-frequency", "100", "--dry-run", "--", "--total-timesteps", "3000",
            "--learning-starts", "1000", "--eval-frequency", "300"]
    (tmp_path / "runs" / "Hopper-v5__TD3__2").mkdir(parents=True)  # stopped at step 2000 of 3000
    run_folder.RunFolder(tmp_path / "runs" / "Hopper-v5__TD3__2").write_args("aeq_td3", dataclasses.asdict(
        plan_of(argv[:-1] + ["300"])["Hopper-v5__TD3__2"].planned), {})
    torch.save({"global_step": 2000}, tmp_path / "runs" / "Hopper-v5__TD3__2" / "checkpoint.pt")
    code, out, err = sweep_main(argv, capsys)
    assert code == 0 and err == "", err
    assert measured == [(1, 1), (1, 1)]  # one measurement per configuration, with the thread each job gets
    lines = out.splitlines()
    new = "#   expected 0:03:21 (1000 random steps at 1.00 ms, 2000 learning steps at 100.0 ms)"  # 1 s + 200 s
    assert lines[lines.index("# new: Hopper-v5__TD3__1") + 2] == new
    assert lines[lines.index("# resume: Hopper-v5__TD3__2: at step 2000 of 3000") + 2] == (
        "#   expected 0:01:40 (0 random steps at 1.00 ms, 1000 learning steps at 100.0 ms)")
    # four runs of 201, 100, 201 and 201 s in order on 2 slots: 201 | 100 + 201, then 201 after the first
    assert lines[-1].startswith("# expected wall time 0:06:42 with --jobs 2: each configuration's steps measured "
                                "here for about a second, with 1 torch thread as each run gets")
    assert estimate_makespan([5, 1, 1, 1], 2) == 5 and estimate_makespan([1, 2, 3], 1) == 6


def estimate_makespan(durations, slots):
    return execute.estimate.makespan(durations, slots)


def test_a_dry_run_warns_of_no_checkpoint_before_the_end_and_too_few_evaluations(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, out, err = sweep_main([*TD3_ARGS, "--dry-run", "--", *SMALL[:2], "--total-timesteps", "20000"], capsys)
    assert code == 0 and err.splitlines() == [  # the sweep's default --checkpoint-frequency, the script's eval's
        "warning: --checkpoint-frequency 50000 is not below the budget of 1 run(s) (--total-timesteps 20000): they "
        "write no checkpoint before their end, so a stop loses them whole",
        "warning: --eval-frequency 5000 gives 4 evaluations in 20000 steps, and the score averages the last 10: "
        "--eval-frequency 2000 or less gives 10"]
    code, out, err = sweep_main([*TD3_ARGS, "--checkpoint-frequency", "100", "--dry-run", "--", *SMALL,
                                 "--total-timesteps", "1000"], capsys)
    assert code == 0 and err == ""  # 10 evaluations, checkpoints every 100 steps


def test_a_configurations_step_times_are_measured_with_the_scripts_own_objects():
    """The real measurement, on the tiny sizes: positive times, the learning step the dearer."""
    args = plan_of([*TD3_ARGS, "--", *TINY_EXTRA])[NAME].planned
    random_s, learning_s = MEASURE_STEP_TIMES(args, threads=1)
    assert 0 < random_s < learning_s
