"""The committed evidence in results/: what results/README.md promises a visitor, that
`python scripts/report.py results/runs --out results --json results/report.json` regenerates the committed table,
familiarity table and numbers from the committed run folders, and that those folders hold only the small files
(no checkpoints, no TensorBoard events). Fails when a run's files are missing from git (a .gitignore that swallows
results/runs), when the code's report no longer gives the committed numbers, or when the README's table is stale."""
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results"
SMALL_FILES = {"args.json", "evaluations.csv", "bias.csv", "familiarity.csv", "final.json"}
INSTRUMENT_FILES = {"bias.csv", "familiarity.csv"}  # where the run measured them (AEQ-SAC's runs track no slots)


def test_every_run_the_report_counts_is_committed_with_only_its_small_files():
    committed = subprocess.run(["git", "ls-files", "results/runs"], cwd=ROOT, capture_output=True, text=True)
    if committed.returncode != 0:
        pytest.skip("not a git checkout")
    in_git = {}
    for path in committed.stdout.split():
        run, name = Path(path).parts[2], Path(path).name
        in_git.setdefault(run, set()).add(name)
    counted = {Path(run["folder"]).name for cell in json.loads((RESULTS / "report.json").read_text())["cells"]
               for run in cell["runs"]}
    assert counted, "results/report.json counts no run"
    assert set(in_git) == counted, "results/runs in git differs from the runs results/report.json counts"
    for run, names in in_git.items():
        assert SMALL_FILES - INSTRUMENT_FILES <= names <= SMALL_FILES, f"results/runs/{run} holds {sorted(names)}"
    # and a new run's small files would be committed too: .gitignore's runs/ must not swallow results/runs
    # (files already in git stay tracked whatever .gitignore says, so ask git about the paths themselves)
    ignored = subprocess.run(["git", "check-ignore", "--no-index", *committed.stdout.split()], cwd=ROOT,
                             capture_output=True, text=True).stdout.split()
    assert ignored == [], f".gitignore ignores {ignored[:3]}: results/runs would not be committed"


def test_the_report_regenerates_the_committed_tables_and_numbers(tmp_path):
    out = tmp_path / "results"
    subprocess.run([sys.executable, "scripts/report.py", "results/runs", "--out", str(out),
                    "--json", str(out / "report.json")], cwd=ROOT, check=True, capture_output=True)
    for name in ("results.md", "familiarity_theory.md"):
        assert (out / name).read_text() == (RESULTS / name).read_text(), f"results/{name} is stale"
    assert json.loads((out / "report.json").read_text()) == json.loads((RESULTS / "report.json").read_text())
    for figure in ("fig1_table1_curves.png", "table3_curves.png", "fig4_familiarity.png", "fig4_counts_theory.png",
                   "fig6_bias_td3.png", "fig2_table2_curves.png", "fig7_bias_sac.png"):
        assert (out / figure).stat().st_size > 0 and (RESULTS / figure).exists(), figure


def test_the_readme_shows_the_reports_tables():
    readme = (RESULTS / "README.md").read_text()
    for name in ("results.md", "familiarity_theory.md"):
        table = [line for line in (RESULTS / name).read_text().splitlines() if line.startswith("|")]
        assert table and "\n".join(table) in readme, f"results/README.md's table is not results/{name}'s"


def test_the_readmes_title_names_every_row_and_its_text_counts_every_run():
    """A row or run committed without the README saying so fails: each row name is in its title, and "N runs"
    (the committed number) in its text."""
    readme = (RESULTS / "README.md").read_text()
    folders = [p for p in (RESULTS / "runs").iterdir() if p.is_dir()]
    rows = {json.loads((folder / "args.json").read_text())["args"]["exp_name"] for folder in folders}
    title = readme.splitlines()[0]
    assert all(re.search(rf"(?<![\w-]){re.escape(row)}(?![\w-])", title) for row in rows), (sorted(rows), title)
    assert f"{len(folders)} runs" in readme, f"results/README.md does not say {len(folders)} runs"


def test_the_runs_of_a_row_finished_their_budget_and_differ_only_in_their_seed():
    """One configuration per row: the runs of a row differ in their seed only."""
    rows = {}
    for folder in sorted(p for p in (RESULTS / "runs").iterdir() if p.is_dir()):
        args = json.loads((folder / "args.json").read_text())["args"]
        assert json.loads((folder / "final.json").read_text())["global_step"] == args["total_timesteps"], folder.name
        key = (args["env_id"], args["exp_name"])
        config = {k: v for k, v in args.items() if k not in ("seed", "run_name")}
        rows.setdefault(key, []).append((args["seed"], config))
    for key, runs in rows.items():
        seeds = [seed for seed, _ in runs]
        assert len(set(seeds)) == len(seeds), f"{key}: a seed twice"
        assert all(config == runs[0][1] for _, config in runs), f"{key}: runs of one row differ beyond the seed"
