"""Pictures of the robot: a 3-D animation along a trajectory and workspace slices (matplotlib).

NumPy and matplotlib only (imported when a picture is made); the numbers come from the callers
(:mod:`ttrs_jax.animate_cli`). Geometry as in :mod:`ttrs_jax.kinematics` (paper's eq. 1): chain i
has its horizontal guide through R e_i along n_i on the base (z = 0), the horizontal slider at
R e_i + q_i n_i, the vertical slider at C_i = R e_i + q_i n_i + q_{i+3} k on a column carried by
it, and the rod C_i A_i = l (-cos u_i e_i + sin u_i k) up to the platform's guiding point A_i.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

from .io import atomic_output
from .plotting import save_figure

HORIZONTAL_COLOURS = ("#1f77b4", "#4a98d3", "#8cc2ee")
VERTICAL_COLOURS = ("#d62728", "#e8684f", "#f4a582")


class ChainGeometry(NamedTuple):
    """The robot's fixed numbers for drawing, as NumPy arrays.

    radial: [3, 3] e_i (rows); guide: [3, 3] n_i; base_radius R, rod_length l [m];
    platform_weights: [3] w with o = sum_i w_i A_i.
    """

    radial: np.ndarray
    guide: np.ndarray
    base_radius: float
    rod_length: float
    platform_weights: np.ndarray


def chain_geometry(robot) -> ChainGeometry:
    """:class:`ChainGeometry` of a :class:`ttrs_jax.Robot`."""
    delta = np.asarray(robot.base_angles, dtype=float)
    zero = np.zeros(3)
    radial = np.stack([np.cos(delta), np.sin(delta), zero], axis=1)
    guide = np.stack([-np.sin(delta), np.cos(delta), zero], axis=1)
    a = np.asarray(robot.platform_angles, dtype=float)
    r = float(robot.platform_radius)
    system = np.stack([r * np.cos(a), r * np.sin(a), np.ones(3)])
    weights = np.linalg.solve(system, np.array([0.0, 0.0, 1.0]))
    return ChainGeometry(radial, guide, float(robot.base_radius), float(robot.rod_length), weights)


def chain_points(geometry: ChainGeometry, joints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(horizontal slider positions H, rod joints C, guiding points A), each [..., 3, 3] (chain,
    xyz), from joints [..., 9] = (q1..q6, u1..u3) (eq. 1)."""
    joints = np.asarray(joints, dtype=float)
    e, n, k = geometry.radial, geometry.guide, np.array([0.0, 0.0, 1.0])
    q_h, q_v, u = joints[..., 0:3, None], joints[..., 3:6, None], joints[..., 6:9, None]
    h = geometry.base_radius * e + q_h * n
    c = h + q_v * k
    a = c + geometry.rod_length * (-np.cos(u) * e + np.sin(u) * k)
    return h, c, a


def animate_motion(path: str | os.PathLike, geometry: ChainGeometry, times, joints, forces, *,
                   fps: float, size: tuple[int, int], title: str = "", writer: str = "pillow") -> int:
    """Write an animation (``writer``: 'pillow' for GIF, 'ffmpeg' for MP4) of the robot at the
    frames ``times`` [F] s with ``joints`` [F, 9] and actuator forces ``forces`` [F, 6] N, at
    ``fps`` frames/s and ``size`` = (width, height) pixels, atomically; returns the frame count.

    Left: base circle, horizontal guides, sliders, columns, rods, platform and the path of its
    centre in 3-D. Right: the six forces as bars on a fixed scale (the largest |Q| of the frames).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    times, forces = np.asarray(times, dtype=float), np.asarray(forces, dtype=float)
    h, c, a = chain_points(geometry, joints)  # [F, 3, 3] each
    centre = np.einsum("i,fij->fj", geometry.platform_weights, a)
    e, n = geometry.radial, geometry.guide
    radius = geometry.base_radius

    dpi = 100
    fig = plt.figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    ax = fig.add_axes((0.0, 0.05, 0.62, 0.88), projection="3d")
    bars_ax = fig.add_axes((0.7, 0.14, 0.27, 0.72))
    if title:
        fig.suptitle(title, fontsize=10)

    # Fixed scene: the base circle, the guides over the sliders' travel, the centre's path.
    span = np.concatenate([a.reshape(-1, 3), c.reshape(-1, 3), h.reshape(-1, 3)])
    half = max(np.abs(span[:, :2]).max(), radius) * 1.15
    top = max(span[:, 2].max(), 0.1) * 1.08
    phi = np.linspace(0.0, 2.0 * np.pi, 121)
    ax.plot(radius * np.cos(phi), radius * np.sin(phi), 0.0 * phi, color="0.55", lw=1.0)
    q_h = np.asarray(joints, dtype=float)[:, 0:3]
    for i in range(3):
        lo, hi = q_h[:, i].min() - 0.03, q_h[:, i].max() + 0.03
        rail = radius * e[i] + np.outer([lo, hi], n[i])
        ax.plot(rail[:, 0], rail[:, 1], rail[:, 2], color="0.25", lw=2.5, solid_capstyle="butt")
    ax.plot(centre[:, 0], centre[:, 1], centre[:, 2], color="0.6", lw=0.8, ls="--")
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_zlim(0.0, top)
    ax.set_box_aspect((2 * half, 2 * half, top), zoom=1.08)
    ax.set_xlabel("X [m]", fontsize=8, labelpad=-6)
    ax.set_ylabel("Y [m]", fontsize=8, labelpad=-6)
    ax.set_zlabel("Z [m]", fontsize=8, labelpad=-6)
    ax.tick_params(labelsize=6, pad=-2)
    ax.view_init(elev=22, azim=-60)

    # Moving parts, updated per frame.
    columns = [ax.plot([], [], [], color="0.45", lw=1.5)[0] for _ in range(3)]
    rods = [ax.plot([], [], [], color="#2ca02c", lw=2.5)[0] for _ in range(3)]
    sliders_h = ax.plot([], [], [], "s", color=HORIZONTAL_COLOURS[0], ms=7)[0]
    sliders_v = ax.plot([], [], [], "s", color=VERTICAL_COLOURS[0], ms=6)[0]
    platform = Poly3DCollection([a[0]], facecolor="#9467bd", edgecolor="#4b2a6b", alpha=0.55)
    ax.add_collection3d(platform)
    centre_dot = ax.plot([], [], [], "o", color="k", ms=3)[0]
    legend = [("s", HORIZONTAL_COLOURS[0], "horizontal sliders (Q1-Q3)"),
              ("s", VERTICAL_COLOURS[0], "vertical sliders (Q4-Q6)"),
              ("-", "#2ca02c", "rods"), ("--", "0.6", "path of the platform centre")]
    handles = [plt.Line2D([], [], ls=style if style != "s" else "", marker="s" if style == "s" else "",
                          color=colour, label=label) for style, colour, label in legend]
    ax.legend(handles=handles, loc="upper left", fontsize=7, frameon=False)

    peak = max(float(np.abs(forces).max()), 1e-9) * 1.1
    labels = [f"Q{j + 1}" for j in range(6)]
    bars = bars_ax.bar(range(6), forces[0], color=HORIZONTAL_COLOURS + VERTICAL_COLOURS)
    bars_ax.set_xticks(range(6), labels, fontsize=8)
    bars_ax.set_ylim(-peak, peak)
    bars_ax.axhline(0.0, color="k", lw=0.6)
    bars_ax.set_ylabel("actuator force [N]", fontsize=8)
    bars_ax.tick_params(axis="y", labelsize=7)
    bars_ax.grid(axis="y", alpha=0.3)
    clock = bars_ax.set_title("", fontsize=9)

    def draw(f):
        for i in range(3):
            foot = h[f, i]
            columns[i].set_data_3d([foot[0], foot[0]], [foot[1], foot[1]], [0.0, top * 0.97])
            rods[i].set_data_3d(*np.stack([c[f, i], a[f, i]]).T)
        sliders_h.set_data_3d(*h[f].T)
        sliders_v.set_data_3d(*c[f].T)
        platform.set_verts([a[f]])
        centre_dot.set_data_3d(*centre[f : f + 1].T)
        for bar, value in zip(bars, forces[f], strict=True):
            bar.set_height(value)
        clock.set_text(f"t = {times[f]:.2f} s")
        return [*columns, *rods, sliders_h, sliders_v, platform, centre_dot, *bars, clock]

    animation = FuncAnimation(fig, draw, frames=len(times), blit=False)
    with atomic_output(path) as tmp:
        animation.save(tmp, writer=writer, fps=fps, dpi=dpi)
    plt.close(fig)
    return len(times)


def plot_workspace(path: str | os.PathLike, x, y, conditioning, rod_margin_deg, titles, *,
                   min_conditioning: float, base_radius: float, size: tuple[int, int],
                   title: str = "") -> None:
    """Write a figure of workspace slices atomically: for each slice k (a column), the
    multiplier-system conditioning (top row, 0..1) and the rod-angle margin (bottom row: the
    smallest angle between a rod and the horizontal [deg]) on the grid ``x`` [nx], ``y`` [ny] m.

    ``conditioning`` and ``rod_margin_deg``: [K, ny, nx], NaN where the pose is unreachable
    (left blank); ``titles``: K column titles. A contour marks ``min_conditioning``; the dotted
    circle is the base radius R.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conditioning = np.asarray(conditioning, dtype=float)
    margin = np.asarray(rod_margin_deg, dtype=float)
    slices = conditioning.shape[0]
    dpi = 100
    fig, axes = plt.subplots(2, slices, figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi,
                             squeeze=False, sharex=True, sharey=True, layout="constrained")
    extent = (x[0], x[-1], y[0], y[-1])
    finite_margin = margin[np.isfinite(margin)]
    top_margin = float(finite_margin.max()) if finite_margin.size else 90.0
    rows = ((conditioning, "viridis", 0.0, 1.0, "conditioning of the multipliers (0 = singular)"),
            (margin, "magma", 0.0, top_margin, "rod-angle margin to horizontal [deg]"))
    phi = np.linspace(0.0, 2.0 * np.pi, 181)
    for r, (values, cmap, vmin, vmax, label) in enumerate(rows):
        for k in range(slices):
            ax = axes[r, k]
            ax.set_facecolor("0.92")
            image = ax.imshow(values[k], origin="lower", extent=extent, cmap=cmap, vmin=vmin,
                              vmax=vmax, interpolation="nearest")
            if r == 0 and np.isfinite(values[k]).any():
                ax.contour(x, y, np.nan_to_num(values[k], nan=-1.0), levels=[min_conditioning],
                           colors="w", linewidths=0.9)
            ax.plot(base_radius * np.cos(phi), base_radius * np.sin(phi), ":", color="0.3", lw=0.8)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=7)
            if r == 0:
                ax.set_title(titles[k], fontsize=9)
            if r == 1:
                ax.set_xlabel("X [m]", fontsize=8)
            if k == 0:
                ax.set_ylabel("Y [m]", fontsize=8)
        bar = fig.colorbar(image, ax=axes[r, :].tolist(), shrink=0.9, pad=0.01)
        bar.set_label(label, fontsize=8)
        bar.ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    save_figure(fig, path, dpi)
