"""scripts/report.py on hand-written run folders (no training): the paper's table cells (per run the mean of its
last 10 evaluations, per cell mean ± std over seeds), what a cell holds (one configuration, each seed once,
unfinished runs left out or marked), the IQM and its bootstrap interval against an independent computation,
the paper's numbers against the paper's text, the CSV and JSON numbers, which figure files get written with
which rows and colours, and the bad inputs a user meets (empty or missing folder, a folder without args.json or
evaluations, a run killed mid-line, a duplicate seed)."""
import ast
import csv
import importlib.util
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from aeq_repro import figures, report_runs, tables
from aeq_repro.grid import VARIANTS
from aeq_utils import console, run_folder
from aeq_utils.flags import FREE_ON_RESUME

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
              eval_frequency=5000, args_json=True, finished=True, script="aeq_td3", **flags):
    """A run folder with evaluations every eval_frequency steps; total_timesteps defaults to the last one;
    final.json when finished; `flags` go into args.json too."""
    folder = runs / name
    folder.mkdir(parents=True)
    total = total_timesteps or len(returns) * eval_frequency
    if args_json:
        (folder / "args.json").write_text(json.dumps({"script": script, "args": {
            "env_id": env_id, "exp_name": exp_name, "seed": seed, "total_timesteps": total,
            "eval_frequency": eval_frequency, "run_name": name, "resume": None, **flags}}))
    write_csv(folder / "evaluations.csv", ["global_step", "return_mean", "return_std", "length_mean"],
              [[(k + 1) * eval_frequency, r, 0.0, 1000] for k, r in enumerate(returns)])
    if finished:
        (folder / "final.json").write_text(json.dumps({"final_score": float(np.mean(returns[-10:] or [0])),
                                                       "global_step": total, "wall_time_s": 1.0}))
    return folder


def run_report(capsys, *argv):
    report.main([str(a) for a in argv])
    return capsys.readouterr()


def row_of(out, env_id, label):
    return next(line for line in out.splitlines() if line.startswith(f"| {env_id} | {label} |"))


def five_seeds(runs, scores, **kw):
    """Five seeds whose last-10 averages are `scores` (two earlier evaluations are outside the last 10)."""
    for seed, score in enumerate(scores, 1):
        write_run(runs, f"HalfCheetah-v5__AEQ-TD3__{seed}", [-1e6, -1e6] + [score] * 10, seed=seed, **kw)


def test_cells_are_mean_and_std_over_seeds_of_last_ten_evaluations(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs, "HalfCheetah-v5__AEQ-TD3__1", list(range(12)), seed=1)  # last 10: 2..11, mean 6.5
    write_run(runs, "HalfCheetah-v5__AEQ-TD3__2", [100.0] * 12, seed=2)
    write_run(runs, "Hopper-v5__TD3__1", [1.0, 3.0], env_id="Hopper-v5", exp_name="TD3")
    out = run_report(capsys, runs).out
    scores = np.array([6.5, 100.0])
    cheetah = row_of(out, "HalfCheetah-v5", "AEQ-TD3")
    assert f"| 2 | 60000 | {scores.mean():.1f} ± {scores.std(ddof=1):.1f} |" in cheetah
    assert "Table 1, 2000000: 13212.8 ± 672.5" in cheetah  # the paper's cell beside it
    assert "| 1 | 10000 | 2.0 (one seed) | 2.0 (one seed) |" in row_of(out, "Hopper-v5", "TD3")


def test_groups_come_from_args_json_not_the_folder_name(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs, "sweep_a", [10.0] * 3, env_id="Ant-v5", exp_name="TD3", seed=1)
    write_run(runs, "sweep_b", [20.0] * 3, env_id="Ant-v5", exp_name="TD3", seed=2)
    assert "| Ant-v5 | TD3 | 2 | 15000 | 15.0 ± 7.1 |" in run_report(capsys, runs).out


# ---- what a cell holds ----

def test_a_trial_and_a_full_run_of_one_row_are_two_labelled_rows(tmp_path, capsys):
    """The issue's case: a 100k trial beside the 2M runs of the row is no extra seed of them."""
    runs = tmp_path / "runs"
    write_run(runs, "a/Hopper-v5__AEQ-TD3__1", [10.0] * 2, env_id="Hopper-v5", total_timesteps=100_000,
              eval_frequency=50_000)
    for seed in (1, 2):
        write_run(runs, f"b/Hopper-v5__AEQ-TD3__{seed}", [1000.0 * seed] * 40, env_id="Hopper-v5", seed=seed,
                  total_timesteps=2_000_000, eval_frequency=50_000)
    out = run_report(capsys, runs).out
    assert "| 1 | 100000 | 10.0 (one seed) |" in row_of(out, "Hopper-v5", "AEQ-TD3 [total_timesteps=100000]")
    assert "| 2 | 2000000 | 1500.0 ± 707.1 |" in row_of(out, "Hopper-v5", "AEQ-TD3 [total_timesteps=2000000]")
    assert "| Hopper-v5 | AEQ-TD3 |" not in out


def test_direct_runs_of_one_script_split_by_their_flags(tmp_path, capsys):
    """Runs without --exp-name are all named after the script: AEQ-TD3's and TD3's flags keep them apart, and
    each seed occurs once per configuration."""
    runs = tmp_path / "runs"
    for seed in (1, 2):
        write_run(runs, f"aeq_{seed}", [100.0 * seed] * 3, exp_name="aeq_td3", seed=seed, num_q=10, q_target="aeq")
        write_run(runs, f"td3_{seed}", [10.0 * seed] * 3, exp_name="aeq_td3", seed=seed, num_q=2, q_target="min")
    out = run_report(capsys, runs).out
    assert "| 2 | 15000 | 150.0 ± 70.7 |" in row_of(out, "HalfCheetah-v5", "aeq_td3 [num_q=10, q_target=aeq]")
    assert "| 2 | 15000 | 15.0 ± 7.1 |" in row_of(out, "HalfCheetah-v5", "aeq_td3 [num_q=2, q_target=min]")


def test_flags_that_do_not_change_the_learning_share_a_cell(tmp_path, capsys):
    runs = tmp_path / "runs"
    free = [{"checkpoint_frequency": 50_000, "save_model": False, "track": False},
            {"checkpoint_frequency": 100, "save_model": True, "track": True, "wandb_project_name": "x",
             "wandb_entity": "me"}]
    for seed, flags in enumerate(free, 1):
        write_run(runs, f"r{seed}", [10.0 * seed] * 3, seed=seed, **flags)
    assert "| HalfCheetah-v5 | AEQ-TD3 | 2 | 15000 | 15.0 ± 7.1 |" in run_report(capsys, runs).out
    assert set(FREE_ON_RESUME) - {"total_timesteps"} <= report_runs.NOT_CONFIGURATION
    assert "total_timesteps" not in report_runs.NOT_CONFIGURATION


def started(folder, when):
    """Sets args.json's start time (UTC), as a run writes it when it starts fresh."""
    saved = json.loads((folder / "args.json").read_text())
    (folder / "args.json").write_text(json.dumps({**saved, "started": when}))
    return folder


def test_a_seed_tried_twice_reports_the_newest_try_in_one_warning_and_strict_refuses(tmp_path, capsys):
    """The short try run twice: the row shows the newer try, one line names both, every row is printed, exit 0.
    The folders' path order is the reverse of their start order: the start time decides, not the path."""
    runs = tmp_path / "runs"
    newer = started(write_run(runs, "a/HalfCheetah-v5__AEQ-TD3__1", [12.0] * 3), "2026-12-22T09:00:00+00:00")
    older = started(write_run(runs, "b/HalfCheetah-v5__AEQ-TD3__1", [10.0] * 3), "2026-12-22T08:00:00+00:00")
    write_run(runs, "HalfCheetah-v5__AEQ-TD3__2", [20.0] * 3, seed=2)  # the row's other seed
    write_run(runs, "other/HalfCheetah-v5__AEQ-TD3__1", [12.0] * 3, total_timesteps=30_000)  # another config
    out, err = run_report(capsys, runs)
    assert [line for line in err.splitlines() if "seed 1" in line] == [
        f"warning: seed 1 of HalfCheetah-v5 AEQ-TD3 was run 2 times: the row keeps {newer}, the newest by "
        f"args.json's start time, and leaves out {older} (--strict refuses)"]
    assert "| HalfCheetah-v5 | AEQ-TD3 [total_timesteps=15000] | 2 | 15000 | 16.0 ± 5.7 " in out, out  # 12 and 20
    assert "| HalfCheetah-v5 | AEQ-TD3 [total_timesteps=30000] | 1 | 15000 | 12.0 " in out, out
    with pytest.raises(SystemExit) as e:
        report.main([str(runs), "--strict"])
    assert e.value.code == (f"error: {newer} and {older} are all seed 1 of one configuration (HalfCheetah-v5, "
                            "AEQ-TD3): a cell counts each seed once; move all but one of them out of the folder "
                            "reported")
    assert capsys.readouterr().out == ""


def test_a_crashed_newer_try_leaves_the_finished_older_one_in_its_row(tmp_path, capsys):
    runs = tmp_path / "runs"
    older = started(write_run(runs, "HalfCheetah-v5__AEQ-TD3__1__1700000000", [10.0] * 3), "2026-12-22T08:00:00Z")
    crashed = started(write_run(runs, "HalfCheetah-v5__AEQ-TD3__1__1800000000", [99.0], finished=False,
                                total_timesteps=15000), "2026-12-22T09:00:00Z")
    out, err = run_report(capsys, runs)
    assert "| HalfCheetah-v5 | AEQ-TD3 | 1 | 15000 | 10.0 " in row_of(out, "HalfCheetah-v5", "AEQ-TD3")
    assert f"the row keeps {older}, the newest by args.json's start time, and leaves out {crashed}" in err
    # --include-unfinished counts unfinished runs, so the newest try of all is kept, crashed or not
    out, err = run_report(capsys, runs, "--include-unfinished")
    assert "| 99.0 " in row_of(out, "HalfCheetah-v5", "AEQ-TD3")
    assert f"the row keeps {crashed}" in err


def test_tries_without_a_start_time_are_ordered_by_their_folder_names_time_then_by_path(tmp_path, capsys):
    # runs made before args.json recorded "started": the default name's unix time; without one, the last by path
    runs = tmp_path / "runs"
    newer = write_run(runs, "a/HalfCheetah-v5__AEQ-TD3__1__1800000000-2", [12.0] * 3)
    older = started(write_run(runs, "b/HalfCheetah-v5__AEQ-TD3__1__1900000000", [10.0] * 3),
                    "2026-12-22T08:00:00+00:00")  # 1766390400: before the other's 1800000000
    err = run_report(capsys, runs).err
    assert (f"the row keeps {newer}, the newest by start time (args.json's, or the folder name's where args.json "
            f"has none), and leaves out {older}") in err
    write_run(runs, "c/renamed", [14.0] * 3)  # no start time anywhere
    err = run_report(capsys, runs).err
    assert (f"the row keeps {runs / 'c/renamed'}, the newest by the last folder by path (one has no start time), "
            f"and leaves out {newer} and {older}") in err


def test_a_non_finite_return_leaves_its_run_out_of_its_cell_and_the_figures(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs, "HalfCheetah-v5__AEQ-TD3__1", [10.0, float("nan"), 12.0])
    write_run(runs, "HalfCheetah-v5__AEQ-TD3__2", [20.0] * 3, seed=2)
    out, err = run_report(capsys, runs, "--out", tmp_path / "report")
    assert [line for line in err.splitlines() if "nan" in line] == [
        f"warning: {runs / 'HalfCheetah-v5__AEQ-TD3__1'}: evaluations.csv holds a return of nan (step 10000): left "
        "out of its cell and the figures"]
    assert "| HalfCheetah-v5 | AEQ-TD3 | 1 | 15000 | 20.0 " in row_of(out, "HalfCheetah-v5", "AEQ-TD3")

def test_unfinished_runs_are_left_out_and_the_cell_says_so(tmp_path, capsys):
    runs = tmp_path / "runs"
    for seed in (1, 2, 3):
        write_run(runs, f"HalfCheetah-v5__AEQ-TD3__{seed}", [1000.0 * seed] * 4, seed=seed,
                  total_timesteps=2_000_000, eval_frequency=500_000)
    for seed in (4, 5):  # stopped at 500k of 2M: no final.json
        write_run(runs, f"HalfCheetah-v5__AEQ-TD3__{seed}", [9000.0], seed=seed, total_timesteps=2_000_000,
                  eval_frequency=500_000, finished=False)
    res = run_report(capsys, runs)
    assert "| 3 | 2000000 | 2000.0 ± 1000.0 (3 of 5 at 2M, 2 left out) |" in row_of(res.out, "HalfCheetah-v5", "AEQ-TD3")
    assert (f"warning: {runs / 'HalfCheetah-v5__AEQ-TD3__4'}: unfinished (last evaluation at step 500000 of "
            "2000000): left out (--include-unfinished counts it)") in res.err

    res = run_report(capsys, runs, "--include-unfinished")
    scores = np.array([1000.0, 2000.0, 3000.0, 9000.0, 9000.0])
    assert (f"| 5 | 500000 | {scores.mean():.1f} ± {scores.std(ddof=1):.1f} (3 of 5 at 2M) |"
            in row_of(res.out, "HalfCheetah-v5", "AEQ-TD3"))
    assert "counted (--include-unfinished)" in res.err


def test_a_cell_with_no_finished_run_keeps_its_row(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs, "r", [1.0], total_timesteps=300_000, finished=False)
    assert "| HalfCheetah-v5 | AEQ-TD3 | 0 | - | - (0 of 1 at 300k, 1 left out) | - |" in run_report(capsys, runs).out


def test_final_json_marks_a_finished_run(tmp_path, capsys):
    """The last evaluation at the budget is not enough (the run may have been killed before its final.json);
    final.json of an earlier budget neither (an extended run in progress)."""
    runs = tmp_path / "runs"
    write_run(runs, "a", [1.0] * 3, finished=False)  # evaluated at its budget, no final.json
    extended = write_run(runs, "b", [1.0] * 3, seed=2, total_timesteps=30_000)
    (extended / "final.json").write_text(json.dumps({"final_score": 1.0, "global_step": 15_000}))
    loaded = {r.folder.name: r.finished for r in report_runs.load_runs(runs)}
    assert loaded == {"a": False, "b": False}
    capsys.readouterr()


# ---- the IQM and its interval ----

def hand_bootstrap(scores, level, resamples, seed):
    """A percentile bootstrap of the 25%-trimmed mean written out here, with its own random stream."""
    rng = np.random.default_rng(seed)
    n = len(scores)
    draws = scores[rng.integers(0, n, size=(resamples, n))]
    iqms = stats.trim_mean(draws, 0.25, axis=1)
    return np.percentile(iqms, [100 * (1 - level) / 2, 100 * (1 + level) / 2])


def test_the_iqm_interval_is_a_95_percent_percentile_bootstrap_of_the_iqm(tmp_path, capsys):
    """report.py documents: 10,000 resamples, seed 0, percentile method, 95%, of scipy's trim_mean(0.25). The
    interval must be exactly what scipy gives with those settings (another level, statistic, resample count
    or seed draws other numbers) and, independently of scipy, close to a hand-written bootstrap. The settings
    checked here are written out, not read from report.py. (Changing report.py's CONFIDENCE_LEVEL to 0.90 fails
    this test: both comparisons.)"""
    scores = np.array([120.0, 380.0, 410.0, 470.0, 520.0, 610.0, 700.0, 1900.0])
    iqm, low, high = tables.iqm_with_ci(scores)
    assert iqm == pytest.approx(stats.trim_mean(scores, 0.25)) == pytest.approx(np.mean(scores[2:6]))
    expected = stats.bootstrap((scores,), lambda x, axis: stats.trim_mean(x, 0.25, axis=axis), n_resamples=10_000,
                               confidence_level=0.95, method="percentile", rng=np.random.default_rng(0))
    assert (low, high) == pytest.approx((expected.confidence_interval.low, expected.confidence_interval.high),
                                        rel=1e-12)

    by_hand = hand_bootstrap(scores, 0.95, 200_000, seed=12345)
    narrower = hand_bootstrap(scores, 0.90, 200_000, seed=12345)
    of_the_mean = np.percentile(np.mean(scores[np.random.default_rng(1).integers(0, 8, (200_000, 8))], axis=1),
                                [2.5, 97.5])
    tolerance = 8.0  # the Monte-Carlo error of 10,000 resamples; each alternative below is further off
    assert (low, high) == pytest.approx(tuple(by_hand), abs=tolerance)
    assert abs(narrower[0] - by_hand[0]) + abs(narrower[1] - by_hand[1]) > 4 * tolerance
    assert abs(of_the_mean[0] - by_hand[0]) + abs(of_the_mean[1] - by_hand[1]) > 4 * tolerance

    # the cell shows it, and the fixed seed gives the same interval every time
    for seed, score in enumerate(scores, 1):
        write_run(tmp_path / "runs", f"r{seed}", [score] * 3, seed=seed)
    out = run_report(capsys, tmp_path / "runs").out
    assert f"| {iqm:.1f} [{low:.1f}, {high:.1f}] |" in out
    assert tables.iqm_with_ci(scores) == (iqm, low, high)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_below_five_seeds_a_cell_shows_the_seeds_range_and_no_bootstrap_interval(tmp_path, capsys, n):
    """Issue 19: at 3 seeds the percentile bootstrap of the IQM had 10 distinct resamples and was about the
    seeds' [min, max], printed as a "95% CI"; the ± was the population sd. Now: the sample sd (n - 1), labelled,
    and below 5 seeds the seeds' range, named as such."""
    scores = [100.0, 250.0, 400.0, 900.0][:n]
    for seed, score in enumerate(scores, 1):
        write_run(tmp_path / "runs", f"r{seed}", [score] * 3, seed=seed)
    out = run_report(capsys, tmp_path / "runs", "--json", tmp_path / "r.json").out
    assert "| score (mean ± sample sd) | IQM [95% bootstrap CI; the seeds' range below 5 seeds] |" in out
    iqm = stats.trim_mean(scores, 0.25)
    assert (f"| {np.mean(scores):.1f} ± {np.std(scores, ddof=1):.1f} | {iqm:.1f} (range {min(scores):.1f} to "
            f"{max(scores):.1f}) |") in row_of(out, "HalfCheetah-v5", "AEQ-TD3")
    [cell] = json.loads((tmp_path / "r.json").read_text())["cells"]
    assert cell["iqm_ci_low"] is None and cell["iqm_ci_high"] is None
    assert cell["score_std"] == pytest.approx(np.std(scores, ddof=1))


def test_more_spread_between_the_seeds_a_wider_interval():
    _, low, high = tables.iqm_with_ci(np.array([100.0, 400.0, 450.0, 500.0, 2000.0]))
    _, wide_low, wide_high = tables.iqm_with_ci(np.array([100.0, 300.0, 450.0, 600.0, 2000.0]))
    assert wide_high - wide_low > high - low


# ---- the paper's numbers ----

# Read off the paper's text (/work/shared/paper/aeq-ijcai23-extracted.txt), not off scripts/paper_results.csv:
# a typo in the CSV must not be locked in by a test that reads the CSV.
PAPER_TEXT_CELLS = [
    # Table 1 (2M steps): "Half Cheetah-v2 ... 13212.75 672.51" (AEQ-TD3, the last column)
    ("HalfCheetah-v5", "AEQ-TD3", 2_000_000, "Table 1, 2000000: 13212.8 ± 672.5"),
    # Table 1: "Walker2d-v2 1816.40 1238.28 4563.80 294.28 4266.04 695.25 ..." (PPO, SAC, TD3)
    ("Walker2d-v5", "TD3", 2_000_000, "Table 1, 2000000: 4266.0 ± 695.2"),
    # Table 1: "Swimmer-v2 ... 137.82 8.74 128.46 14.11" (AEQ-TD3 N=2, AEQ-TD3)
    ("Swimmer-v5", "AEQ-TD3-N2", 2_000_000, "Table 1, 2000000: 137.8 ± 8.7"),
    # Table 2 (0.3M steps): "Ant-v2 2785 947 2603 1348 5561 767 4722 567 6005 103" (SAC ... AEQ-SAC)
    ("Ant-v5", "AEQ-SAC", 300_000, "Table 2, 300000: 6005.0 ± 103.0"),
    ("Ant-v5", "REDQ", 300_000, "Table 2, 300000: 5561.0 ± 767.0"),
]


@pytest.mark.parametrize("env_id, exp_name, total, shown", PAPER_TEXT_CELLS)
def test_the_paper_cells_match_the_papers_text(tmp_path, capsys, env_id, exp_name, total, shown):
    runs = tmp_path / "runs"
    write_run(runs, "r", [1.0] * 3, env_id=env_id, exp_name=exp_name, total_timesteps=total,
              eval_frequency=total // 3, script="aeq_sac" if "SAC" in exp_name or exp_name == "REDQ" else "aeq_td3")
    assert shown in row_of(run_report(capsys, runs).out, env_id, exp_name)


def test_the_csv_matches_the_paper_text_to_two_decimals():
    paper = tables.paper_results()
    assert (1, 2_000_000, 13212.75, 672.51) in paper[("HalfCheetah", "AEQ-TD3")]
    assert (1, 2_000_000, 4266.04, 695.25) in paper[("Walker2d", "TD3")]
    assert (1, 2_000_000, 137.82, 8.74) in paper[("Swimmer", "AEQ-TD3-N2")]
    assert (2, 300_000, 6005.0, 103.0) in paper[("Ant", "AEQ-SAC")]


def test_csv_and_json_hold_the_tables_numbers(tmp_path, capsys):
    runs = tmp_path / "runs"
    scores = [1000.0, 2000.0, 3000.0, 4000.0, 5000.0]
    five_seeds(runs, scores, env_id="Walker2d-v5", exp_name="TD3")
    rows = list(csv.DictReader(run_report(capsys, runs, "--format", "csv").out.splitlines()))
    assert len(rows) == 1
    row = rows[0]
    assert (row["env_id"], row["exp_name"], row["seeds"], row["steps"]) == ("Walker2d-v5", "TD3", "5", "60000")
    assert float(row["score_mean"]) == pytest.approx(np.mean(scores))
    assert float(row["score_std"]) == pytest.approx(np.std(scores, ddof=1))  # the sample sd
    assert float(row["iqm"]) == pytest.approx(stats.trim_mean(scores, 0.25))
    assert (row["paper_table"], float(row["paper_mean"]), float(row["paper_std"])) == ("1", 4266.04, 695.25)
    report.main([str(runs), "--json", str(tmp_path / "r.json")])
    capsys.readouterr()
    cell = json.loads((tmp_path / "r.json").read_text())["cells"][0]
    assert float(row["iqm_ci_low"]) == pytest.approx(cell["iqm_ci_low"])
    assert sorted(r["seed"] for r in cell["runs"]) == [1, 2, 3, 4, 5]
    assert [r["score"] for r in sorted(cell["runs"], key=lambda r: r["seed"])] == scores
    assert (cell["budget"], cell["at_budget"], cell["left_out"], cell["label"]) == (60000, 5, 0, "TD3")


def with_versions(folder, *entries):
    saved = json.loads((folder / "args.json").read_text())
    saved["versions"] = [{"from_step": step, "torch": "2.13.0+cpu", "gymnasium": "1.4.0", "mujoco": mujoco,
                          "numpy": "2.4.6", "commit": commit} for step, mujoco, commit in entries]
    (folder / "args.json").write_text(json.dumps(saved))
    return folder


def test_a_cell_of_runs_under_other_library_versions_is_pooled_and_said(tmp_path, capsys):
    # one configuration, so one cell; the warning and report.json tell which run a same-seed rerun needs what for
    runs = tmp_path / "runs"
    with_versions(write_run(runs, "Hopper-v5__TD3__1", [1.0] * 3, env_id="Hopper-v5", exp_name="TD3", seed=1),
                  (0, "4.0.1", "aaa"))
    with_versions(write_run(runs, "Hopper-v5__TD3__2", [2.0] * 3, env_id="Hopper-v5", exp_name="TD3", seed=2),
                  (0, "4.0.1", "bbb"), (10000, "4.1.0", "bbb"))
    out = run_report(capsys, runs, "--json", tmp_path / "r.json")
    [line] = [line for line in out.err.splitlines() if "versions" in line]
    assert line.startswith("warning: Hopper-v5 TD3: its runs were made under different library versions")
    assert "mujoco 4.0.1" in line and "mujoco 4.1.0" in line
    [cell] = json.loads((tmp_path / "r.json").read_text())["cells"]
    assert cell["seeds"] == 2
    assert [[v["mujoco"] for v in r["versions"]] for r in cell["runs"]] == [["4.0.1"], ["4.0.1", "4.1.0"]]


def test_runs_under_one_set_of_library_versions_but_other_commits_raise_no_warning(tmp_path, capsys):
    runs = tmp_path / "runs"
    for seed, commit in ((1, "aaa"), (2, "bbb")):
        with_versions(write_run(runs, f"Hopper-v5__TD3__{seed}", [1.0] * 3, env_id="Hopper-v5", exp_name="TD3",
                                seed=seed), (0, "4.1.0", commit))
    assert "versions" not in run_report(capsys, runs).err


def test_a_cell_of_runs_made_on_other_machines_is_said_and_old_runs_without_a_machine_load(tmp_path, capsys):
    # the same seed gives other numbers on another CPU or kernel set: a cell that pools them says so
    runs = tmp_path / "runs"
    for seed, cpu, capability in ((1, "AMD EPYC", "AVX2"), (2, "Intel(R) Xeon(R) Platinum", "AVX512"), (3, "", "")):
        folder = with_versions(write_run(runs, f"Hopper-v5__TD3__{seed}", [1.0] * 3, env_id="Hopper-v5",
                                         exp_name="TD3", seed=seed), (0, "4.1.0", "aaa"))
        if cpu:  # seed 3: a run made before args.json recorded its machine
            saved = json.loads((folder / "args.json").read_text())
            saved["versions"][0] |= {"device": "cpu", "cpu": cpu, "cpu_capability": capability, "torch_threads": 1}
            (folder / "args.json").write_text(json.dumps(saved))
    out = run_report(capsys, runs)
    assert row_of(out.out, "Hopper-v5", "TD3")
    assert [line for line in out.err.splitlines() if "machines" in line] == [
        "warning: Hopper-v5 TD3: its runs were made on different machines (cpu on AMD EPYC (AVX2, 1 torch thread) | "
        "cpu on Intel(R) Xeon(R) Platinum (AVX512, 1 torch thread)); args.json's \"versions\" says which run used "
        "which"]
    assert "versions" not in out.err.replace("\"versions\"", "")  # one set of libraries: no libraries' warning


@pytest.mark.parametrize("total, table", [(300_000, "Table 2, 300000: 3220.0 ± 566.0"),
                                          (2_000_000, "Table 1, 2000000: 4563.8 ± 294.3")])
def test_sac_is_matched_to_the_table_with_the_closest_step_count(tmp_path, capsys, total, table):
    runs = tmp_path / "runs"
    write_run(runs, "Walker2d-v5__SAC__1", [1.0] * 3, env_id="Walker2d-v5", exp_name="SAC", total_timesteps=total,
              eval_frequency=total // 3, script="aeq_sac")
    assert table in run_report(capsys, runs).out


def test_a_short_sac_row_on_a_task_table_2_lacks_has_no_paper_cell(tmp_path, capsys):
    """Table 2's SAC at 10k steps on Hopper: the closest table in steps, Table 2, has no Hopper cell, and Table 1's
    2M-step one is no reference for it."""
    runs = tmp_path / "runs"
    write_run(runs, "Hopper-v5__SAC__1", [1.0] * 3, env_id="Hopper-v5", exp_name="SAC", total_timesteps=10_000,
              eval_frequency=500, script="aeq_sac")
    assert row_of(run_report(capsys, runs).out, "Hopper-v5", "SAC").endswith("| - |")
    shutil.rmtree(runs)
    write_run(runs, "Hopper-v5__SAC__1", [1.0] * 3, env_id="Hopper-v5", exp_name="SAC", total_timesteps=2_000_000,
              eval_frequency=500_000, script="aeq_sac")  # at 2M steps it is Table 1's row
    assert "Table 1, 2000000" in row_of(run_report(capsys, runs).out, "Hopper-v5", "SAC")


def test_a_budget_suffix_names_the_papers_row_at_that_budget(tmp_path, capsys):
    """scripts/sweep.py names Table 1's SAC SAC-2M (its folders would collide with Table 2's SAC otherwise)."""
    runs = tmp_path / "runs"
    write_run(runs, "Walker2d-v5__SAC-2M__1", [1.0] * 3, env_id="Walker2d-v5", exp_name="SAC-2M",
              total_timesteps=30_000, eval_frequency=10_000, script="aeq_sac")  # a short trial of the 2M-step row
    assert "Table 1, 2000000: 4563.8 ± 294.3" in row_of(run_report(capsys, runs).out, "Walker2d-v5", "SAC-2M")


def test_folders_the_sweep_moved_aside_are_no_seeds(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs, "HalfCheetah-v5__AEQ-TD3__1", [10.0])
    failed = write_run(runs, "HalfCheetah-v5__AEQ-TD3__1.failed-1", [1000.0])  # same args.json, same seed
    mismatched = write_run(runs, "HalfCheetah-v5__AEQ-TD3__1.mismatched-2", [1000.0])
    res = run_report(capsys, runs)
    assert "| HalfCheetah-v5 | AEQ-TD3 | 1 | 5000 | 10.0 (one seed) |" in res.out
    for folder in (failed, mismatched):
        assert f"warning: {folder}: an earlier attempt that scripts/sweep.py moved aside: skipped" in res.err
    assert "| 1 | 5000 | 1000.0 (one seed) |" in run_report(capsys, mismatched).out  # named itself, it is reported


# ---- figures ----

def spy_figures(monkeypatch):
    """{file name: [[(label, colour, line style), ...] per axis]} of every figure report.py saves."""
    import matplotlib.colors

    seen = {}
    original = figures.save

    def save(plt, fig, path, title):
        seen[Path(path).name] = [[(line.get_label(), matplotlib.colors.to_hex(line.get_color()), line.get_linestyle())
                                  for line in ax.get_lines() if not line.get_label().startswith("_")]
                                 for ax in fig.axes if ax.get_visible()]
        return original(plt, fig, path, title)

    monkeypatch.setattr(figures, "save", save)
    return seen


def write_bias(folder):
    write_csv(folder / "bias.csv", ["global_step", "q_mean", "mc_return_mean", "bias_mean", "bias_std",
                                    "normalized_bias_mean", "normalized_bias_std"],
              [[s, 1.0, 0.5, 0.5, 0.1, 0.1, 0.01] for s in (5000, 10000, 15000)])
    return folder


def test_a_panel_that_mixes_ensemble_sizes_or_machines_says_each_lines_own(tmp_path, capsys, monkeypatch):
    """Fig. 6's Hopper panel held N = 2 and N = 10 rows without a word: a line's label names its N where its panel
    mixes them, and its machine where the panel's runs were made on different ones."""
    runs = tmp_path / "runs"
    for row, num_q, cpu in (("AEQ-TD3", 10, "AMD EPYC"), ("TD3", 2, "Intel(R) Xeon(R) Platinum")):
        folder = write_bias(write_run(runs, f"Hopper-v5__{row}__1", [1.0] * 3, env_id="Hopper-v5", exp_name=row,
                                      num_q=num_q))
        with_versions(folder, (0, "4.1.0", "aaa"))
        saved = json.loads((folder / "args.json").read_text())
        saved["versions"][0] |= {"device": "cpu", "cpu": cpu, "cpu_capability": "AVX2", "torch_threads": 1}
        (folder / "args.json").write_text(json.dumps(saved))
    seen = spy_figures(monkeypatch)
    run_report(capsys, runs, "--out", tmp_path / "out")
    assert {label for label, _, _ in seen["fig6_bias_td3.png"][0]} == {
        "AEQ-TD3 (N = 10, cpu on AMD EPYC (AVX2, 1 torch thread), 1 seed)",
        "TD3 (N = 2, cpu on Intel(R) Xeon(R) Platinum (AVX2, 1 torch thread), 1 seed)"}


def test_each_table_and_figure_gets_its_own_file_with_fixed_colours(tmp_path, capsys, monkeypatch):
    runs = tmp_path / "runs"
    td3 = dict(eval_frequency=5000)
    for env in ("Hopper-v5", "Ant-v5"):
        for row in ("AEQ-TD3", "TD3"):
            write_bias(write_run(runs, f"{env}__{row}__1", [1.0, 2.0, 3.0], env_id=env, exp_name=row, **td3))
        write_run(runs, f"{env}__SAC-2M__1", [1.0, 2.0, 3.0], env_id=env, exp_name="SAC-2M", script="aeq_sac")
    write_run(runs, "trial/Hopper-v5__AEQ-TD3__1", [1.0, 2.0], env_id="Hopper-v5", total_timesteps=10_000)
    write_run(runs, "Ant-v5__TD3-Min-10__1", [1.0, 2.0, 3.0], env_id="Ant-v5", exp_name="TD3-Min-10")
    for row in ("AEQ-SAC", "REDQ"):
        write_bias(write_run(runs, f"Ant-v5__{row}__1", [1.0, 2.0, 3.0], env_id="Ant-v5", exp_name=row,
                             script="aeq_sac"))
    for b, s in (("0.1", "0.5"), ("0.5", "0.7")):
        write_run(runs, f"HalfCheetah-v5__AEQ-TD3-bb{b}-bs{s}__1", [1.0, 2.0, 3.0], exp_name=f"AEQ-TD3-bb{b}-bs{s}",
                  beta_b=float(b), beta_s=float(s))
    for row in ("AEQ-TD3", "TD3"):
        write_run(runs, f"HalfCheetah-v5__{row}__1", [1.0, 2.0, 3.0], exp_name=row)
    write_run(runs, "mine_td3", [1.0, 2.0, 3.0], env_id="Ant-v5", exp_name="my-idea")
    write_run(runs, "mine_sac", [1.0, 2.0, 3.0], env_id="Ant-v5", exp_name="my-sac-idea", script="aeq_sac")
    seen = spy_figures(monkeypatch)
    run_report(capsys, runs, "--out", tmp_path / "out")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted([*seen, "results.md"])
    assert sorted(seen) == ["custom_curves_sac.png", "custom_curves_td3.png", "fig1_table1_curves.png",
                            "fig2_table2_curves.png", "fig6_bias_td3.png", "fig7_bias_sac.png", "fig8_betas.png",
                            "table3_curves.png"]

    def rows(name):
        return {label.split(" (")[0] for ax in seen[name] for label, _, _ in ax}

    assert rows("fig1_table1_curves.png") == {"AEQ-TD3 [total_timesteps=10000]", "AEQ-TD3 [total_timesteps=15000]",
                                              "AEQ-TD3", "TD3", "SAC-2M"}
    assert rows("fig2_table2_curves.png") == {"AEQ-SAC", "REDQ"}
    assert rows("table3_curves.png") == {"TD3-Min-10", "AEQ-TD3", "TD3"}  # Ant only: where the ablations are
    assert len(seen["table3_curves.png"]) == 1
    assert rows("fig6_bias_td3.png") == {"AEQ-TD3 [total_timesteps=15000]", "AEQ-TD3", "TD3"}
    assert rows("fig7_bias_sac.png") == {"AEQ-SAC", "REDQ"}  # SAC's bias never on TD3's axes
    assert rows("custom_curves_td3.png") == {"my-idea"} and rows("custom_curves_sac.png") == {"my-sac-idea"}
    # Fig. 8: the beta_b panel and the beta_s panel, AEQ-TD3 in both, TD3's final score dash-dotted
    (a, b) = seen["fig8_betas.png"]
    assert {l.split(" (")[0] for l, _, _ in a} == {"AEQ-TD3-bb0.1-bs0.5", "AEQ-TD3", "TD3 final score"}
    assert {l.split(" (")[0] for l, _, _ in b} == {"AEQ-TD3-bb0.5-bs0.7", "AEQ-TD3", "TD3 final score"}
    assert next(style for l, _, style in a if l == "TD3 final score") == "-."

    # one colour per row name in every figure; two configurations of a row differ by line style
    colours = {}
    for axes in seen.values():
        for ax in axes:
            for label, colour, _ in ax:
                colours.setdefault(label.split(" [")[0].split(" (")[0].removesuffix(" final score"), set()).add(colour)
    assert all(len(c) == 1 for c in colours.values()), colours
    assert colours["TD3"] == {VARIANTS["TD3"].color} and colours["AEQ-TD3"] == {VARIANTS["AEQ-TD3"].color}
    hopper = next(ax for ax in seen["fig1_table1_curves.png"] if any("10000" in l for l, _, _ in ax))
    assert len({style for label, _, style in hopper if label.startswith("AEQ-TD3 [")}) == 2
    # TD3-script and SAC-script runs share an axis only in fig1 (the paper's Fig. 1 has SAC beside TD3)
    scripts = {"SAC-2M": "sac", "AEQ-SAC": "sac", "REDQ": "sac", "my-sac-idea": "sac"}
    for name, axes in seen.items():
        if name != "fig1_table1_curves.png":
            for ax in axes:
                assert len({scripts.get(l.split(" [")[0].split(" (")[0], "td3") for l, _, _ in ax}) <= 1, name


def test_every_variant_of_the_sweep_has_its_own_colour():
    colours = {v.color for v in VARIANTS.values()}
    assert len(colours) == len(VARIANTS)
    # another name: always the same colour, none of the paper's rows'
    assert figures.row_color("my-idea") == figures.row_color("my-idea") in figures.FALLBACK_COLORS
    assert not set(figures.FALLBACK_COLORS) & colours


def test_plots_are_written_only_for_the_files_the_runs_have(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs, "a", [1.0, 2.0, 3.0])
    run_report(capsys, runs, "--out", tmp_path / "plain")
    assert sorted(p.name for p in (tmp_path / "plain").iterdir()) == ["fig1_table1_curves.png", "results.md"]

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
        "fig1_table1_curves.png", "fig4_familiarity.png", "fig5_penalty_q_td3.png", "fig6_bias_td3.png",
        "results.md"]
    assert (tmp_path / "full" / "results.md").read_text() == out.out  # the table printed is the one written
    run = next(r for r in report_runs.load_runs(runs, optional=True) if r.folder.name == "a")
    steps, values = run.optional["scalars"]["aeq/ensemble_mean_q"]  # read back through EventAccumulator
    assert list(steps) == [1000, 2000, 3000] and list(values) == pytest.approx([-10, -20, -30])


def test_mean_std_curve_averages_seeds_where_they_have_data():
    x, mean, std = figures.mean_std_curve([(np.array([0, 10, 20]), np.array([0.0, 10.0, 20.0])),
                                          (np.array([0, 10]), np.array([2.0, 12.0]))])  # a run in progress
    assert list(x) == [0, 10, 20]
    # the sample sd, and 0 where one curve has data
    assert list(mean) == [1.0, 11.0, 20.0] and list(std) == pytest.approx([math.sqrt(2), math.sqrt(2), 0.0])


# ---- bad inputs ----

def test_truncated_last_line_is_dropped_with_a_warning(tmp_path, capsys):
    runs = tmp_path / "runs"
    folder = write_run(runs, "r", [10.0, 20.0])
    with open(folder / "evaluations.csv", "a") as f:
        f.write("15000,99")  # killed in the middle of a row
    res = run_report(capsys, runs)
    assert "| 1 | 10000 | 15.0 (one seed) |" in res.out
    assert f"warning: {folder / 'evaluations.csv'}: dropped 1 truncated or malformed row" in res.err


def test_folders_without_args_json_or_evaluations_are_skipped_with_a_warning(tmp_path, capsys):
    runs = tmp_path / "runs"
    write_run(runs, "good", [5.0])
    no_csv = runs / "no_csv"
    no_csv.mkdir()
    (no_csv / "args.json").write_text((runs / "good" / "args.json").read_text())
    header_only = write_run(runs, "header_only", [], seed=3)
    no_args = write_run(runs, "Hopper-v5__TD3__1__102", [1.0, 3.0], args_json=False)  # an old folder: no run
    (runs / "good" / "notes").mkdir()  # a folder that is no run at all: ignored
    res = run_report(capsys, runs)
    assert "| HalfCheetah-v5 | AEQ-TD3 | 1 | 5000 |" in res.out and "Hopper" not in res.out
    assert f"warning: {no_csv}: no evaluations.csv: skipped" in res.err
    assert f"warning: {header_only}: no evaluations yet: skipped" in res.err
    assert f"warning: {no_args}: no args.json: not a run, skipped" in res.err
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


def test_the_reports_help_loads_no_torch():
    """Issue 19: report.py loaded scripts/sweep.py, so torch, gymnasium and submitit, for four constants."""
    code = ("import runpy, sys; sys.argv = ['report.py', '--help']\n"
            "try:\n    runpy.run_path(%r, run_name='__main__')\n"
            "except SystemExit:\n    pass\nprint(sorted(m for m in ('torch', 'gymnasium', 'submitit') if m in sys.modules))"
            % str(REPORT))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.stdout.splitlines()[-1] == "[]", proc.stdout + proc.stderr
    assert "usage:" in proc.stdout


# the owner of each file name: run_folder.py a run folder's, sweep_files.py runs/sweep/'s, console.py the [status] line
OWNED_NAMES = {"aeq_utils/run_folder.py": {run_folder.ARGS, run_folder.EVALUATIONS, run_folder.FINAL, run_folder.CHECKPOINT,
                                           run_folder.BIAS, run_folder.FAMILIARITY, run_folder.MUJOCO_WARNINGS,
                                           run_folder.VIDEOS, ".lock", ".cleanrl_model"},
               "aeq_repro/sweep_files.py": {"sweep", "submitit", ".now", ".log", ".attempts.jsonl", ".alive", ".job",
                                            ".stop", ".lock"},
               "aeq_utils/console.py": {console.STATUS.strip()}}
# the keys of final.json and args.json (run_folder.py's; the checkpoint's loop has a wall_time_s of its own) and of a
# checkpoint (checkpoint.py's) that no other module reads
OWNED_KEYS = {"aeq_utils/run_folder.py": {"final_score", "wall_time_s", "versions", "started"},
              "aeq_utils/training_run.py": {"wall_time_s"}, "aeq_utils/checkpoint.py": {"rng"}}
ROW, ROWS = {"row", "line", "fields", "r"}, {"rows", "lines", "eval_rows", "evaluations"}  # a CSV row, a list of them


def by_position(node):
    """Whether `node` reads a CSV row's field by its position: row[1], eval_rows[-1][0]."""
    index = node.slice.operand if isinstance(node.slice, ast.UnaryOp) else node.slice
    if not (isinstance(index, ast.Slice) or isinstance(index, ast.Constant) and isinstance(index.value, int)):
        return False
    of = node.value
    if isinstance(of, ast.Subscript):  # an element of a list of rows
        return (getattr(of.value, "id", None) or getattr(of.value, "attr", None)) in ROWS
    return getattr(of, "id", None) in ROW


def project_sources():
    folders = ("aeq_utils", "aeq_repro", "scripts", "theory", "benchmarks")
    return [ROOT / "aeq_td3.py", ROOT / "aeq_sac.py"] + [p for f in folders for p in (ROOT / f).glob("*.py")]


def test_only_the_owners_spell_the_run_folders_and_the_sweeps_file_names_or_read_their_layouts():
    """Issues 26 and 35: each fact of a run folder and of runs/sweep/ has one owner module. A file name spelled again
    elsewhere (a string that is the name, or a path or an f-string's part ending in it), a key of args.json, final.json
    or a checkpoint read raw, or a CSV row read by position would go on reading the old layout after its owner changes
    it; messages may name the files in prose."""
    found = []
    sources = project_sources()
    for path in sources:
        where = str(path.relative_to(ROOT))
        names = set().union(*(v for k, v in OWNED_NAMES.items() if k != where)) - OWNED_NAMES.get(where, set())
        keys = set().union(*(v for k, v in OWNED_KEYS.items() if k != where)) - OWNED_KEYS.get(where, set())
        tree = ast.parse(path.read_text())
        docstrings = {id(node.value) for node in ast.walk(tree) if isinstance(node, ast.Expr)}  # Args' field docs too
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
                found += [f"{where}:{node.lineno}: spells {name}" for name in names
                          if node.value.strip() == name or node.value.endswith("/" + name)]
            key = None
            if isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Constant):
                key = node.slice.value
            elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get"
                  and node.args and isinstance(node.args[0], ast.Constant)):
                key = node.args[0].value
            if key in keys:
                found.append(f"{where}:{node.lineno}: reads the key {key!r}")
            if isinstance(node, ast.Subscript) and by_position(node):
                found.append(f"{where}:{node.lineno}: a CSV row's field by position")
    assert len(sources) > 30 and not found, found
