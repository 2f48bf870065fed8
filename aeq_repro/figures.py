"""The report's figures, one file per table and figure of the paper that the runs have: each row name has one
colour in every figure (grid.VARIANTS), two configurations of one row differ by line style."""
import hashlib
import warnings
from collections import defaultdict

import numpy as np

from aeq_repro.grid import FIG8_ROWS, GRIDS, VARIANTS
from aeq_repro.runs import FIG5_TAGS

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
    ys = np.full((len(curves), len(grid)), np.nan)
    for k, (x, y) in enumerate(curves):
        x, first = np.unique(x, return_index=True)
        inside = (grid >= x[0]) & (grid <= x[-1])
        ys[k, inside] = np.interp(grid[inside], x, np.asarray(y)[first])
    with warnings.catch_warnings():  # a step that one curve has: its sd is undefined, drawn as 0
        warnings.simplefilter("ignore", RuntimeWarning)
        return grid, np.nanmean(ys, axis=0), np.nan_to_num(np.nanstd(ys, axis=0, ddof=1))


def figure(rows, cols, titles=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=(max(6.0, 4.5 * cols), 3.2 * rows), squeeze=False)
    for k, title in enumerate(titles or []):
        axes[0, k].set_title(title)
    return plt, fig, axes


def line_styles(groups):
    """{id(group): line style}: a row name's configurations in one env get "-", "--", ... in label order."""
    styles = {}
    by_row = defaultdict(list)
    for g in groups:
        by_row[(g.env_id, g.exp_name)].append(g)
    for row in by_row.values():
        for k, g in enumerate(sorted(row, key=lambda g: g.label)):
            styles[id(g)] = LINE_STYLES[k % len(LINE_STYLES)]
    return styles


def draw_band(ax, group, data, style):
    x, mean, std = mean_std_curve(data)
    color = row_color(group.exp_name)
    ax.plot(x, mean, color=color, linestyle=style,
            label=f"{group.label} ({len(data)} seed{'s' if len(data) > 1 else ''})")
    ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2, linewidth=0)


def finish_axes(axes, row_labels, zero_line=False):
    for row, label in enumerate(row_labels):
        for ax in axes[row]:
            ax.set_ylabel(label)
            ax.set_xlabel("environment steps")
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize="small")
            if zero_line:
                ax.axhline(0.0, color="black", linewidth=0.8)


def save(plt, fig, path, title):
    fig.suptitle(title, fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_bands(groups, curves_of, path, row_labels, title, zero_line=False):
    """One column per env, one row per entry of row_labels, one line per group: the mean over its counted runs
    of curves_of(run)[row] with a ± std band. Nothing is written when no run has any curve."""
    curves = [(g, [curves_of(r) for r in g.counted]) for g in groups]
    curves = [(g, cs) for g, cs in curves if any(cs)]
    envs = sorted({g.env_id for g, _ in curves})
    if not envs:
        return None
    plt, fig, axes = figure(len(row_labels), len(envs), envs)
    styles = line_styles([g for g, _ in curves])
    for g, per_run in curves:
        for row in range(len(row_labels)):
            data = [c[row] for c in per_run if c and c[row] is not None]
            if data:
                draw_band(axes[row, envs.index(g.env_id)], g, data, styles[id(g)])
    finish_axes(axes, row_labels, zero_line)
    return save(plt, fig, path, title)


def return_curve(run):
    return [(run.steps, run.returns)]


def with_references(groups, rows, references):
    """The groups of `rows`, and of `references` only in the envs where some group of `rows` is."""
    own = [g for g in groups if g.exp_name in rows]
    envs = {g.env_id for g in own}
    return own + [g for g in groups if g.exp_name in references and g.env_id in envs]


def plot_paper_curves(groups, out):
    """Tables 1, 2 and 3's learning curves, each in its own file; [paths written]."""
    grids = GRIDS
    table3_own = tuple(v for v in grids["table 3"].variants if v not in ("AEQ-TD3", "TD3"))
    written = []
    for name, title, selection in (
            ("fig1_table1_curves.png", f"Table 1 (Fig. 1): evaluation return, {BAND}",
             [g for g in groups if g.exp_name in grids["table 1"].variants]),
            ("fig2_table2_curves.png", f"Table 2 (Fig. 2): evaluation return, {BAND}",
             [g for g in groups if g.exp_name in grids["table 2"].variants]),
            ("table3_curves.png", f"Table 3's ablations (Fig. 3's runs): evaluation return, {BAND}",
             with_references(groups, table3_own, ("AEQ-TD3", "TD3")))):
        path = plot_bands(selection, return_curve, out / name, ["evaluation return"], title)
        if path is not None:
            written.append(path)
    return written


def plot_fig8(groups, path):
    """Fig. 8: per env, (a) beta_b varied with beta_s = 0.5 and (b) beta_s varied with beta_b = 0.5 (by the runs'
    args.json), AEQ-TD3 being the point (0.5, 0.5) of both; TD3's mean final score as a dash-dotted line."""
    panels = ({}, {})
    for g in (g for g in groups if g.exp_name in FIG8_ROWS):
        for k, other in enumerate(("beta_s", "beta_b")):
            if g.config.get(other) == 0.5:
                panels[k].setdefault(g.env_id, []).append(g)
    envs = sorted(set(panels[0]) | set(panels[1]))
    if not envs:
        return None
    plt, fig, axes = figure(len(envs), 2, ["(a) β_b varied, β_s = 0.5", "(b) β_s varied, β_b = 0.5"])
    for row, env in enumerate(envs):
        centre = [g for g in groups if g.exp_name == "AEQ-TD3" and g.env_id == env]
        for col in range(2):
            ax = axes[row, col]
            members = panels[col].get(env, []) + centre
            styles = line_styles(members)
            for g in members:
                data = [(r.steps, r.returns) for r in g.counted]
                if data:
                    draw_band(ax, g, data, styles[id(g)])
            for g in (g for g in groups if g.exp_name == "TD3" and g.env_id == env and g.counted):
                ax.axhline(np.mean([r.score for r in g.counted]), color=row_color("TD3"), linestyle="-.",
                           label=f"{g.label} final score")
    finish_axes(axes, ["evaluation return"] * len(envs))
    for row, env in enumerate(envs):
        for ax in axes[row]:
            ax.set_ylabel(f"{env}: evaluation return")
    return save(plt, fig, path, f"Fig. 8: sensitivity to β_b and β_s, {BAND}")


def short(script):
    return (script or "unknown").removeprefix("aeq_")


def by_script(groups):
    scripts = defaultdict(list)
    for g in groups:
        scripts[g.config["script"]].append(g)
    return sorted(scripts.items(), key=lambda kv: str(kv[0]))


BIAS_FILES = {"aeq_td3": ("fig6_bias_td3.png", "Fig. 6"), "aeq_sac": ("fig7_bias_sac.png", "Fig. 7")}


def bias_curves(run):
    b = run.optional.get("bias")
    return b and [(b["global_step"], b["bias_mean"]), (b["global_step"], b["normalized_bias_mean"])]


def penalty_curves(run):
    s = run.optional.get("scalars")
    return s and [s.get(tag) for tag in FIG5_TAGS]


def plot_per_script(groups, out):
    """One file per script (TD3's and SAC's bias are measured differently) of: the rows in no paper table; Figs.
    6-7, the bias of the ensemble's Q against Monte-Carlo returns, raw and normalized; Fig. 5, the penalty term
    and the ensemble's mean Q. [paths written]"""
    written = []
    for script, members in by_script(groups):
        bias_file, fig = BIAS_FILES.get(script, (f"bias_{short(script)}.png", "bias"))
        custom = [g for g in members if g.exp_name not in PAPER_FIGURE_ROWS]
        for selection, curves, name, rows, title, zero in (
                (custom, return_curve, f"custom_curves_{short(script)}.png", ["evaluation return"],
                 f"Rows in no paper table ({script}): evaluation return", False),
                (members, bias_curves, bias_file, ["bias", "normalized bias"], f"Q bias ({fig}, {script})", True),
                (members, penalty_curves, f"fig5_penalty_q_{short(script)}.png", list(FIG5_TAGS.values()),
                 f"Penalty and mean Q (Fig. 5, {script})", False)):
            written.append(plot_bands(selection, curves, out / name, rows, f"{title}, {BAND}", zero))
    return [p for p in written if p is not None]


def plot_familiarity(groups, path):
    """Fig. 4: F over training of each tracked transition, one panel per row of the table, from its counted run
    with the lowest seed that has familiarity.csv."""
    chosen = [(g, next((r for r in g.counted if "familiarity" in r.optional), None)) for g in groups]
    chosen = [(g, run) for g, run in chosen if run is not None]
    if not chosen:
        return None
    cols = min(3, len(chosen))
    rows = -(-len(chosen) // cols)
    plt, fig, axes = figure(rows, cols)
    for k, (g, run) in enumerate(chosen):
        ax = axes.flat[k]
        f = run.optional["familiarity"]
        # a slot refilled after an eviction holds a new transition: each (index, transition) pair is one life
        lives = sorted(set(zip(f["transition"], f["index"])))
        for transition, index in lives:
            at = (f["transition"] == transition) & (f["index"] == index)
            ax.plot(f["global_step"][at], f["familiarity"][at], label=f"transition {int(transition)}")
        ax.set_title(f"{g.env_id}, {g.label}, seed {run.seed}", fontsize="small")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("familiarity F (Eq. 10)")
        ax.grid(alpha=0.3)
        if len(lives) <= 10:
            ax.legend(fontsize="small")
    for ax in list(axes.flat)[len(chosen):]:
        ax.set_visible(False)
    return save(plt, fig, path, "Familiarity of tracked transitions (Fig. 4)")
