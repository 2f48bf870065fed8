"""The report's tracked transitions against theory: each one's replay count in real runs (familiarity.csv) beside
theory.familiarity.expected_count for the run's buffer. scripts/report.py writes familiarity_theory.md and
fig4_counts_theory.png from these."""
from collections import defaultdict

import numpy as np

from theory.familiarity import expected_count


def counts_against_theory(groups):
    """Each tracked transition's replay count in the counted runs beside theory/'s closed form for that buffer
    (theory.familiarity.expected_count: uniform draws, batch_size x utd_ratio per step from learning_starts on).
    Returns {id(group): (runs' counts, theory)} with counts {transition: (steps, [counts per run])} and theory
    {transition: (steps, mean, std)}, for transitions that were never evicted."""
    found = {}
    for g in groups:
        tracked = [r for r in g.counted if "familiarity" in r.optional]
        c = g.config
        if not tracked or not all(k in c for k in ("batch_size", "buffer_size", "learning_starts", "total_timesteps")):
            continue  # a folder whose args.json lacks the buffer's settings (not written by the scripts)
        draws, total = int(c["batch_size"]) * int(c.get("utd_ratio", 1)), int(c["total_timesteps"])
        counts = defaultdict(list)
        for run in tracked:
            f = run.optional["familiarity"]
            for transition in np.unique(f["transition"]):
                at = f["transition"] == transition
                if transition < int(c["buffer_size"]):  # first life of its slot: theory's transition index
                    counts[int(transition)].append((f["global_step"][at], f["count"][at]))
        transitions = sorted(counts)
        mean, var = expected_count(int(c["buffer_size"]), draws, total, transitions, int(c["learning_starts"]))
        steps = np.arange(1, total + 1)  # a row at global step G holds the count after step G - 1
        theory = {k: (steps, mean[j], np.sqrt(var[j])) for j, k in enumerate(transitions)}
        found[id(g)] = (counts, theory)
    return found


def familiarity_theory_table(groups, found):
    """Markdown: at each tracked transition's last recorded step, the measured count (mean ± sample sd over
    seeds) against theory's E[c] ± sd."""
    lines = ["| env | row | transition | step | seeds | count, measured (mean ± sample sd) | count, theory (E ± sd) |",
             "|---|---|---|---|---|---|---|"]
    for g in groups:
        if id(g) not in found:
            continue
        counts, theory = found[id(g)]
        for transition in sorted(counts):
            last = min(int(x[-1]) for x, _ in counts[transition])
            measured = np.array([y[np.searchsorted(x, last)] for x, y in counts[transition]], dtype=float)
            _, mean, sd = theory[transition]
            spread = measured.std(ddof=1) if len(measured) > 1 else float("nan")
            lines.append(f"| {g.env_id} | {g.label} | {transition} | {last} | {len(measured)} | "
                         f"{measured.mean():.1f} ± {spread:.1f} | {mean[last - 1]:.1f} ± {sd[last - 1]:.1f} |")
    return "\n".join(lines) + "\n"


PLOTTED_POINTS = 1000  # per theory curve, about twice the width in pixels of a panel


def plot_counts_against_theory(groups, found, path, figure, save):
    """Each tracked transition's count over training (the mean over seeds) against theory's E[c] ± 2 sd; figure
    and save are the report's (aeq_repro.figures)."""
    chosen = [g for g in groups if id(g) in found]
    if not chosen:
        return None
    cols = min(2, len(chosen))
    rows = -(-len(chosen) // cols)
    plt, fig, axes = figure(rows, cols)
    for k, g in enumerate(chosen):
        ax, (counts, theory) = axes.flat[k], found[id(g)]
        for j, transition in enumerate(sorted(counts)):
            color = f"C{j % 10}"
            # theory has a point per step; a few per pixel draw the same curve, and the legend's loc="best"
            # tests every vertex, which at 50k steps is most of the report's time
            x, mean, sd = (a[::max(1, len(a) // PLOTTED_POINTS)] for a in theory[transition])
            ax.plot(x, mean, color=color, linestyle="--", linewidth=1)
            ax.fill_between(x, mean - 2 * sd, mean + 2 * sd, color=color, alpha=0.15, linewidth=0)
            first_x = counts[transition][0][0]
            measured = np.mean([np.interp(first_x, xs, ys) for xs, ys in counts[transition]], axis=0)
            ax.plot(first_x, measured, color=color, marker=".", markersize=3, linewidth=0,
                    label=f"transition {transition}")
        ax.set_title(f"{g.env_id}, {g.label} (dots: runs, dashed: theory E[c] ± 2 sd)", fontsize="small")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("replay count c")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    for ax in list(axes.flat)[len(chosen):]:
        ax.set_visible(False)
    return save(plt, fig, path, "Replay counts of tracked transitions against theory/familiarity.py")
