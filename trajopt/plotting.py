"""Figures of optimised trajectories (matplotlib imported only when a plot is made)."""

from __future__ import annotations

import numpy as np

from ttrs_jax.plotting import save_figure


def plot_timing(path, traj, baseline, actuators, title: str = "", baseline_label="paper's profile",
                show_speed: bool = True):
    """Forces of the chosen actuators (optimised solid, baseline dashed) and, for a time
    scaling, the path speed sdot(t), written atomically to ``path``. ``traj``, ``baseline``:
    :class:`SampledTrajectory`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if show_speed:
        fig, axes = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True,
                                 gridspec_kw={"height_ratios": [2, 1]})
    else:
        fig, ax = plt.subplots(figsize=(8, 4.5))
        axes = [ax]
    for j in actuators:
        (line,) = axes[0].plot(traj.t, traj.forces[:, j - 1], label=f"Q{j} optimised")
        axes[0].plot(baseline.t, baseline.forces[:, j - 1], "--", lw=1, color=line.get_color(),
                     label=f"Q{j} {baseline_label}")
    idx = np.asarray(actuators) - 1
    peak = np.max(np.abs(traj.forces[:, idx]))
    for sign in (1, -1):
        axes[0].axhline(sign * peak, color="k", lw=0.6, ls=":")
    axes[0].set_ylabel("actuator force [N]")
    axes[0].legend(ncol=2, fontsize=8)
    axes[0].grid(alpha=0.3)
    if show_speed:
        axes[1].plot(traj.t, traj.sdot, label="optimised")
        axes[1].plot(baseline.t, baseline.sdot, "--", label=baseline_label)
        axes[1].set_ylabel("path speed ds/dt [1/s]")
        axes[1].legend(fontsize=8)
        axes[1].grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    save_figure(fig, path)
