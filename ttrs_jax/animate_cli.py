"""``ttrs animate`` (the robot moving along a trajectory, GIF or MP4) and ``ttrs workspace``
(slices of the reachable workspace, PNG): pictures drawn by :mod:`ttrs_jax.drawing`.

Registered through the ``ttrs.commands`` entry points; JAX and matplotlib are imported only when
a command runs.
"""

from __future__ import annotations

from pathlib import Path

from .checks import add_robot_option, check_range
from .errors import InputError

MAX_FRAMES = 3000
"""Most frames ``ttrs animate`` draws (2.5 min at 20 frames/s)."""
MAX_PIXELS = 4096
"""Largest width or height of a picture [pixels]."""
WORKSPACE_Z = 0.5
"""Platform height of the workspace slices [m]: without stroke limits in the model, Z only moves
the vertical sliders, so the slices do not depend on it."""
_WRITERS = {".gif": "pillow", ".mp4": "ffmpeg"}


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """``WIDTHxHEIGHT`` in pixels, each in [64, MAX_PIXELS]; else :class:`InputError`."""
    try:
        width, height = (int(p) for p in text.lower().split("x"))
    except ValueError:
        raise InputError(f"{option} must be WIDTHxHEIGHT in pixels, e.g. 960x480, got {text!r}") from None
    check_range(f"{option} width and height", (width, height), 64, MAX_PIXELS)
    return width, height


def parse_angles(text: str, option: str = "--angles-deg") -> tuple[float, float, float]:
    """``psi,theta,phi`` in degrees, each finite and in [-90, 90]; else :class:`InputError`."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise InputError(f"{option} takes psi,theta,phi in degrees, e.g. 0,10,0, got {text!r}")
    check_range(f"{option} {text}: each angle [deg]", values, -90.0, 90.0)
    return values


def animation_writer(out: str) -> str:
    """The matplotlib writer for the output's suffix (.gif: Pillow, .mp4: ffmpeg); InputError when
    the suffix is another or ffmpeg is missing."""
    suffix = Path(out).suffix.lower()
    if suffix not in _WRITERS:
        raise InputError(f"{out}: the animation must be a .gif or an .mp4 file")
    writer = _WRITERS[suffix]
    from matplotlib.animation import writers

    if not writers.is_available(writer):
        what = "ffmpeg (for .mp4) is not installed" if writer == "ffmpeg" else "Pillow is not installed"
        raise InputError(f"{out}: cannot write: {what}; install it or write a .gif")
    return writer


def _frame_times(start: float, end: float, fps: float, speed: float):
    import numpy as np

    step = speed / fps
    count = int(np.floor((end - start) / step + 1e-9)) + 1
    if count > MAX_FRAMES:
        raise InputError(f"{count:,} frames ({end - start:.4g} s at --fps {fps:g}, --speed {speed:g}) "
                         f"are more than {MAX_FRAMES:,}; raise --speed or lower --fps")
    return start + step * np.arange(count)


def _animate(args) -> int:
    import jax
    import numpy as np

    import ttrs_jax as tj

    from .checks import robot_from_args
    from .cli import padded_dynamics, read_trajectory_csv
    from .drawing import animate_motion, chain_geometry
    from .workspace import check_results

    writer = animation_writer(args.out)
    size = parse_size(args.size)
    check_range("--fps", args.fps, 1.0, 60.0)
    check_range("--speed", args.speed, 0.0, 1000.0, above=True)
    robot = robot_from_args(args)
    if args.trajectory == "helix":
        times = _frame_times(0.0, float(tj.HELIX_DURATION), args.fps, args.speed)
        result = padded_dynamics(robot, times)
        source = "helix"
    else:
        t, poses, pose_dots, pose_ddots = read_trajectory_csv(args.trajectory)
        all_samples = padded_dynamics(robot, t, (poses, pose_dots, pose_ddots))
        check_results(all_samples, t, args.trajectory)
        times = _frame_times(float(t[0]), float(t[-1]), args.fps, args.speed)
        pick = np.clip(np.searchsorted(t, times - 1e-12), 0, t.size - 1)  # sample at or after
        result = jax.tree.map(lambda a: np.asarray(a)[pick], all_samples)
        times = t[pick]
        source = args.trajectory
    if args.trajectory == "helix":
        check_results(result, times, source)
    joints = np.asarray(result.joint_state.joints)
    forces = np.asarray(result.actuator_forces)
    title = f"3-TTRS on {source}" + (f" ({args.speed:g}x)" if args.speed != 1 else "")
    frames = animate_motion(args.out, chain_geometry(robot), times, joints, forces, fps=args.fps,
                            size=size, title=title, writer=writer)
    print(f"{frames} frames, t = {times[0]:.4g} .. {times[-1]:.4g} s ({source}); "
          f"peak |Q| {np.abs(forces).max():.4g} N")
    print(f"wrote {args.out}")
    return 0


def workspace_slices(robot, axis, slices):
    """(conditioning, rod-angle margin [deg]), each [K, n, n], of the platform centre on the grid
    X, Y = ``axis`` [n] m (rows: Y) at Z = WORKSPACE_Z, for the K orientations ``slices``
    (psi, theta, phi) in degrees; NaN where a guiding point is out of its rod's reach.

    Conditioning: of the multiplier system (:func:`ttrs_jax.multiplier_conditioning`, 0..1);
    margin: the smallest angle between a rod and the horizontal, arcsin(min_i sin u_i).
    """
    import numpy as np

    from .cli import padded_dynamics

    x, y = np.meshgrid(axis, axis)  # [n, n], rows Y
    poses = np.zeros((len(slices), x.size, 6))
    poses[:, :, 0], poses[:, :, 1], poses[:, :, 2] = x.ravel(), y.ravel(), WORKSPACE_Z
    poses[:, :, 3:] = np.deg2rad(np.asarray(slices, dtype=float))[:, None, :]
    poses = poses.reshape(-1, 6)
    zeros = np.zeros_like(poses)
    result = padded_dynamics(robot, np.zeros(len(poses)), (poses, zeros, zeros))
    reachable = np.asarray(result.joint_state.reachable).reshape(len(slices), *x.shape)
    conditioning = np.where(reachable, np.asarray(result.conditioning).reshape(reachable.shape), np.nan)
    sines = np.asarray(result.joint_state.rod_sines).min(axis=-1).reshape(reachable.shape)
    margin = np.where(reachable, np.degrees(np.arcsin(np.clip(sines, 0.0, 1.0))), np.nan)
    return conditioning, margin


MAX_WORKSPACE_SLICES = 12
"""Most ``--angles-deg`` slices of ``ttrs workspace`` (one figure column each)."""


def _workspace(args) -> int:
    import numpy as np

    from .checks import robot_from_args
    from .drawing import plot_workspace

    if Path(args.out).suffix.lower() not in (".png", ".pdf", ".svg"):
        raise InputError(f"{args.out}: the workspace figure must be a .png, .pdf or .svg file")
    check_range("--grid", args.grid, 11, 801)
    size = parse_size(args.size)
    slices = [parse_angles(a) for a in args.angles_deg or ("0,0,0", "0,20,0", "30,0,0")]
    if len(slices) > MAX_WORKSPACE_SLICES:  # one figure column each
        raise InputError(f"--angles-deg: at most {MAX_WORKSPACE_SLICES} slices, got {len(slices)}")
    check_range("--min-conditioning", args.min_conditioning, 0.0, 1.0)
    robot = robot_from_args(args)
    reach = float(robot.rod_length) + float(robot.platform_radius)
    half = reach if args.half_width is None else args.half_width
    check_range("--half-width", half, 0.0, 10.0, above=True)
    axis = np.linspace(-half, half, int(args.grid))
    conditioning, margin = workspace_slices(robot, axis, slices)
    titles = [f"psi, theta, phi = {p:g}, {t:g}, {f:g} deg" for p, t, f in slices]
    plot_workspace(args.out, axis, axis, conditioning, margin, titles,
                   min_conditioning=args.min_conditioning, base_radius=float(robot.base_radius),
                   size=size, title="3-TTRS reachable workspace, platform centre X, Y (blank: out of "
                   "reach; white line: --min-conditioning; dotted: base circle R)")
    for k, name in enumerate(titles):
        share = np.isfinite(conditioning[k]).mean() * 100
        inside = conditioning[k][np.isfinite(conditioning[k])]
        worst = f", conditioning {inside.min():.3g} .. {inside.max():.3g}" if inside.size else ""
        print(f"{name}: {share:.1f} % of the grid reachable{worst}")
    print(f"wrote {args.out}")
    return 0


def register_animate(subparsers) -> None:
    """Add ``ttrs animate``."""
    p = subparsers.add_parser(
        "animate",
        help="animation of the robot along a trajectory (GIF or MP4), with the six forces",
        description="A 3-D drawing of base, sliders, rods and platform moving along the paper's "
        "helix or a CSV trajectory (as ttrs simulate reads it), with the actuator forces Q1..Q6 as "
        "bars beside it. GIF through Pillow, MP4 through ffmpeg (when installed).",
    )
    p.add_argument("trajectory", nargs="?", default="helix", help="'helix' or a CSV file (default helix)")
    add_robot_option(p)
    p.add_argument("--out", required=True, help="output animation: .gif or .mp4")
    p.add_argument("--fps", type=float, default=20.0, help="frames per second, 1..60 (default 20)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="playback speed: trajectory seconds per second of animation (default 1)")
    p.add_argument("--size", default="960x480",
                   help="WIDTHxHEIGHT pixels (default 960x480)")
    p.set_defaults(func=_animate)


def register_workspace(subparsers) -> None:
    """Add ``ttrs workspace``."""
    from .cli import DEFAULT_MIN_CONDITIONING

    p = subparsers.add_parser(
        "workspace",
        help="slices of the reachable workspace: multiplier conditioning and rod-angle margin (PNG)",
        description="Platform-centre X, Y slices of the reachable workspace at fixed orientations, "
        "coloured by the conditioning of the multiplier system (0 = singular) and by the smallest "
        "angle between a rod and the horizontal. The model has no stroke limits, so the height Z "
        f"only moves the vertical sliders (the slices are drawn at Z = {WORKSPACE_Z:g} m).",
    )
    add_robot_option(p)
    p.add_argument("--out", required=True, help="output figure: .png, .pdf or .svg")
    p.add_argument("--angles-deg", nargs="+", metavar="PSI,THETA,PHI",
                   help="orientation of each slice in degrees (default 0,0,0 0,20,0 30,0,0)")
    p.add_argument("--grid", type=int, default=161, help="grid points per axis (default 161)")
    p.add_argument("--half-width", type=float, default=None,
                   help="half-width of the X, Y grid [m] (default rod length + platform radius)")
    p.add_argument("--min-conditioning", type=float, default=DEFAULT_MIN_CONDITIONING,
                   help=f"conditioning drawn as a contour (default {DEFAULT_MIN_CONDITIONING:g}, "
                   "as simulate warns)")
    p.add_argument("--size", default="1200x720",
                   help="WIDTHxHEIGHT pixels (default 1200x720)")
    p.set_defaults(func=_workspace)
