"""scripts/report.py on synthetic run folders (no training): the paper's table cells (per run the mean of its
last 10 evaluations, per cell mean ± std over seeds), the IQM and its bootstrap interval, the CSV and JSON
numbers, which plots get written, and the bad inputs a user meets (empty or missing folder, a folder without
evaluations, a run killed mid-line, a run still in progress)."""
import csv
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

ROOT = Path(__file__).resolve().parent.parent
REPORT = ROOT / "scripts" / "report.py"
_spec = importlib.util.spec_from_file_location("report", REPORT)
report = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(report)


def write_csv(path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def write_run(runs, name, returns, env_id="HalfCheetah-v5", exp_name="AEQ-TD3", seed=1, total_timesteps=None,
              eval_frequency=5000, args_json=True):
    """A run folder with evaluations every eval_frequency steps; total_timesteps defaults to the last one."""
    folder = runs / name
    folder.mkdir(parents=True)
    if args_json:
        total = total_timesteps or len(returns) * eval_frequency
        (folder / "args.json").write_text(json.dumps({"script": "aeq_td3", "args": {
            "env_id": env_id, "exp_name": exp_name, "seed": seed, "total_timesteps": total,
            "eval_frequency": eval_frequency}}))
    write_csv(folder / "evaluations.csv", ["global_step", "return_mean", "return_std", "length_mean"],
              [[(k + 1) * eval_frequency, r, 0.0, 1000] for k, r in enumerate(returns)])
    return folder


def run_report(capsys, *argv):
    report.main([str(a) for a in argv])
    return capsys.readouterr()


def row_of(out, env_id, exp_name):
    return next(line for line in out.splitlines() if line.startswith(f"| {env_id} | {exp_name} |"))


def five_seeds(runs, scores, **kw):
    """Five seeds whose last-10 averages are `scores` (two earlier evaluations are outside the last 10)."""
    for seed, score in enumerate(scores, 1):
        write_run(runs, f"HalfCheetah-v5__AEQ-TD3__{seed}", [-1e6, -1e6] + [score] * 10, seed=seed, **kw)


def test_cells_are_mean_and_std_over_seeds_of_last_ten_evaluations(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs, "HalfCheetah-v5__AEQ-TD3__1", list(range(12)), seed=1)  # last 10: 2..11, mean 6.5
    write_run(runs, "HalfCheetah-v5__AEQ-TD3__2", [100.0] * 12, seed=2)
    # an old folder without args.json is grouped by its name
    write_run(runs, "Hopper-v5__TD3__1__102", [1.0, 3.0], args_json=False)
    out = run_report(capsys, runs).out
    scores = np.array([6.5, 100.0])
    cheetah = row_of(out, "HalfCheetah-v5", "AEQ-TD3")
    assert f"| 2 | 60000 | {scores.mean():.1f} ± {scores.std():.1f} |" in cheetah
    assert "Table 1, 2000000: 13212.8 ± 672.5" in cheetah  # the paper's cell beside it
    assert "| 1 | 10000 | 2.0 ± 0.0 | 2.0 [one seed] |" in row_of(out, "Hopper-v5", "TD3")


def test_groups_come_from_args_json_not_the_folder_name(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs, "sweep_a", [10.0] * 3, env_id="Ant-v5", exp_name="TD3", seed=1)
    write_run(runs, "sweep_b", [20.0] * 3, env_id="Ant-v5", exp_name="TD3", seed=2)
    assert "| Ant-v5 | TD3 | 2 | 15000 | 15.0 ± 5.0 |" in run_report(capsys, runs).out


def test_iqm_and_its_bootstrap_interval(tmp_path, capsys):
    runs = tmp_path / "runs"
    scores = np.array([100.0, 400.0, 450.0, 500.0, 2000.0])
    five_seeds(runs, scores)
    report.main([str(runs), "--json", str(tmp_path / "r.json")])
    out = capsys.readouterr().out
    cell = json.loads((tmp_path / "r.json").read_text())["cells"][0]
    iqm = stats.trim_mean(scores, 0.25)  # drops 100 and 2000
    assert cell["iqm"] == pytest.approx(iqm) == pytest.approx(450.0)
    assert scores.min() <= cell["iqm_ci_low"] < iqm < cell["iqm_ci_high"] <= scores.max()
    assert f"| {iqm:.1f} [{cell['iqm_ci_low']:.1f}, {cell['iqm_ci_high']:.1f}] |" in out
    # the fixed bootstrap seed: the same runs give the same interval
    assert report.iqm_with_ci(scores) == report.iqm_with_ci(scores) == (iqm, cell["iqm_ci_low"], cell["iqm_ci_high"])
    # more spread between the seeds, a wider interval
    _, low, high = report.iqm_with_ci(np.array([100.0, 300.0, 450.0, 600.0, 2000.0]))
    assert high - low > cell["iqm_ci_high"] - cell["iqm_ci_low"]


def test_csv_and_json_hold_the_tables_numbers(tmp_path, capsys):
    runs = tmp_path / "runs"
    scores = [1000.0, 2000.0, 3000.0, 4000.0, 5000.0]
    five_seeds(runs, scores, env_id="Walker2d-v5", exp_name="TD3")
    rows = list(csv.DictReader(run_report(capsys, runs, "--format", "csv").out.splitlines()))
    assert len(rows) == 1
    row = rows[0]
    assert (row["env_id"], row["exp_name"], row["seeds"], row["steps"]) == ("Walker2d-v5", "TD3", "5", "60000")
    assert float(row["score_mean"]) == pytest.approx(np.mean(scores))
    assert float(row["score_std"]) == pytest.approx(np.std(scores))
    assert float(row["iqm"]) == pytest.approx(stats.trim_mean(scores, 0.25))
    assert (row["paper_table"], float(row["paper_mean"]), float(row["paper_std"])) == ("1", 4266.04, 695.25)
    report.main([str(runs), "--json", str(tmp_path / "r.json")])
    capsys.readouterr()
    cell = json.loads((tmp_path / "r.json").read_text())["cells"][0]
    assert float(row["iqm_ci_low"]) == pytest.approx(cell["iqm_ci_low"])
    assert sorted(r["seed"] for r in cell["runs"]) == [1, 2, 3, 4, 5]
    assert [r["score"] for r in sorted(cell["runs"], key=lambda r: r["seed"])] == scores


@pytest.mark.parametrize("total, table", [(300_000, "Table 2, 300000: 3220.0 ± 566.0"),
                                          (2_000_000, "Table 1, 2000000: 4563.8 ± 294.3")])
def test_sac_is_matched_to_the_table_with_the_closest_step_count(tmp_path, capsys, total, table):
    runs = tmp_path / "runs"
    write_run(runs, "Walker2d-v5__SAC__1", [1.0] * 3, env_id="Walker2d-v5", exp_name="SAC", total_timesteps=total,
              eval_frequency=total // 3)
    assert table in run_report(capsys, runs).out


def test_plots_are_written_only_for_the_files_the_runs_have(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs, "a", [1.0, 2.0, 3.0])
    run_report(capsys, runs, "--out", tmp_path / "plain")
    assert sorted(p.name for p in (tmp_path / "plain").iterdir()) == ["learning_curves.png", "results.md"]

    for seed, folder in ((1, runs / "a"), (2, write_run(runs, "b", [2.0, 3.0, 4.0], seed=2))):
        write_csv(folder / "bias.csv", ["global_step", "q_mean", "mc_return_mean", "bias_mean", "bias_std",
                                        "normalized_bias_mean", "normalized_bias_std"],
                  [[s, 1.0, 0.5, 0.5 * seed, 0.1, 0.1 * seed, 0.01] for s in (5000, 10000, 15000)])
        write_csv(folder / "familiarity.csv", ["global_step", "index", "transition", "count", "familiarity"],
                  [[s, i, t, 1, f] for s, i, t, f in ((5000, 0, 0, 0.2), (10000, 0, 0, 0.5), (5000, 7, 7, 0.0),
                                                     (10000, 7, 12, 0.0), (15000, 7, 12, 0.1))])
    from torch.utils.tensorboard import SummaryWriter
    with SummaryWriter(str(runs / "a")) as writer:
        for step in (1000, 2000, 3000):
            writer.add_scalar("aeq/penalty", 0.1, step)
            writer.add_scalar("aeq/ensemble_mean_q", -step / 100, step)
    out = run_report(capsys, runs, "--out", tmp_path / "full")
    assert sorted(p.name for p in (tmp_path / "full").iterdir()) == [
        "bias.png", "familiarity.png", "learning_curves.png", "penalty_q.png", "results.md"]
    assert (tmp_path / "full" / "results.md").read_text() == out.out  # the table printed is the one written
    run = next(r for r in report.load_runs(runs, optional=True) if r.folder.name == "a")
    steps, values = run.optional["scalars"]["aeq/ensemble_mean_q"]  # read back through EventAccumulator
    assert list(steps) == [1000, 2000, 3000] and list(values) == pytest.approx([-10, -20, -30])


def test_mean_std_curve_averages_seeds_where_they_have_data():
    x, mean, std = report.mean_std_curve([(np.array([0, 10, 20]), np.array([0.0, 10.0, 20.0])),
                                          (np.array([0, 10]), np.array([2.0, 12.0]))])  # a run in progress
    assert list(x) == [0, 10, 20]
    assert list(mean) == [1.0, 11.0, 20.0] and list(std) == [1.0, 1.0, 0.0]


def test_run_in_progress_is_reported_with_its_step_count(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs, "HalfCheetah-v5__AEQ-TD3__1", [1.0] * 6, total_timesteps=50_000)  # at step 30000
    write_run(runs, "HalfCheetah-v5__AEQ-TD3__2", [3.0] * 10, seed=2, total_timesteps=52_000)  # done: last at 50000
    done_early = write_run(runs, "HalfCheetah-v5__AEQ-TD3__3", [2.0] * 2, seed=3, total_timesteps=50_000)
    (done_early / "final.json").write_text(json.dumps({"final_score": 2.0, "global_step": 10000}))
    res = run_report(capsys, runs)
    assert "| 3 | 10000 (1 in progress) | 2.0 ± 0.8 |" in res.out
    assert f"{runs / 'HalfCheetah-v5__AEQ-TD3__1'}: in progress (or stopped) at step 30000 of 50000" in res.err
    assert "__2" not in res.err and "__3" not in res.err


def test_truncated_last_line_is_dropped_with_a_warning(tmp_path, capsys):
    runs = tmp_path / "runs"
    folder = write_run(runs, "r", [10.0, 20.0])
    with open(folder / "evaluations.csv", "a") as f:
        f.write("15000,99")  # killed in the middle of a row
    res = run_report(capsys, runs)
    assert "| 1 | 10000 | 15.0 ± 0.0 |" in res.out
    assert f"warning: {folder / 'evaluations.csv'}: dropped 1 truncated or malformed row" in res.err


def test_folders_without_evaluations_are_skipped_with_a_warning(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs, "good", [5.0])
    no_csv = runs / "no_csv"
    no_csv.mkdir()
    (no_csv / "args.json").write_text((runs / "good" / "args.json").read_text())
    header_only = write_run(runs, "header_only", [])
    (runs / "good" / "notes").mkdir()  # a folder that is no run at all: ignored
    res = run_report(capsys, runs)
    assert "| HalfCheetah-v5 | AEQ-TD3 | 1 | 5000 |" in res.out
    assert f"warning: {no_csv}: no evaluations.csv: skipped" in res.err
    assert f"warning: {header_only}: no evaluations yet: skipped" in res.err
    assert "notes" not in res.err


@pytest.mark.parametrize("case", ["empty", "missing", "no evaluations"])
def test_nothing_to_report_is_a_one_line_error(tmp_path, case):
    runs = tmp_path / "runs"
    if case != "missing":
        runs.mkdir()
    if case == "no evaluations":
        write_run(runs, "r", [])
    proc = subprocess.run([sys.executable, str(REPORT), str(runs), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.splitlines()[-1] == (f"error: {runs} is not a folder" if case == "missing"
                                            else f"error: no run with evaluations under {runs}/")
    assert not (tmp_path / "out").exists()
