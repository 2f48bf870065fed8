"""The paper's rows (variants: script, flags, colour, paper row) and grids, and a grid's runs (GridRun). No torch
here: scripts/report.py reads the colours and rows without loading the scripts."""
import sys
from dataclasses import dataclass
from pathlib import Path

from aeq_utils.errors import UsageError
from aeq_utils.run_folder import run_name

ROOT = Path(__file__).resolve().parent.parent  # the scripts live here


@dataclass(frozen=True)
class Variant:
    script: str
    flags: tuple  # the flags that differ from the script's defaults
    color: str  # one colour per row name in every figure
    paper: str | None = None  # the paper's row, when not the variant's own name (scripts/paper_results.csv)
    table: int | None = None  # the paper's table whose numbers it is (None: the one closest in steps)


def fig8(b, s, color):
    return Variant("aeq_td3.py", ("--beta-b", b, "--beta-s", s), color, paper="Fig. 8")  # in no table


# The name is each run's --exp-name, which scripts/report.py groups by.
VARIANTS = {
    # Table 1 (2M steps, the scripts' default budget for TD3)
    "AEQ-TD3": Variant("aeq_td3.py", (), "#d62728"),
    "AEQ-TD3-N2": Variant("aeq_td3.py", ("--num-q", "2"), "#ff7f0e"),
    "TD3": Variant("aeq_td3.py", ("--num-q", "2", "--q-target", "min"), "#1f77b4"),
    # Table 1's SAC column at 2M steps, apart from Table 2's SAC (300k steps), which would share its folders
    "SAC-2M": Variant("aeq_sac.py", ("--num-q", "2", "--q-target", "min", "--utd-ratio", "1",
                                     "--total-timesteps", "2000000"), "#2ca02c", paper="SAC", table=1),
    # Table 2 (300k steps, aeq_sac.py's default budget)
    "AEQ-SAC": Variant("aeq_sac.py", (), "#a50f15"),
    "SAC": Variant("aeq_sac.py", ("--num-q", "2", "--q-target", "min", "--utd-ratio", "1"), "#08519c"),
    "SAC20": Variant("aeq_sac.py", ("--num-q", "2", "--q-target", "min", "--utd-ratio", "20"), "#fdae6b"),
    "REDQ": Variant("aeq_sac.py", ("--q-target", "redq", "--num-min", "2"), "#9467bd"),
    # Table 3 (ablations, N = 10, UTD 1)
    "TD3-Min-10": Variant("aeq_td3.py", ("--q-target", "min"), "#8c564b"),
    "TD3-Mean-10": Variant("aeq_td3.py", ("--q-target", "mean"), "#e377c2"),
    "TD3-REDQ-10": Variant("aeq_td3.py", ("--q-target", "redq", "--num-min", "2"), "#7f7f7f"),
    "AEQ-TD3-RF": Variant("aeq_td3.py", ("--q-target", "rf"), "#bcbd22"),
    "AEQ-TD3-NF": Variant("aeq_td3.py", ("--q-target", "nf"), "#e6ab02"),  # gold: apart from TD3's blue
    # Fig. 8: one of beta_b, beta_s varied from 0.5, the other at 0.5 (0.5, 0.5 is AEQ-TD3 itself); darker for
    # smaller values, beta_b's in purples, beta_s's in greens
    "AEQ-TD3-bb0.1-bs0.5": fig8("0.1", "0.5", "#3f007d"),
    "AEQ-TD3-bb0.3-bs0.5": fig8("0.3", "0.5", "#6a51a3"),
    "AEQ-TD3-bb0.7-bs0.5": fig8("0.7", "0.5", "#9e9ac8"),
    "AEQ-TD3-bb0.5-bs0.1": fig8("0.5", "0.1", "#00441b"),
    "AEQ-TD3-bb0.5-bs0.3": fig8("0.5", "0.3", "#238b45"),
    "AEQ-TD3-bb0.5-bs0.7": fig8("0.5", "0.7", "#74c476"),
}


@dataclass(frozen=True)
class Grid:
    env_ids: tuple
    variants: tuple
    not_run: str = ""  # the paper's rows that no script here implements


MUJOCO5 = ("HalfCheetah-v5", "Ant-v5", "Walker2d-v5", "Hopper-v5", "Swimmer-v5")
FIG8_ROWS = tuple(v for v in VARIANTS if VARIANTS[v].paper == "Fig. 8")
GRIDS = {
    "table 1": Grid(MUJOCO5, ("AEQ-TD3", "AEQ-TD3-N2", "TD3", "SAC-2M"), "PPO (not implemented in this repository)"),
    "table 2": Grid(("Walker2d-v5", "Ant-v5"), ("AEQ-SAC", "SAC", "SAC20", "REDQ"),
                    "TQC20 (not implemented in this repository)"),
    # TD3 too: Fig. 3 normalises the ablations by TD3's final score (the runs are Table 1's, same folders)
    "table 3": Grid(("Ant-v5", "Walker2d-v5"),
                    ("TD3-Min-10", "TD3-Mean-10", "TD3-REDQ-10", "AEQ-TD3-RF", "AEQ-TD3-NF", "AEQ-TD3", "TD3")),
    "fig 8": Grid(("HalfCheetah-v5",), FIG8_ROWS + ("AEQ-TD3", "TD3")),  # TD3: the figure's dash-dotted line
}


@dataclass(frozen=True)
class GridRun:
    """One run of a grid: an env, a row (variant) and a seed; its folder's name and its script's command."""
    env_id: str
    variant: str
    seed: int

    @property
    def name(self):
        return run_name(self.env_id, self.variant, self.seed)

    @property
    def script(self):
        return VARIANTS[self.variant].script

    def command(self, checkpoint_frequency, extra):
        """The script's command line for a fresh run (the plan adds --resume to continue one)."""
        return [sys.executable, str(ROOT / self.script), "--run-name", self.name, "--exp-name", self.variant,
                "--env-id", self.env_id, "--seed", str(self.seed), *VARIANTS[self.variant].flags,
                "--checkpoint-frequency", str(checkpoint_frequency), *extra]


def expand(table=None, fig=None, script=None, env_ids=None, variants=None, seeds=(1, 2, 3, 4, 5)):
    """(the runs, in order env, variant, seed; the paper's rows not run)."""
    if (table is not None) + (fig is not None) + (script is not None) != 1:
        raise UsageError("give exactly one of --table, --fig or --script")
    if script is not None:
        script, known = Path(script).name, {v.script for v in VARIANTS.values()}
        if script not in known:
            raise UsageError(f"--script {script}: the sweep knows {', '.join(sorted(known))}")
        if not variants or not env_ids:
            raise UsageError("--script needs --variants and --env-ids")
        other = [v for v in variants if v in VARIANTS and VARIANTS[v].script != script]
        if other:
            raise UsageError(f"--variants {other[0]} is a variant of {VARIANTS[other[0]].script}, not of {script}")
        grid = Grid(tuple(env_ids), tuple(variants))
    else:
        key = f"table {table}" if table is not None else f"fig {fig}"
        if key not in GRIDS:
            raise UsageError(f"--{key}: the paper's grids here are --table 1, 2, 3 and --fig 8")
        paper = GRIDS[key]
        outside = [v for v in variants or () if v not in paper.variants]
        if outside:
            raise UsageError(f"--variants {' '.join(outside)}: not a row of {key} ({', '.join(paper.variants)})")
        grid = Grid(tuple(env_ids or paper.env_ids), tuple(variants or paper.variants), paper.not_run)
    unknown = [v for v in grid.variants if v not in VARIANTS]
    if unknown:
        raise UsageError(f"unknown variant {unknown[0]} (known: {', '.join(VARIANTS)})")
    if any(len(set(xs)) != len(xs) for xs in (tuple(seeds), grid.variants, grid.env_ids)):
        raise UsageError("--env-ids, --variants and --seeds must not repeat a value")
    for v in grid.variants:
        if not (ROOT / VARIANTS[v].script).exists():
            raise UsageError(f"{VARIANTS[v].script} (needed by {v}) is not in {ROOT}")
    return [GridRun(e, v, s) for e in grid.env_ids for v in grid.variants for s in seeds], grid.not_run
