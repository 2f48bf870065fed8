"""The report's figures, one file per table and figure of the paper that the runs have: each row name has one
colour in every figure (grid.VARIANTS), two configurations of one row differ by line style."""
import hashlib
import warnings

import numpy as np

from aeq_repro.grid import FIG8_ROWS, GRIDS, VARIANTS
from aeq_repro.report_runs import FIG5_TAGS, by_row

PAPER_FIGURE_ROWS = {row for grid in GRIDS.values() for row in grid.variants}
# other row names: one of these, chosen by a hash of the name (the same in every figure and every call)
FALLBACK_COLORS = ("#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173", "#3182bd", "#e6550d", "#31a354",
                   "#756bb1", "#636363", "#b5cf6b", "#e7ba52", "#ad494a", "#a55194", "#6baed6", "#fd8d3c")
LINE_STYLES = ("-", "--", ":", "-.")
BAND = "mean ± sample sd over seeds"


def row_color(name):
    if name in VARIANTS:
        return VARIANTS[name].color
    return FALLBACK_COLORS[int(hashlib.sha1(name.encode()).hexdigest(), 16) % len(FALLBACK_COLORS)]


def mean_std_curve(curves):
    """(x, mean, std) over curves [(x, y), ...]: each is interpolated onto the union of their x within its own
    range, so seeds evaluated at other steps, or runs still in progress, average where they have data."""
    grid = np.unique(np.concatenate([x for x, _ in curves]))
    ys = []
    for x, y in curves:
        x, first = np.unique(x, return_index=True)
        ys.append(np.interp(grid, x, np.asarray(y)[first], left=np.nan, right=np.nan))
    with warnings.catch_warnings():  # a step that one curve has: its sd is undefined, drawn as 0
        warnings.simplefilter("ignore", RuntimeWarning)
        return grid, np.nanmean(ys, axis=0), np.nan_to_num(np.nanstd(ys, axis=0, ddof=1))


def figure(rows, cols, titles=()):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=(max(6.0, 4.5 * cols), 3.2 * rows), squeeze=False)
    for ax, title in zip(axes[0], titles):
        ax.set_title(title)
    return plt, fig, axes


def save(plt, fig, path, title):
    fig.suptitle(title, fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# A figure's rows: (y label, a run's curve (steps, values), or None where the run has none)
RETURNS = [("evaluation return", lambda run: (run.steps, run.returns))]
BIAS = [(label, lambda run, column=column: (run.optional["bias"]["global_step"], run.optional["bias"][column])
         if "bias" in run.optional else None)
        for label, column in (("bias", "bias_mean"), ("normalized bias", "normalized_bias_mean"))]
PENALTY = [(label, lambda run, tag=tag: run.optional.get("scalars", {}).get(tag)) for tag, label in FIG5_TAGS.items()]
BIAS_FILES = {"aeq_td3": ("fig6_bias_td3.png", "Fig. 6"), "aeq_sac": ("fig7_bias_sac.png", "Fig. 7")}


def machines_of(g):
    return " / ".join(g.machines) or "machine not recorded"


def draw_bands(ax, groups, curve):
    """One line per group: the mean of curve(run) over its counted runs that have one, with a ± sd band; a row
    name's configurations get "-", "--", ... in label order. Where a panel's lines differ in N or in the machine
    that made them (args.json's "versions"), each label says its own."""
    styles = {id(g): LINE_STYLES[k % len(LINE_STYLES)] for row in by_row(groups) for k, g in enumerate(row)}
    drawn = [(g, data) for g in groups if (data := [c for c in map(curve, g.counted) if c is not None])]
    mixed_n = len({g.config.get("num_q") for g, _ in drawn}) > 1
    mixed_machines = len({machines_of(g) for g, _ in drawn}) > 1
    for g, data in drawn:
        x, mean, std = mean_std_curve(data)
        color = row_color(g.exp_name)
        details = [f"N = {g.config.get('num_q')}"] if mixed_n else []
        details += [machines_of(g)] if mixed_machines else []
        details.append(f"{len(data)} seed{'s' if len(data) > 1 else ''}")
        ax.plot(x, mean, color=color, linestyle=styles[id(g)], label=f"{g.label} ({', '.join(details)})")
        ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2, linewidth=0)


def finish(ax, ylabel, zero_line=False, legend=True):
    """Labels and grid; the legend comes before the zero line, which it does not name."""
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if legend and ax.lines:
        ax.legend(fontsize="small")
    if zero_line:
        ax.axhline(0.0, color="black", linewidth=0.8)


def plot_bands(groups, rows, path, title, zero_line=False):
    """One column per env, one row per entry (label, curve) of `rows`, one band per group (draw_bands). Nothing
    is written when no run has any curve."""
    groups = [g for g in groups if any(curve(r) is not None for r in g.counted for _, curve in rows)]
    envs = sorted({g.env_id for g in groups})
    if not envs:
        return None
    plt, fig, axes = figure(len(rows), len(envs), envs)
    for k, (label, curve) in enumerate(rows):
        for col, env in enumerate(envs):
            draw_bands(axes[k, col], [g for g in groups if g.env_id == env], curve)
            finish(axes[k, col], label, zero_line)
    return save(plt, fig, path, f"{title}, {BAND}")


def with_references(groups, rows, references=()):
    """The groups of `rows`, and of `references` only in the envs where some group of `rows` is."""
    own = [g for g in groups if g.exp_name in rows]
    envs = {g.env_id for g in own}
    return own + [g for g in groups if g.exp_name in references and g.env_id in envs]


def plot_paper_curves(groups, out):
    """Tables 1, 2 and 3's learning curves, each in its own file; Table 3's ablations beside AEQ-TD3 and TD3
    (Fig. 3's reference) where they ran. [each file's path, None where it had no runs]"""
    references = ("AEQ-TD3", "TD3")
    ablations = tuple(v for v in GRIDS["table 3"].variants if v not in references)
    return [plot_bands(with_references(groups, rows, refs), RETURNS, out / name, f"{title}: evaluation return")
            for name, title, rows, refs in (
                ("fig1_table1_curves.png", "Table 1 (Fig. 1)", GRIDS["table 1"].variants, ()),
                ("fig2_table2_curves.png", "Table 2 (Fig. 2)", GRIDS["table 2"].variants, ()),
                ("table3_curves.png", "Table 3's ablations (Fig. 3's runs)", ablations, references))]


def plot_fig8(groups, path):
    """Fig. 8: per env, (a) beta_b varied with beta_s = 0.5 and (b) beta_s varied with beta_b = 0.5 (by the runs'
    args.json), AEQ-TD3 being the point (0.5, 0.5) of both; TD3's mean final score as a dash-dotted line."""
    varied = [g for g in groups if g.exp_name in FIG8_ROWS]
    envs = sorted({g.env_id for g in varied if 0.5 in (g.config.get("beta_s"), g.config.get("beta_b"))})
    if not envs:
        return None
    plt, fig, axes = figure(len(envs), 2, ["(a) β_b varied, β_s = 0.5", "(b) β_s varied, β_b = 0.5"])
    for row, env in enumerate(envs):
        for ax, fixed in zip(axes[row], ("beta_s", "beta_b")):
            draw_bands(ax, [g for g in varied if g.env_id == env and g.config.get(fixed) == 0.5]
                       + [g for g in groups if g.exp_name == "AEQ-TD3" and g.env_id == env], RETURNS[0][1])
            for g in (g for g in groups if g.exp_name == "TD3" and g.env_id == env and g.counted):
                ax.axhline(np.mean([r.score for r in g.counted]), color=row_color("TD3"), linestyle="-.",
                           label=f"{g.label} final score")
            finish(ax, f"{env}: evaluation return")
    return save(plt, fig, path, f"Fig. 8: sensitivity to β_b and β_s, {BAND}")


def plot_per_script(groups, out):
    """One file per script (TD3's and SAC's bias are measured differently) of: the rows in no paper table; Figs.
    6-7, the bias of the ensemble's Q against Monte-Carlo returns, raw and normalized; Fig. 5, the penalty term
    and the ensemble's mean Q. [each file's path, None where it had no runs]"""
    paths = []
    for script in sorted(dict.fromkeys(g.config["script"] for g in groups), key=str):
        members = [g for g in groups if g.config["script"] == script]
        short = (script or "unknown").removeprefix("aeq_")
        bias_file, fig = BIAS_FILES.get(script, (f"bias_{short}.png", "bias"))
        custom = [g for g in members if g.exp_name not in PAPER_FIGURE_ROWS]
        paths += [plot_bands(custom, RETURNS, out / f"custom_curves_{short}.png",
                             f"Rows in no paper table ({script}): evaluation return"),
                  plot_bands(members, BIAS, out / bias_file, f"Q bias ({fig}, {script})", zero_line=True),
                  plot_bands(members, PENALTY, out / f"fig5_penalty_q_{short}.png",
                             f"Penalty and mean Q (Fig. 5, {script})")]
    return paths


def plot_familiarity(groups, path):
    """Fig. 4: F over training of each tracked transition, one panel per row of the table, from its counted run
    with the lowest seed that has familiarity.csv."""
    chosen = [(g, next((r for r in g.counted if "familiarity" in r.optional), None)) for g in groups]
    chosen = [(g, run) for g, run in chosen if run is not None]
    if not chosen:
        return None
    cols = min(3, len(chosen))
    plt, fig, axes = figure(-(-len(chosen) // cols), cols)
    for ax, (g, run) in zip(axes.flat, chosen):
        f = run.optional["familiarity"]
        # a slot refilled after an eviction holds a new transition: each (index, transition) pair is one life
        lives = sorted(set(zip(f["transition"], f["index"])))
        for transition, index in lives:
            at = (f["transition"] == transition) & (f["index"] == index)
            ax.plot(f["global_step"][at], f["familiarity"][at], label=f"transition {int(transition)}")
        ax.set_title(f"{g.env_id}, {g.label}, seed {run.seed}", fontsize="small")
        finish(ax, "familiarity F (Eq. 10)", legend=len(lives) <= 10)
    for ax in axes.flat[len(chosen):]:
        ax.set_visible(False)
    return save(plt, fig, path, "Familiarity of tracked transitions (Fig. 4)")
