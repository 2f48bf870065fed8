"""scripts/summarize_runs.py scores runs as the paper's tables do: per run the mean of its last 10
evaluations, per cell the mean and std of that over seeds."""
import csv
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def write_run(runs, name, returns):
    (runs / name).mkdir(parents=True)
    with open(runs / name / "evaluations.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["global_step", "return_mean", "return_std", "length_mean"])
        for k, r in enumerate(returns):
            w.writerow([(k + 1) * 5000, r, 0.0, 1000])


def test_cells_are_mean_and_std_over_seeds_of_last_ten_evaluations(tmp_path):
    runs = tmp_path / "runs"
    seed1 = list(range(12))  # last 10: 2..11, mean 6.5
    seed2 = [100.0] * 12
    write_run(runs, "HalfCheetah-v5__AEQ-TD3__1__100", seed1)
    write_run(runs, "HalfCheetah-v5__AEQ-TD3__2__101", seed2)
    write_run(runs, "Hopper-v5__TD3__1__102", [1.0, 3.0])
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "summarize_runs.py"), str(runs)],
                         capture_output=True, text=True, check=True).stdout
    scores = np.array([6.5, 100.0])
    cheetah = next(line for line in out.splitlines() if "HalfCheetah-v5 | AEQ-TD3" in line)
    assert f"| 2 | 60000 | {scores.mean():.1f} ± {scores.std():.1f} |" in cheetah
    assert "Table 1, 2000000: 13212.8 ± 672.5" in cheetah  # the paper's cell beside it
    hopper = next(line for line in out.splitlines() if "Hopper-v5 | TD3" in line)
    assert "| 1 | 10000 | 2.0 ± 0.0 |" in hopper


def test_no_runs_is_a_one_line_error(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "summarize_runs.py"), str(tmp_path)],
                          capture_output=True, text=True)
    assert proc.returncode != 0 and "no evaluations.csv" in proc.stderr and "Traceback" not in proc.stderr


def test_runs_group_by_their_args_json_and_failed_folders_are_left_out(tmp_path):
    """A sweep's folders ({env}__{variant}__{seed}, no time) group by args.json's env_id and exp_name; a folder the
    sweep moved aside after a failure (NAME.failed-N) holds the same args and must not count as another seed."""
    import json
    runs = tmp_path / "runs"
    for name, returns in [("Walker2d-v5__SAC-2M__1", [10.0]), ("Walker2d-v5__SAC-2M__2", [30.0]),
                          ("Walker2d-v5__SAC-2M__2.failed-1", [1000.0])]:
        write_run(runs, name, returns)
        (runs / name / "args.json").write_text(json.dumps(
            {"script": "aeq_sac", "args": {"env_id": "Walker2d-v5", "exp_name": "SAC-2M"}}))
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "summarize_runs.py"), str(runs)],
                         capture_output=True, text=True, check=True).stdout
    line = next(line for line in out.splitlines() if "Walker2d-v5 | SAC-2M" in line)
    assert "| 2 | 5000 | 20.0 ± 10.0 |" in line
    assert "Table 1, 2000000: 4563.8 ± 294.3" in line  # Table 1's SAC (2M steps), not Table 2's (300k)
