"""Evaluate 10,000 variants of the paper's helix in one batch and plot their peak actuator forces.

Run:  python examples/plot_batch_metrics.py  [--variants 10000] [--out docs/figures/batch_metrics.png]

Each variant changes the helix radius (0.02-0.25 m), its rise (0-0.2 m) and adds a sinusoidal
tilt of the platform (0-0.4 rad, about x then y). `parametric_trajectory_metrics` samples every
variant at 250 Hz along the paper's timing and differentiates it by forward-mode AD inside the
compiled chunk, so no sample array is ever stored. Variants that leave the workspace are
marked: their metrics cover the valid samples only. Near the edge of the workspace the forces
grow without bound (the multiplier system becomes singular), hence the logarithmic axis.
"""

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import ttrs_jax as tj  # noqa: E402

jax.config.update("jax_enable_x64", True)  # an application script may choose float64


def helix_variant(t, p):
    """Pose [6] at time t [s] of the helix with radius p[0] [m], rise p[1] [m], tilt p[2] [rad]."""
    lam = tj.paper_lambda(t)
    radius, rise, tilt = p[0], p[1], p[2]
    return jnp.stack([radius * jnp.cos(lam), radius * jnp.sin(lam), 0.5 + rise * lam / (2 * jnp.pi),
                      jnp.zeros_like(lam), tilt * jnp.sin(lam), tilt * jnp.cos(lam) - tilt])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", type=int, default=10_000)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs/figures/batch_metrics.png"))
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    params = np.column_stack([rng.uniform(0.02, 0.25, args.variants), rng.uniform(0.0, 0.2, args.variants),
                              rng.uniform(0.0, 0.4, args.variants)])
    times = np.arange(0.0, float(tj.HELIX_DURATION), 4e-3)
    start = time.perf_counter()
    m = tj.parametric_trajectory_metrics(tj.paper_robot(), helix_variant, times, params)
    elapsed = time.perf_counter() - start
    print(f"{args.variants} variants x {times.size} samples in {elapsed:.2f} s (including compilation); "
          f"{int(m.all_valid.sum())} stay in the workspace")

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True, constrained_layout=True)
    ok = m.all_valid
    for ax, group, label in ((axes[0], slice(0, 3), "horizontal Q1..Q3"), (axes[1], slice(3, 6), "vertical Q4..Q6")):
        peak = m.peak_force[:, group].max(axis=1)
        sc = ax.scatter(params[ok, 0], peak[ok], c=params[ok, 2], s=3, cmap="viridis", vmin=0, vmax=0.4)
        ax.scatter(params[~ok, 0], peak[~ok], s=6, marker="x", color="tab:red", linewidths=0.6,
                   label="leaves the workspace")
        ax.set_xlabel("helix radius [m]")
        ax.set_ylabel(f"peak |Q| [N], {label}")
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    axes[1].legend(loc="upper left", markerscale=2)
    fig.colorbar(sc, ax=axes, label="tilt amplitude [rad]")
    fig.suptitle(f"{args.variants:,} helix variants, {times.size:,} samples each, one batch")
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
