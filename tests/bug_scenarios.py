"""Issue 19's seven bugs as a user meets them, through a checkout's own command lines (scripts/sweep.py and
scripts/report.py as subprocesses, a fake sbatch/sacct on PATH for Slurm, hand-written run folders for the
report): one line per bug, PASS or FAIL with the reason. Run by hand, not by pytest.

    python tests/bug_scenarios.py                 # the working tree
    python tests/bug_scenarios.py 2fb704e HEAD    # scratch worktrees of those commits (removed after)
    python tests/bug_scenarios.py /some/checkout  # a checkout by its path

Exit 0 only if every bug passes on every checkout named. The suite's own tests of these bugs (test_sweep.py's
"issue 19's bugs", test_report.py) use internals 2fb704e lacks; this tool uses only the command lines and the
files on disk, so it runs on both (it reads `sweep.py --help` for the Slurm flags, which were renamed). About
1 to 1.5 minutes a checkout on 2 cores: two tiny real runs (TD3, 2 critics, Hopper-v5, 200 steps).
"""
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import stats

ROOT = Path(__file__).resolve().parent.parent
NAME = "Hopper-v5__TD3__1"
GRID = ["--script", "aeq_td3.py", "--env-ids", "Hopper-v5", "--variants", "TD3", "--checkpoint-frequency", "100"]
TINY = ["--total-timesteps", "200", "--learning-starts", "100", "--eval-frequency", "100", "--eval-episodes", "1",
        "--buffer-size", "1000", "--batch-size", "32", "--no-cuda"]
DEADLINE_S = 300  # for any one command; a tiny run takes 30 s on 2 busy cores
# sbatch keeps each job script it gets as jobN.sh, N claimed atomically (two sweeps submit within a millisecond: a
# count of the files would give both N = 0, and one script would overwrite the other), and lists the array's tasks
# as PENDING, as Slurm does; sacct answers from that list, after a delay when asked
FAKE = {
    "sbatch": f"""#!{sys.executable}
import os, re, shutil, sys
record = os.environ["FAKE_SLURM"]
n = 0
while True:
    try:
        os.close(os.open(os.path.join(record, f"job{{n}}.sh"), os.O_CREAT | os.O_EXCL))
        break
    except FileExistsError:
        n += 1
shutil.copy(sys.argv[1], os.path.join(record, f"job{{n}}.sh"))
last = re.search(r"^#SBATCH --array=0-(\\d+)", open(sys.argv[1]).read(), re.M)
with open(os.path.join(record, "states"), "a") as states:
    states.writelines(f"{{1234 + n}}_{{k}}|PENDING|\\n" for k in range(int(last[1]) + 1 if last else 1))
print(f"Submitted batch job {{1234 + n}}")
""",
    "sacct": '#!/bin/bash\n[ -e "$FAKE_SLURM/sacct_delay" ] && sleep "$(cat "$FAKE_SLURM/sacct_delay")"\n'
             'echo "JobID|State|NodeList"\ncat "$FAKE_SLURM/states" 2>/dev/null\nexit 0\n',
    **{name: "#!/bin/bash\nexit 0\n" for name in ("scontrol", "srun", "squeue")},
}


def child_env(**extra):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # the checkout's own code, nothing else
    return {**env, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": "", "PYTHONUNBUFFERED": "1",
            **extra}


def default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a background shell job ignores SIGINT; a terminal's does not


STARTED = []  # every process group started, killed if still there when a checkout's scenarios end


def start(argv, cwd, env=None):
    """Its own process group, as a terminal's foreground job, so that a Ctrl-C or a kill reaches its children."""
    proc = subprocess.Popen([sys.executable, *map(str, argv)], cwd=cwd, env=env or child_env(), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                            preexec_fn=default_sigint)
    STARTED.append(proc)
    return proc


def kill_group(proc):
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def finish(proc, timeout=DEADLINE_S):
    """(exit code, stdout, stderr); exit code None when it ran past the deadline (its group is then killed)."""
    try:
        out, err = proc.communicate(timeout=timeout)
        return proc.returncode, out, err
    except subprocess.TimeoutExpired:
        kill_group(proc)
        out, err = proc.communicate()
        return None, out, err


def lines(text):
    return [line for line in text.splitlines() if line.strip()]


def short(text, width=150):
    text = " | ".join(lines(text))
    return text if len(text) <= width else text[:width] + "..."


class Checkout:
    """A checkout's two command lines, the Slurm partition flag its sweep takes, and a scratch folder."""

    def __init__(self, path, scratch):
        self.path, self.scratch = path, scratch
        self.sweep, self.report = path / "scripts" / "sweep.py", path / "scripts" / "report.py"
        code, out, err = finish(start([self.sweep, "--help"], scratch))
        options = set(re.findall(r"(?<![\w-])--[a-z][\w.-]*", out))
        # 2fb704e: --partition; since: tyro's nested config, --slurm.partition
        self.partition = next((f for f in ("--slurm.partition", "--partition") if f in options), None)
        if code != 0 or self.partition is None or "--no-wait" not in options:
            sys.exit(f"error: {self.sweep} --help (exit {code}) lists no Slurm partition flag or no --no-wait: "
                     f"{short(out + err)}")

    def folder(self):
        return Path(tempfile.mkdtemp(dir=self.scratch))

    def sweep_run(self, argv, cwd, env=None):
        return finish(start([self.sweep, *argv], cwd, env))

    def fake_slurm(self, cwd):
        bin_dir, record = cwd / "bin", cwd / "slurm"
        bin_dir.mkdir()
        record.mkdir()
        for name, text in FAKE.items():
            (bin_dir / name).write_text(text)
            (bin_dir / name).chmod(0o755)
        env = child_env(FAKE_SLURM=str(record))
        env["PATH"] = f"{bin_dir}{os.pathsep}{env['PATH']}"
        return env, record, ["--executor", "slurm", self.partition, "gpu", "--no-wait"]


def refused_in_error_lines(co, extra, dry_run=True):
    """'' when the sweep of one run with these extra flags stops with a line `error: ...` on stderr per problem
    (since issue 27 every problem of the command at once; one line before) and launches nothing."""
    cwd = co.folder()
    code, out, err = co.sweep_run([*GRID, "--seeds", "1", *["--dry-run"] * dry_run, "--", *extra], cwd)
    wrong = []
    if code in (0, None):
        wrong.append(f"exit {code}" + (f", stdout {lines(out)[0]!r}..." if lines(out) else ""))
    if not lines(err) or not all(line.startswith("error: ") for line in lines(err)):
        wrong.append(f"{len(lines(err))} lines on stderr, not each an error line"
                     + (f" {short(err, 60)!r}" if lines(err) else ""))
    if (cwd / "runs" / "sweep" / f"{NAME}.log").exists():
        wrong.append(f"the run was launched (runs/sweep/{NAME}.log)")
    return f"-- {' '.join(extra)}{'' if dry_run else ' (for real)'}: {', '.join(wrong)}" if wrong else ""


def bug_1(co):
    return [refused_in_error_lines(co, extra) for extra in (["--num_q", "3"], ["--run_name", "X"], ["--exp_name", "X"])]


def bug_2(co):
    return [refused_in_error_lines(co, ["--total-timesteps", "1000"]),
            refused_in_error_lines(co, ["--eval-frequency", "0"]),
            refused_in_error_lines(co, ["--eval-frequency", "0"], dry_run=False)]


def bug_3(co):
    cwd = co.folder()
    env, record, slurm = co.fake_slurm(cwd)
    logs = cwd / "runs" / "sweep"
    logs.mkdir(parents=True)
    for seed in (1, 2):  # a finished earlier Slurm job each, which each sweep asks sacct about while it plans
        (logs / f"Hopper-v5__TD3__{seed}.job").write_text(json.dumps({"executor": "slurm", "job_id": f"999_{seed}",
                                                                      "host": "x"}))
    (record / "states").write_text("999_1|COMPLETED|n1\n999_2|COMPLETED|n1\n")
    (record / "sacct_delay").write_text("5")  # both sweeps plan before either submits
    procs = [start([co.sweep, *GRID, "--seeds", "1", "2", *slurm, "--", *TINY], cwd, env) for _ in range(2)]
    results = [finish(p) for p in procs]
    scripts = sorted(record.glob("job*.sh"))
    # each sbatch call is one job array: --array=0-K%P is K + 1 runs
    arrays = [re.search(r"^#SBATCH --array=0-(\d+)", s.read_text(), re.M) for s in scripts]
    submitted = sum(int(a[1]) + 1 if a else 1 for a in arrays)
    if submitted != 2:
        codes = [code for code, _, _ in results]
        return [f"{submitted} runs submitted for the grid's 2, in {len(scripts)} sbatch calls (exits {codes})"]
    return []


def bug_4(co):
    cwd = co.folder()
    proc = start([co.sweep, *GRID, "--seeds", "1", "--", *TINY], cwd)
    marker, pid = (cwd / "runs" / "sweep" / f"{NAME}{s}" for s in (".job", ".pid"))
    deadline = time.monotonic() + DEADLINE_S
    while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    if not marker.exists():
        code, out, err = finish(proc, timeout=1)
        return [f"no runs/sweep/{NAME}.job (the submit's marker) before the sweep ended (exit {code}): {short(err)}"]
    late = pid.exists()  # the scenario is a stop before the job's pid file exists
    os.killpg(proc.pid, signal.SIGINT)
    code, out, err = finish(proc)
    final = (cwd / "runs" / NAME / "final.json").exists()
    if code == 75 and not final:
        return []
    why = "trained to its end (final.json)" if final else "still running" if code is None else "no final.json"
    return [f"exit {code} after Ctrl-C right after the submit, {why}"
            + (" (the pid file was there already: the stop came late)" if late else "")]


def bug_5(co):
    cwd = co.folder()
    env, record, slurm = co.fake_slurm(cwd)
    code, out, err = co.sweep_run([*GRID, "--seeds", "1", *slurm, "--", *TINY], cwd, env)
    if code != 75:
        return [f"--no-wait with the run submitted: exit {code}, not 75: {short(out, 120)!r}"]
    return []


def bug_6(co):
    cwd = co.folder()
    code, out, err = co.sweep_run([*GRID, "--seeds", "1", "--", *TINY], cwd)  # a real run, then made unfinished
    final = cwd / "runs" / NAME / "final.json"
    if code != 0 or not final.exists():
        return [f"the tiny run did not finish (exit {code}): {short(out + err)}"]
    final.unlink()  # as a resume does when it starts
    logs = cwd / "runs" / "sweep"
    (logs / f"{NAME}.job").write_text(json.dumps({"executor": "local", "job_id": "4242", "host": "another-host"}))
    (logs / f"{NAME}.alive").touch()  # a fresh heartbeat (a file 2fb704e does not know: then it means nothing)
    code, out, err = co.sweep_run([*GRID, "--seeds", "1", "--dry-run", "--", *TINY], cwd)
    state = next((line for line in out.splitlines() if line.startswith("# ") and f": {NAME}" in line), None)
    if state is None or not state.startswith(f"# running: {NAME}"):
        return [f"the dry run (exit {code}) says {state or short(out + err)!r}"]
    return []


def fake_run(runs, seed, score):
    """A finished run folder as aeq_td3.py writes it: args.json, evaluations.csv (12 evaluations, the last 10
    averaging `score`), final.json."""
    folder = runs / f"Hopper-v5__TD3__{seed}"
    folder.mkdir(parents=True)
    args = {"exp_name": "TD3", "run_name": folder.name, "seed": seed, "torch_deterministic": True, "cuda": False,
            "env_id": "Hopper-v5", "total_timesteps": 1200, "learning_rate": 0.0003, "buffer_size": 1000,
            "batch_size": 32, "learning_starts": 100, "num_q": 2, "q_target": "min", "eval_frequency": 100,
            "eval_episodes": 1, "checkpoint_frequency": 100, "resume": None}
    versions = [{"from_step": 0, "torch": "2.13.0+cpu", "gymnasium": "1.4.0", "mujoco": "4.1.0", "numpy": "2.4.6",
                 "commit": "0000000"}]
    (folder / "args.json").write_text(json.dumps({"script": "aeq_td3", "args": args, "versions": versions}, indent=1))
    returns = [-50.0, 0.0] + [score + 2.0 * (k - 4.5) for k in range(10)]
    (folder / "evaluations.csv").write_text("global_step,return_mean,return_std,length_mean\n" + "".join(
        f"{100 * (k + 1)},{r},0.0,100.0\n" for k, r in enumerate(returns)))
    (folder / "final.json").write_text(json.dumps({"final_score": float(np.mean(returns[-10:])), "global_step": 1200,
                                                   "wall_time_s": 1.0}))


def bug_7(co):
    cwd = co.folder()
    scores = np.array([100.0, 250.0, 400.0])
    for seed, score in enumerate(scores, 1):
        fake_run(cwd / "runs", seed, score)
    code, out, err = finish(start([co.report, cwd / "runs", "--json", cwd / "report.json"], cwd))
    if code != 0:
        return [f"report.py exit {code}: {short(err)}"]
    cells = json.loads((cwd / "report.json").read_text())["cells"]
    if len(cells) != 1 or cells[0]["seeds"] != 3:
        return [f"not one cell of 3 seeds: {[(c['label'], c['seeds']) for c in cells]}"]
    cell, sample, population = cells[0], scores.std(ddof=1), scores.std(ddof=0)
    problems = []
    if not np.isclose(cell["score_std"], sample, rtol=1e-9):  # 1e-9: the JSON's float of a 3-number sd
        which = " (the population sd, ddof 0)" if np.isclose(cell["score_std"], population, rtol=1e-9) else ""
        problems.append(f"± is {cell['score_std']:.2f}{which}, the sample sd is {sample:.2f}")
    if cell["iqm_ci_low"] is not None or cell["iqm_ci_high"] is not None:
        problems.append(f"a bootstrap interval [{cell['iqm_ci_low']:.1f}, {cell['iqm_ci_high']:.1f}] at 3 seeds "
                        f"(the seeds' range: [{scores.min():.1f}, {scores.max():.1f}]; "
                        f"IQM {cell['iqm']:.1f}, trim_mean {stats.trim_mean(scores, 0.25):.1f})")
    table = [line for line in out.splitlines() if line.startswith("| ")]
    row = next((line for line in table if line.startswith("| Hopper-v5 | TD3 |")), "")
    if f"{scores.mean():.1f} ± {sample:.1f}" not in row:
        problems.append(f"the table's row does not show {scores.mean():.1f} ± {sample:.1f}: {row!r}")
    if table and "sample" not in table[0]:
        problems.append(f"the table's header does not say which sd: {table[0]!r}")
    return problems


BUGS = [
    (bug_1, "an identity flag spelt with underscores (-- --num_q 3, --run_name X, --exp_name X) stops the sweep"),
    (bug_2, "a value the script refuses stops the sweep, --dry-run or not, before any run is launched"),
    (bug_3, "two Slurm sweeps of one grid planning at once submit each run once"),
    (bug_4, "Ctrl-C right after a submit stops the run: exit 75, no final.json"),
    (bug_5, "--no-wait with runs on Slurm exits 75"),
    (bug_6, "a local run of another host with a fresh heartbeat is running, not resumed"),
    (bug_7, "the report's ± is the sample sd, labelled; no bootstrap interval at 3 seeds"),
]


def check(path, label):
    start_time = time.monotonic()
    print(f"== {label} ({path})", flush=True)
    passed = 0
    with tempfile.TemporaryDirectory(prefix="bug_scenarios-") as scratch:
        try:
            co = Checkout(path, Path(scratch))
            for number, (scenario, description) in enumerate(BUGS, 1):
                problems = [p for p in scenario(co) if p]
                passed += not problems
                print(f"bug {number} ({description}): {'FAIL' if problems else 'PASS'}", flush=True)
                if problems:
                    print(f"    {'; '.join(problems)}", flush=True)
        finally:  # a Ctrl-C of this tool does not reach the process groups it started
            for proc in STARTED:
                if proc.poll() is None:
                    kill_group(proc)
                    proc.wait()
            STARTED.clear()
    print(f"== {label}: {passed} of {len(BUGS)} pass, {time.monotonic() - start_time:.0f} s", flush=True)
    return passed == len(BUGS)


def check_revision(rev):
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", "--short", f"{rev}^{{commit}}"],
                         capture_output=True, text=True)
    if sha.returncode != 0:
        sys.exit(f"error: {rev} is neither a folder nor a commit of {ROOT}")
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tree), rev], check=True)
        try:
            sha = sha.stdout.strip()
            return check(tree, rev if sha.startswith(rev) else f"{rev} ({sha})")
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=True)


def main():
    try:
        results = [check(Path(a).resolve(), a) if Path(a).is_dir() else check_revision(a)
                   for a in sys.argv[1:] or [str(ROOT)]]
    except KeyboardInterrupt:
        print("interrupted: its processes, scratch folders and worktrees are gone", file=sys.stderr)
        sys.exit(130)
    sys.exit(0 if all(results) else 1)


if __name__ == "__main__":
    main()
