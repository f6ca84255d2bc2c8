"""Outputs of an identification: the identified robot file with its ``[identification]`` table,
plots (matplotlib, imported only here) and a markdown summary. Everything is written atomically:
the report is built in a temporary folder and its files are moved into place at the end (by
``ttrs identify`` only after the robot file is in place), and the robot file goes through
:func:`ttrs_jax.save_robot` (temporary file and rename).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

import ttrs_jax as tj
from ttrs_jax.io import TEMP_PREFIX, check_output_folder
from ttrs_jax.parameters import PARAMETER_GROUPS, PARAMETER_NAMES, PARAMETER_UNITS, parameter_vector

from .estimate import HIGH_CONDITION_NUMBER
from .pipeline import Identification


def _value(x) -> str:
    x = np.asarray(x, dtype=float)
    def fmt(v):
        if np.isnan(v):
            return "nan"
        return "inf" if v == np.inf else "-inf" if v == -np.inf else repr(float(v))

    if x.ndim == 0:
        return fmt(x)
    return "[" + ", ".join(fmt(v) for v in x.ravel()) + "]"


def _strings(items) -> str:
    return "[" + ", ".join(json.dumps(s) for s in items) + "]"


def _grouped(values) -> dict[str, dict[str, np.ndarray]]:
    """[21] values -> {"masses": {key: value}, "friction": {key: value}} (robot-file layout)."""
    out: dict[str, dict[str, np.ndarray]] = {"masses": {}, "friction": {}}
    i = 0
    for _, table, key, length, _ in PARAMETER_GROUPS:
        size = length or 1
        out[table][key] = values[i] if length is None else values[i : i + size]
        i += size
    return out


def identification_table(result: Identification) -> str:
    """The ``[identification]`` TOML table text (std and relative std in the robot-file layout)."""
    est = result.estimate
    lines = [
        "[identification]",
        f"source = {json.dumps(result.source)}",
        'method = "lumped-model regressor (exact, autodiff), pivoted-QR base parameters, OLS then '
        'per-actuator WLS, Gautier relative std, BFGS refinement with masses and friction >= 0"',
        "note = \"unidentifiable parameters keep the input file's value; "
        "identified_combinations states what the log determines instead\"",
        f"samples_fit = {result.samples_fit}",
        f"samples_validation = {result.samples_validation}",
        f"sample_rate_hz = {_value(result.sample_rate)}",
        f"cutoff_hz = {_value(result.cutoff)}",
        f"decimate = {result.decimate}",
        f"rank = {est.base.rank}",
        f"condition_number = {_value(est.condition_number)}",
        f"unidentifiable = {_strings(est.unidentifiable)}",
        f"poorly_determined = {_strings(est.poorly_determined)}",
        f"identified_combinations = {_strings(c.text() for c in est.combinations)}",
        f"combination_values = {_value([c.value for c in est.combinations])}",
        f"combination_std = {_value([c.std for c in est.combinations])}",
        f"residual_rms = {_value(est.residual_rms)}",
        f"validation_rms = {_value(result.validation_rms)}",
        f"noise_std = {_value(est.noise_std)}",
        f"refinement = {json.dumps(est.refinement)}",
    ]
    if est.ill_conditioned:
        lines.append(f"caution = {json.dumps(condition_caution(est))}")
    if result.mass_prior is not None:
        lines[3] = (
            "note = \"mass prior: masses are Gaussian posterior (MAP) estimates from the log and a "
            "prior centred on the input file's masses (std in prior_std); unidentifiable lists "
            "the keys the log alone cannot determine, whose values the prior supplied; "
            "prior_dominated lists the estimates with std > 0.5 prior std (mostly the input "
            "file's value, not the log's)\"")
        lines += [
            f"mass_prior_relative_std = {_value(result.mass_prior)}",
            f"mass_prior_floor_kg = {_value(result.mass_prior_floor)}",
            f"prior_dominated = {_strings(est.prior_dominated)}",
        ]
    if result.pose_check is not None:
        pc = result.pose_check
        lines += [
            "pose_residual_note = \"measured pose minus forward kinematics of q1..q6, columns "
            "X, Y, Z [m], psi, theta, phi [rad]\"",
            f"pose_check_samples = {pc.samples}",
            f"pose_residual_rms = {_value(pc.rms)}",
            f"pose_residual_max = {_value(pc.max)}",
        ]
    lines.append("")
    tables = [("std", est.std), ("relative_std_percent", est.relative_std)]
    if est.prior_std is not None:
        tables.append(("prior_std", est.prior_std))
    for name, values in tables:
        for table, entries in _grouped(values).items():
            if name == "prior_std" and table != "masses":
                continue  # no prior on friction
            lines.append(f"[identification.{name}.{table}]")
            lines += [f"{key} = {_value(v)}" for key, v in entries.items()]
            lines.append("")
    lines += real_log_tables(result)
    if result.payload_inertia is not None:
        lines.append(payload_inertia_table(result))
    return "\n".join(lines)


def _bools(items) -> str:
    return "[" + ", ".join("true" if b else "false" for b in items) + "]"


def real_log_tables(result: Identification) -> list[str]:
    """Lines of the ``[identification.segments]``, ``.offsets``, ``.robust`` and
    ``.torque_constants`` TOML tables: what the handling of a real log did (segments between
    gaps and the samples each kept, force offsets with their std and the unidentifiable ones,
    the outliers of a robust fit by log, line and channel, the force constants of a current
    log). Tables without content are left out (segments are always listed)."""
    lines = []
    if result.logs:
        lines += [
            "[identification.logs]",
            "note = \"logs fitted together (normal equations summed); payload_added_kg: the known "
            "payload mass added in each log (entered through the known term); payload_com_m: its "
            "centre of mass (platform frame, from the platform centre; nan: at the centre)\"",
            f"names = {_strings(result.logs)}",
        ]
        if result.payload_added is not None:
            lines.append(f"payload_added_kg = {_value(result.payload_added)}")
        if result.payload_com is not None:
            lines.append("payload_com_m = [" + ", ".join(
                _value([np.nan] * 3 if c is None else c) for c in result.payload_com) + "]")
        if result.validated is not None:
            lines.append(f"validation_log = {json.dumps(result.validated)}")
        lines.append("")
    seg = result.segments
    if seg:
        lines += [
            "[identification.segments]",
            "note = \"stretches of each log between gaps (steps above the gap threshold), each "
            "filtered and trimmed alone; kept: samples left after trimming the filter transients "
            "(0: dropped, too short for the filter); resampled: jittered timestamps, filtered on "
            "a uniform grid; lines are CSV lines (sample + 2)\"",
            f"count = {len(seg)}",
            f"dropped = {sum(1 for s in seg if not s.kept)}",
            f"log = {_strings(s.source for s in seg)}",
            f"first_line = [{', '.join(str(s.start + 2) for s in seg)}]",
            f"last_line = [{', '.join(str(s.stop + 1) for s in seg)}]",
            f"t_start = {_value([s.t_start for s in seg])}",
            f"t_stop = {_value([s.t_stop for s in seg])}",
            f"samples = [{', '.join(str(s.stop - s.start) for s in seg)}]",
            f"kept = [{', '.join(str(s.kept) for s in seg)}]",
            f"resampled = {_bools(s.jittered for s in seg)}",
            "",
        ]
    off = result.offsets
    if off is not None:
        from .offsets import OFFSET_NAMES

        lines += [
            "[identification.offsets]",
            "note = \"constant force offset per channel [N], fitted with the masses and friction; "
            "told apart from the Coulomb friction only where the actuator moves both ways: an "
            "unidentifiable offset (std inf) is confounded with its actuator's Coulomb "
            "coefficient, which keeps the input file's value (their sum is in "
            "identified_combinations)\"",
            f"names = {_strings(OFFSET_NAMES)}",
            f"values = {_value(off.values)}",
            f"std = {_value(off.std)}",
            f"identifiable = {_bools(off.identifiable)}",
            f"unidentifiable = {_strings(off.unidentifiable)}",
            "",
        ]
    rob = result.robust
    if rob is None and result.robust_method == "auto":
        from .robust import outlier_threshold

        lines += [
            "[identification.robust]",
            f"note = \"--robust auto: the least-squares residuals have no sample beyond "
            f"{outlier_threshold(6 * result.samples_fit):.3g} robust noise scales (1.4826 MAD), "
            "so the fit is least squares\"",
            'method = "none"',
            "outliers = 0",
            "",
        ]
    if rob is not None:
        from .robust import HUBER_K

        out = rob.outliers
        lines += [
            "[identification.robust]",
            f"note = \"Huber M-estimate (k = {HUBER_K:g}) by iteratively reweighted least squares, "
            "sandwich covariance; an outlier is a sample channel whose residual exceeds "
            f"{rob.threshold:.3g} robust noise scales (1.4826 MAD); lines are CSV lines "
            "(sample + 2)\"",
            f"method = {json.dumps(rob.method)}",
            f"iterations = {rob.iterations}",
            f"noise_scale = {_value(rob.scale)}",
            f"outliers = {len(out)}",
            f"outlier_log = {_strings(o.source for o in out)}",
            f"outlier_lines = [{', '.join(str(o.line) for o in out)}]",
            f"outlier_channels = {_strings(o.channel for o in out)}",
            f"outlier_residuals = {_value([o.residual for o in out])}",
            "",
        ]
    k = result.torque_constants
    if k is not None:
        lines += [
            "[identification.torque_constants]",
            "note = \"force constants Q_j = k_j i_j [N/A] the logged motor currents were converted "
            "with (std 0: given) or identified with (std > 0); also written to [actuators]\"",
            f"origin = {json.dumps(k.origin)}",
            f"values = {_value(k.values)}",
            f"std = {_value(k.std)}",
        ]
        if k.nominal is not None:
            lines += [f"nominal = {_value(k.nominal)}", f"ratio_to_nominal = {_value(k.ratio)}",
                      f"scale = {_value(k.scale)}"]
        lines.append("")
    return lines


def real_log_markdown(result: Identification) -> list[str]:
    """Markdown lines on segments, offsets, outliers and force constants (see
    :func:`real_log_tables`)."""
    out = []
    if result.logs:
        added = result.payload_added or (0.0,) * len(result.logs)
        coms = result.payload_com or (None,) * len(result.logs)
        out += ["Logs fitted together:", ""]
        for name, dm, com in zip(result.logs, added, coms, strict=True):
            where = "" if com is None else f" at ({', '.join(f'{x:g}' for x in com)}) m"
            held = " (held out whole for validation)" if name == result.validated else ""
            out.append(f"- {name}: added payload {dm:g} kg{where}{held}")
        out.append("")
    seg = result.segments
    if seg:
        several = len({s.source for s in seg}) > 1
        out += [f"Segments between gaps ({len(seg)}, each filtered and trimmed alone):", "",
                "| " + ("log | " if several else "") + "lines | t [s] | samples | kept | resampled |",
                "|---|" + ("---|" if several else "") + "---|---|---|---|"]
        for s in seg:
            out.append("| " + (f"{s.source} | " if several else "")
                       + f"{s.start + 2}-{s.stop + 1} | {s.t_start:.6g}-{s.t_stop:.6g} | "
                       f"{s.stop - s.start} | {s.kept or 'dropped'} | {'yes' if s.jittered else 'no'} |")
        out.append("")
    if result.offsets is not None:
        out += [f"Force offsets: {result.offsets.text()}.", ""]
    if result.robust is not None:
        out += [result.robust.text(limit=200)[0].upper() + result.robust.text(limit=200)[1:] + ".",
                ""]
    elif result.robust_method == "auto":
        from .robust import outlier_threshold

        out += [f"Outliers: none (no least-squares residual beyond "
                f"{outlier_threshold(6 * result.samples_fit):.3g} robust "
                "noise scales; least-squares fit).", ""]
    if result.torque_constants is not None:
        text = result.torque_constants.text()
        out += [text[0].upper() + text[1:] + ".", ""]
    return out


def _matrix(x) -> str:
    return "[" + ", ".join(_value(row) for row in np.asarray(x, dtype=float)) + "]"


def payload_inertia_table(result: Identification) -> str:
    """The ``[identification.payload_inertia]`` TOML table text ('' without the option)."""
    p = result.payload_inertia
    if p is None:
        return ""
    from .payload_inertia import PI_NAMES, PI_UNITS

    lines = [
        "[identification.payload_inertia]",
        'method = "continuous-mass model (ttrs_jax.rigid_bodies), payload regressor by autodiff, '
        "estimated jointly with the lumped sliders, rod and friction; platform mass taken from the "
        'input file; pivoted-QR base parameters, OLS then per-actuator WLS"',
        'convention = "pi = (m, m c_x, m c_y, m c_z, I_xx, I_xy, I_xz, I_yy, I_yz, I_zz): mass [kg], '
        "first moments [kg m] and inertia about the platform centre o [kg m^2], platform frame; "
        "com from o [m] and inertia about the centre of mass [kg m^2], platform frame, are derived "
        '(parallel-axis theorem), their std by linear error propagation"',
        "note = \"the robot file has no payload centre of mass or inertia: [masses] keeps the lumped "
        "point-mass estimate; unidentifiable pi entries keep the input file's value (point mass at "
        "o: 0) with std inf, and derived values that depend on them are nan\"",
        f"parameters = {_strings(PI_NAMES)}",
        f"units = {_strings(PI_UNITS)}",
        f"pi = {_value(p.pi)}",
        f"std = {_value(p.pi_std)}",
        f"relative_std_percent = {_value(p.relative_std)}",
        f"mass = {_value(p.mass)}",
        f"mass_std = {_value(p.mass_std)}",
        f"com = {_value(p.com)}",
        f"com_std = {_value(p.com_std)}",
        f"inertia = {_matrix(p.inertia)}",
        f"inertia_std = {_matrix(p.inertia_std)}",
        f"unidentifiable = {_strings(p.unidentifiable)}",
        f"poorly_determined = {_strings(p.poorly_determined)}",
        f"platform_mass_assumed = {_value(p.platform_mass)}",
        f"rank = {p.rank}",
        f"condition_number = {_value(p.condition_number)}",
        f"residual_rms = {_value(p.residual_rms)}",
        f"validation_rms = {_value(p.validation_rms)}",
        f"noise_std = {_value(p.noise_std)}",
    ]
    if p.physically_consistent is not None:
        lines.append(f"physically_consistent = {'true' if p.physically_consistent else 'false'}")
    lines.append("")
    return "\n".join(lines)


def payload_inertia_text(result: Identification) -> str:
    """One line on the payload inertial parameters ('' without the option)."""
    p = result.payload_inertia
    if p is None:
        return ""
    fmt = lambda v: " ".join(f"{x:.4g}" for x in np.ravel(v))  # noqa: E731
    diag, diag_std = np.diag(p.inertia), np.diag(p.inertia_std)
    return (f"payload (continuous-mass model, platform {p.platform_mass:g} kg from the input file): "
            f"mass {p.mass:.4g} +- {p.mass_std:.2g} kg; com [m] {fmt(p.com)} +- {fmt(p.com_std)}; "
            f"inertia diagonal about the com [kg m^2] {fmt(diag)} +- {fmt(diag_std)}; "
            f"unidentifiable: {', '.join(p.unidentifiable) or 'none'}; poorly determined: "
            f"{', '.join(p.poorly_determined) or 'none'}; held-out force RMS with this model [N]: "
            f"{' '.join(f'{v:.3g}' for v in p.validation_rms)}")


def condition_caution(est) -> str:
    """A sentence on std that may understate the error ('' unless ``est.ill_conditioned``)."""
    if not est.ill_conditioned:
        return ""
    return (f"condition number {est.condition_number:.4g} > {HIGH_CONDITION_NUMBER:g}: "
            "the std (also of the combinations) count the force noise only; errors of the "
            "regressor itself (encoder quantisation, filtering), amplified by the condition "
            "number, can put estimates several std off when the force noise is small")


def write_robot_file(result: Identification, path: str | os.PathLike,
                     torque_constants=None) -> None:
    """The identified robot file (complete schema + ``[identification]``), atomically, with an
    ``[actuators]`` table of the force constants [6] (N/A) of a current log (those of
    ``result.torque_constants``) or else of ``torque_constants`` (e.g. the input file's)."""
    from ttrs_jax.robot import torque_constants_table

    if result.torque_constants is not None:
        torque_constants = result.torque_constants.values
    actuators = "" if torque_constants is None else torque_constants_table(torque_constants) + "\n"
    tj.save_robot(result.robot, path, extra_tables=actuators + identification_table(result))


def status(est, i) -> str:
    """A few words on parameter i: identified, poorly determined, prior-dominated, or
    unidentifiable (input value kept, or supplied by the mass prior)."""
    name = PARAMETER_NAMES[i]
    dominated = name in est.prior_dominated
    if not est.identifiable[i]:
        if np.isfinite(est.std[i]):
            return "unidentifiable from the log: prior + data" + (" (prior-dominated)" if dominated
                                                                  else "")
        return "unidentifiable (input value kept)"
    if dominated:
        return "prior-dominated"
    if name in est.poorly_determined:
        return "poorly determined"
    return "identified"


def pose_check_text(result: Identification) -> str:
    """One sentence on the measured-pose check ('' without pose columns)."""
    pc = result.pose_check
    if pc is None:
        return ""
    fmt = lambda v: " ".join(f"{x:.3g}" for x in v)  # noqa: E731
    return (f"measured pose vs forward kinematics on {pc.samples} samples (X Y Z [m], psi theta "
            f"phi [rad]): RMS {fmt(pc.rms)}; max {fmt(pc.max)}")


def summary_markdown(result: Identification, truth=None) -> str:
    """A short markdown summary (``truth``: optional robot with the true values, for examples)."""
    est = result.estimate
    prior = np.asarray(parameter_vector(result.prior), dtype=float)
    true = None if truth is None else np.asarray(parameter_vector(truth), dtype=float)
    out = [
        f"# Identification of {result.source}",
        "",
        f"{result.samples_fit} samples fitted, {result.samples_validation} held out; sample rate "
        f"{result.sample_rate:.6g} Hz, filter cut-off {result.cutoff:.4g} Hz, decimation "
        f"{result.decimate}. Base-parameter rank {est.base.rank} of {len(PARAMETER_NAMES)}, "
        f"condition number {est.condition_number:.4g}.",
        "",
    ]
    if est.ill_conditioned:
        out += [f"Caution: {condition_caution(est)}.", ""]
    if result.mass_prior is not None:
        out += [
            f"Mass prior: Gaussian, std = max({result.mass_prior:g} x input mass, "
            f"{result.mass_prior_floor:g} kg). Prior-dominated (std > 0.5 prior std): "
            f"{', '.join(est.prior_dominated) or 'none'}.",
            "",
        ]
    if result.pose_check is not None:
        out += [pose_check_text(result)[0].upper() + pose_check_text(result)[1:] + ".", ""]
    out += [
        "| parameter | unit | input | identified | std | rel. std [%] |"
        + (" true |" if true is not None else "") + " status |",
        "|---|---|---|---|---|---|" + ("---|" if true is not None else "") + "---|",
    ]
    for i, name in enumerate(PARAMETER_NAMES):
        row = (f"| {name} | {PARAMETER_UNITS[i]} | {prior[i]:.5g} | {est.theta[i]:.5g} | "
               f"{est.std[i]:.3g} | {est.relative_std[i]:.3g} |")
        if true is not None:
            row += f" {true[i]:.5g} |"
        out.append(row + f" {status(est, i)} |")
    out += ["", "Identified combinations (unidentifiable parameters):", ""]
    out += [f"- `{c.text()}`" for c in est.combinations] or ["- none"]
    out += ["", "| actuator | noise std [N] | fit RMS [N] | held-out RMS [N] |", "|---|---|---|---|"]
    for j in range(6):
        out.append(f"| Q{j + 1} | {est.noise_std[j]:.4g} | {est.residual_rms[j]:.4g} | "
                   f"{result.validation_rms[j]:.4g} |")
    out += ["", f"Refinement: {est.refinement}.", ""]
    out += real_log_markdown(result)
    if result.payload_inertia is not None:
        text = payload_inertia_text(result)
        out += [text[0].upper() + text[1:] + ".", ""]
    return "\n".join(out)


def _plots(result: Identification, folder: Path, truth=None) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    plot = result.plot
    if plot:
        t, meas, pred = plot["times"], plot["measured"], plot["predicted"]
        which = "held-out segment" if plot["held_out"] else "fit segment (no held-out data)"
        for fname, residual in (("forces.png", False), ("residuals.png", True)):
            fig, axes = plt.subplots(3, 2, figsize=(10, 7), sharex=True)
            for j, ax in enumerate(axes.T.ravel()):
                if residual:
                    ax.plot(t, meas[:, j] - pred[:, j], lw=0.6)
                    ax.set_ylabel(f"Q{j + 1} residual [N]")
                else:
                    ax.plot(t, meas[:, j], lw=0.6, label="measured")
                    ax.plot(t, pred[:, j], lw=1.0, label="predicted")
                    ax.set_ylabel(f"Q{j + 1} [N]")
                ax.grid(alpha=0.3)
            axes[0, 0].legend(fontsize=8) if not residual else None
            for ax in axes[-1]:
                ax.set_xlabel("t [s]")
            fig.suptitle(("Residuals" if residual else "Measured vs predicted forces") + f": {which}")
            fig.tight_layout()
            fig.savefig(folder / fname, dpi=110)
            plt.close(fig)
            names.append(fname)
    est = result.estimate
    prior = np.asarray(parameter_vector(result.prior), dtype=float)
    true = None if truth is None else np.asarray(parameter_vector(truth), dtype=float)
    groups = (("masses [kg]", range(0, 9)), ("Coulomb friction [N]", range(9, 15)),
              ("viscous friction [N s/m]", range(15, 21)))
    fig, axes = plt.subplots(3, 1, figsize=(10, 9))
    for ax, (label, idx) in zip(axes, groups, strict=True):
        idx = list(idx)
        x = np.arange(len(idx))
        ok = est.identifiable[idx]
        err = np.where(ok, 3 * est.std[idx], 0.0)
        ax.errorbar(x[ok], est.theta[idx][ok], yerr=err[ok], fmt="o", capsize=3,
                    label="identified +- 3 std")
        supplied = ~ok & np.isfinite(est.std[idx])  # unidentifiable, given by the mass prior
        if supplied.any():
            ax.errorbar(x[supplied], est.theta[idx][supplied], yerr=3 * est.std[idx][supplied],
                        fmt="D", color="C1", capsize=3, label="prior + data +- 3 std")
        kept = ~ok & ~supplied
        ax.plot(x[kept], prior[idx][kept], "x", color="gray", label="unidentifiable (input kept)")
        ax.plot(x, prior[idx], "_", color="k", ms=12, label="input file")
        if true is not None:
            ax.plot(x, true[idx], "s", mfc="none", color="C3", label="true")
        ax.set_xticks(x, [PARAMETER_NAMES[i] for i in idx], rotation=30, fontsize=8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=4)
    fig.tight_layout()
    fig.savefig(folder / "parameters.png", dpi=110)
    plt.close(fig)
    names.append("parameters.png")
    return names


@contextlib.contextmanager
def staged_report(result: Identification, folder: str | os.PathLike,
                  truth=None) -> Iterator[Callable[[], list[Path]]]:
    """Make the report files (see :func:`write_report`) in a temporary folder in the nearest
    existing folder above ``folder``, and yield a function that moves them into ``folder``
    (created, with its parents, only then). Without that call, and on an error, nothing is left
    behind. ``ttrs identify`` calls it once the robot file is in place."""
    from ttrs_jax.interrupts import deferred

    folder = Path(folder)
    base = check_output_folder(folder)
    with deferred():  # a signal waits until the folder exists and the cleanup below owns it
        tmp = Path(tempfile.mkdtemp(dir=base, prefix=TEMP_PREFIX))  # short: long names fit
    try:
        names = _plots(result, tmp, truth)
        (tmp / "summary.md").write_text(summary_markdown(result, truth))
        names.append("summary.md")

        def commit() -> list[Path]:
            folder.mkdir(parents=True, exist_ok=True)
            for name in names:
                os.replace(tmp / name, folder / name)
            return [folder / n for n in names]

        yield commit
    finally:
        with deferred():
            shutil.rmtree(tmp, ignore_errors=True)


def write_report(result: Identification, folder: str | os.PathLike, truth=None) -> list[Path]:
    """Write ``summary.md``, ``forces.png``, ``residuals.png`` and ``parameters.png`` into
    ``folder`` (created if needed); files appear only once all of them are made."""
    with staged_report(result, folder, truth) as commit:
        return commit()
