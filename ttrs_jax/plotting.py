"""Plots of actuator forces (matplotlib is imported only here, and only when a plot is made)."""

from __future__ import annotations

import os

import numpy as np

from .io import atomic_output


def save_figure(fig, path: str | os.PathLike, dpi: int = 120) -> None:
    """Write the matplotlib figure ``fig`` atomically to ``path`` (format from its suffix) and
    close it: the one place where the ``ttrs`` figures are saved."""
    import matplotlib.pyplot as plt

    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    plt.close(fig)


def plot_actuator_forces(path: str | os.PathLike, times, forces, title: str = "", extra=None) -> None:
    """Figure of Q1..Q3 (horizontal joints) and Q4..Q6 (vertical joints) versus time, written
    atomically to ``path`` (format from its suffix). ``extra``: optional {label: forces [N, 6]}
    drawn dashed for comparison (e.g. a model without rod masses)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    times, forces = np.asarray(times), np.asarray(forces)
    fig, axes = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for ax, cols, name in ((axes[0], range(3), "horizontal"), (axes[1], range(3, 6), "vertical")):
        for j in cols:
            (line,) = ax.plot(times, forces[:, j], label=f"Q{j + 1}")
            for label, other in (extra or {}).items():
                ax.plot(times, np.asarray(other)[:, j], "--", color=line.get_color(), lw=1,
                        label=f"Q{j + 1} {label}")
        ax.set_ylabel(f"{name} actuator force [N]")
        ax.grid(alpha=0.3)
        ax.legend(ncol=3, fontsize=8)
    axes[1].set_xlabel("t [s]")
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    save_figure(fig, path)
