"""Scaled-down Fig. 4: familiarity F (solid) and count c (dash-dotted) of tracked transitions."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402

from theory.familiarity import simulate_familiarity  # noqa: E402


def plot_fig4(path, quick=False):
    """One run, Fig. 4 scaled by 1/10 (capacity = steps = 1e5, batch 256; 1/100 with quick)."""
    scale = 100 if quick else 10
    steps = 1_000_000 // scale
    tracked = np.arange(5) * (100_000 // scale)
    familiarity, count = simulate_familiarity(steps, 256, steps, tracked, runs=1, seed=0)
    fig, f_axis = plt.subplots(figsize=(7, 4))
    c_axis = f_axis.twinx()
    t = np.arange(steps)
    for j, entry in enumerate(tracked):
        color = f"C{j}"
        f_axis.plot(t, familiarity[0, j], color=color, label=f"i={entry}")
        c_axis.plot(t, count[0, j], color=color, linestyle="-.", linewidth=0.8)
    f_axis.set_xlabel("time step")
    f_axis.set_ylabel("familiarity F (solid)")
    c_axis.set_ylabel("count c (dash-dotted)")
    f_axis.set_ylim(0, 1.05)  # transition 0 holds c_max while the buffer fills, so its F is near 1
    f_axis.legend(loc="center right")
    f_axis.set_title(f"Eq. 10 familiarity, capacity {steps}, batch 256 (Fig. 4 scaled 1/{scale})")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
