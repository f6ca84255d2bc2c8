"""Identification from logs with the defects of real controllers (issue 18): jittered timestamps,
gaps, constant force offsets. Synthetic logs of the project's own dynamics (1 kHz, 1 um encoders,
force noise N(0, 0.2^2) N, 3 s) with and without each defect.

Oracles: the truth behind the log; the clean log's standard deviations (equal to the
Cramer-Rao bound, tests/test_identification.py) scaled by sqrt(samples), or the Cramer-Rao
bound of the exact regressor with the offset columns; the exact joint states for the
resampled derivatives.
"""

import jax
import numpy as np
import pytest

import ttrs_jax as tj
from identification import (
    PARAMETER_NAMES,
    exciting_trajectory,
    identify,
    parameter_vector,
    regressor,
    simulate_log,
    true_test_robot,
)
from identification.filtering import differentiate, trim_samples
from identification.log import MotionLog, validate_columns
from identification.segments import segment_states
from ttrs_jax.errors import InputError

RATE = 1000.0
NOISE = 0.2
SECONDS = 3.0
OFFSETS = np.array([0.3, -0.5, 0.7, 1.0, -0.8, 0.45])


def _within(result, truth, sigmas=4.0):
    est = result.estimate
    z = (est.theta - np.asarray(parameter_vector(truth))) / est.std
    ok = np.isfinite(est.std)
    assert np.all(np.abs(z[ok]) < sigmas), dict(zip(PARAMETER_NAMES, np.round(z, 2), strict=True))


def _std_bound(result, clean, factor=1.5):
    """std at most factor x the clean log's, scaled by sqrt(fitted samples)."""
    scale = np.sqrt(clean.samples_fit / result.samples_fit)
    ratio = result.estimate.std / (clean.estimate.std * scale)
    assert np.all(ratio < factor), dict(zip(PARAMETER_NAMES, np.round(ratio, 3), strict=True))


@pytest.fixture(scope="module")
def truth():
    return true_test_robot()


@pytest.fixture(scope="module")
def clean(truth):
    times = np.arange(int(SECONDS * RATE)) / RATE
    log, exact = simulate_log(truth, times, force_noise=NOISE, seed=3, return_truth=True)
    return log, exact, identify(log, tj.paper_robot())


@pytest.fixture(scope="module")
def jittered(truth):
    rng = np.random.default_rng(7)
    steps = (1.0 + 0.2 * rng.uniform(-1.0, 1.0, int(SECONDS * RATE) - 1)) / RATE  # 20 % jitter
    times = np.r_[0.0, np.cumsum(steps)]
    log, exact = simulate_log(truth, times, force_noise=NOISE, seed=4, return_truth=True)
    return log, exact, identify(log, tj.paper_robot())


GAPS = ((0.8, 0.05), (1.6, 0.12), (2.4, 0.2))  # (start [s], length [s])


@pytest.fixture(scope="module")
def gapped(truth):
    times = np.arange(int((SECONDS + 0.37) * RATE)) / RATE
    for start, length in GAPS:
        times = times[~((times > start) & (times < start + length))]
    log = simulate_log(truth, times, force_noise=NOISE, seed=5)
    return log, identify(log, tj.paper_robot())


def test_uniform_log_is_filtered_exactly_as_before(clean):
    log, _, result = clean
    states = segment_states(log.times, log.joints)
    q_f, qd, qdd, cutoff = differentiate(log.times, log.joints)
    trim = trim_samples(RATE, cutoff)
    np.testing.assert_array_equal(states.index, np.arange(trim, len(log) - trim))
    for a, b in ((states.positions, q_f), (states.velocities, qd), (states.accelerations, qdd)):
        np.testing.assert_array_equal(a, b[trim:-trim])
    assert len(result.segments) == 1 and not result.segments[0].jittered
    assert result.segments[0].kept == len(log) - 2 * trim


def test_resampled_derivatives_as_accurate_as_uniform_ones(clean, jittered):
    errors = []
    for log, exact, _ in (clean, jittered):
        s = segment_states(log.times, log.joints)
        errors.append([np.sqrt(np.mean((s.velocities - exact["qd"][s.index]) ** 2)),
                       np.sqrt(np.mean((s.accelerations - exact["qdd"][s.index]) ** 2))])
    (v0, a0), (v1, a1) = errors
    assert jittered[2].segments[0].jittered
    # the spline resampling adds at most 30 % to the filter's own (noise-dominated) error
    assert v1 < 1.3 * v0 and a1 < 1.3 * a0, errors


def test_jittered_log_identified_at_the_clean_bound(clean, jittered, truth):
    result = jittered[2]
    assert result.estimate.unidentifiable == ()
    _within(result, truth)
    _std_bound(result, clean[2])
    np.testing.assert_allclose(result.validation_rms, NOISE, rtol=0.15)


def test_jitter_above_tolerance_is_refused_with_line(clean):
    log = clean[0]
    cols = {"t": log.times.copy()}
    cols.update({f"q{j + 1}": log.joints[:, j] for j in range(6)})
    cols.update({f"Q{j + 1}": log.forces[:, j] for j in range(6)})
    cols["t"][500:] += 0.0006  # one step of 1.6 ms: 60 % off, not a gap (3 ms)
    with pytest.raises(InputError, match=r"non-uniform sampling at line 502 .*--max-jitter"):
        validate_columns(cols, "log.csv")
    validate_columns(cols, "log.csv", max_jitter=0.7)  # raised tolerance: accepted
    validate_columns(cols, "log.csv", max_gap=0.0015)  # or a gap there
    with pytest.raises(InputError, match="gap threshold 0.0005 s must be above the median"):
        validate_columns(cols, "log.csv", max_gap=0.0005)


def test_gaps_split_the_log_into_segments_filtered_alone(clean, gapped, truth):
    log, result = gapped
    trim = trim_samples(RATE, result.cutoff)
    assert len(result.segments) == 4
    steps = np.diff(log.times)
    for seg, (start, length) in zip(result.segments[1:], GAPS, strict=True):
        assert abs(seg.t_start - (start + length)) < 2e-3
        assert steps[seg.start - 1] > 0.04  # the gap is before the segment's first sample
    assert [s.kept for s in result.segments] == [s.stop - s.start - 2 * trim for s in result.segments]
    assert result.samples_fit + result.samples_validation == sum(s.kept for s in result.segments)
    assert result.estimate.unidentifiable == ()
    _within(result, truth)
    _std_bound(result, clean[2])
    np.testing.assert_allclose(result.validation_rms, NOISE, rtol=0.15)


def test_segment_too_short_for_the_filter_is_dropped_and_listed(truth):
    times = np.arange(2500) / RATE
    times = times[(times < 1.0) | ((times > 1.1) & (times < 1.15)) | (times > 1.25)]
    log = simulate_log(truth, times, force_noise=NOISE, seed=6)
    states = segment_states(log.times, log.joints)
    kept = [s.kept for s in states.segments]
    assert len(kept) == 3 and kept[1] == 0 and kept[0] > 0 and kept[2] > 0
    assert "dropped" in states.segments[1].text()
    assert not np.any((log.times[states.index] > 1.1) & (log.times[states.index] < 1.2))


@pytest.fixture(scope="module")
def offset_fit(clean):
    log, exact, _ = clean
    shifted = MotionLog(log.times, log.joints, log.forces + OFFSETS, None, "offsets")
    return exact, identify(shifted, tj.paper_robot(), offsets=True), shifted


def test_offsets_identified_at_the_cramer_rao_bound(offset_fit, truth):
    exact, result, _ = offset_fit
    est, off = result.estimate, result.offsets
    assert est.unidentifiable == () and off.unidentifiable == ()
    _within(result, truth)
    z = (off.values - OFFSETS) / off.std
    assert np.all(np.abs(z) < 4.0), z
    # independent bound: the exact regressor with six constant columns, on the fitted samples
    trim = trim_samples(RATE, result.cutoff)
    s = slice(trim, trim + result.samples_fit)
    y, valid = jax.jit(jax.vmap(regressor, (None, 0, 0, 0)))(
        truth, exact["joints"][s], exact["qd"][s], exact["qdd"][s])
    assert np.all(np.asarray(valid))
    y = np.asarray(y)
    y = np.concatenate([y, np.broadcast_to(np.eye(6), (y.shape[0], 6, 6))], axis=-1)
    bound = np.sqrt(np.diag(np.linalg.inv(np.einsum("njp,njq->pq", y, y) / NOISE**2)))
    ratio = np.r_[est.std, off.std] / bound
    assert np.all((ratio > 0.85) & (ratio < 1.15)), np.round(ratio, 3)
    np.testing.assert_allclose(result.validation_rms, NOISE, rtol=0.15)


def test_offsets_without_the_option_shift_the_friction(offset_fit, truth):
    # the defect the option fixes: the offsets go into the Coulomb friction (> 4 sigma off)
    _, _, shifted = offset_fit
    plain = identify(shifted, tj.paper_robot())
    z = (plain.estimate.theta - np.asarray(parameter_vector(truth))) / plain.estimate.std
    assert np.max(np.abs(z)) > 4.0


def _one_way(t):
    """Horizontal translation both ways, the platform rising all the time: the vertical
    actuators move up only."""
    pose = exciting_trajectory(t, 1.3, 0.3)
    return pose.at[2].set(0.38 + 0.05 * t)


@pytest.mark.slow
def test_one_way_motion_names_offsets_and_coulomb_unidentifiable(truth):
    times = np.arange(int(SECONDS * RATE)) / RATE
    log, exact = simulate_log(truth, times, trajectory=_one_way, force_noise=NOISE, seed=8,
                              return_truth=True)
    qd = exact["qd"]
    assert np.all(qd[:, 3:] > 0) and np.all(qd[:, :3].min(axis=0) < 0)  # as the test intends
    shifted = MotionLog(log.times, log.joints, log.forces + OFFSETS, None, "one-way")
    result = identify(shifted, tj.paper_robot(), offsets=True)
    off = result.offsets
    assert off.unidentifiable == ("offset[Q4]", "offset[Q5]", "offset[Q6]")
    assert {"coulomb[4]", "coulomb[5]", "coulomb[6]"} <= set(result.estimate.unidentifiable)
    sums = {c.names: c for c in result.estimate.combinations if c.names[0].startswith("coulomb")}
    for j in (3, 4, 5):
        c = sums[(f"coulomb[{j + 1}]", f"offset[Q{j + 1}]")]
        true_sum = float(truth.coulomb_friction[j]) + OFFSETS[j]  # tanh = +1: moving up
        assert abs(c.value - true_sum) < 4 * c.std + 1e-3
    z = (off.values[:3] - OFFSETS[:3]) / off.std[:3]
    assert np.all(np.abs(z) < 4.0)
    np.testing.assert_allclose(result.validation_rms, NOISE, rtol=0.15)


@pytest.fixture(scope="module")
def all_defects(truth):
    """Jitter (20 %), three gaps and offsets in one log."""
    rng = np.random.default_rng(9)
    steps = (1.0 + 0.2 * rng.uniform(-1.0, 1.0, int((SECONDS + 0.37) * RATE) - 1)) / RATE
    times = np.r_[0.0, np.cumsum(steps)]
    for start, length in GAPS:
        times = times[~((times > start) & (times < start + length))]
    log = simulate_log(truth, times, force_noise=NOISE, seed=10)
    return MotionLog(log.times, log.joints, log.forces + OFFSETS, None, "all")


def test_all_defects_together(all_defects, offset_fit, truth):
    result = identify(all_defects, tj.paper_robot(), offsets=True)
    assert len(result.segments) == 4 and all(s.jittered for s in result.segments)
    assert result.estimate.unidentifiable == () and result.offsets.unidentifiable == ()
    _within(result, truth)
    z = (result.offsets.values - OFFSETS) / result.offsets.std
    assert np.all(np.abs(z) < 4.0), z
    _std_bound(result, offset_fit[1])  # the clean log fitted with offsets: the same model
    np.testing.assert_allclose(result.validation_rms, NOISE, rtol=0.15)


@pytest.mark.slow
def test_cli_lists_segments_and_offsets(all_defects, tmp_path, capsys):
    import argparse

    from identification.cli import register
    from ttrs_jax.io import write_csv

    log = all_defects
    cols = {"t": log.times}
    cols.update({f"q{j + 1}": log.joints[:, j] for j in range(6)})
    cols.update({f"Q{j + 1}": log.forces[:, j] for j in range(6)})
    write_csv(tmp_path / "log.csv", cols, fmt="%.10g")
    tj.save_robot(tj.paper_robot(), tmp_path / "robot.toml")

    def run(*extra):
        parser = argparse.ArgumentParser(prog="ttrs")
        register(parser.add_subparsers(dest="command", required=True))
        args = parser.parse_args(["identify", str(tmp_path / "log.csv"), "--robot",
                                  str(tmp_path / "robot.toml"), "--out", str(tmp_path / "id.toml"),
                                  "--no-progress", *extra])
        return args.func(args)

    assert run("--offsets") == 0
    out = capsys.readouterr().out
    assert "4 segment(s) between gaps" in out and out.count("resampled (jittered timestamps)") == 4
    line = next(s for s in out.splitlines() if s.startswith("force offsets:"))
    values = [float(v.split("=")[1].split("+-")[0]) for v in line.split(":", 1)[1].split(";")]
    np.testing.assert_allclose(values, OFFSETS, atol=0.3)
    with pytest.raises(InputError, match="--max-jitter must be finite and in"):
        run("--max-jitter", "1.5")
    with pytest.raises(InputError, match="gap threshold 0.0001 s must be above the median"):
        run("--max-gap", "1e-4")


@pytest.fixture(scope="module")
def spiked(clean):
    """The clean log with 0.2 % of its samples carrying a 20 N spike on one channel."""
    log = clean[0]
    rng = np.random.default_rng(11)
    samples = np.sort(rng.choice(len(log), size=int(0.002 * len(log)) + 1, replace=False))
    channels = rng.integers(0, 6, samples.size)
    forces = log.forces.copy()
    forces[samples, channels] += 20.0 * rng.choice([-1.0, 1.0], samples.size)
    spikes = {(int(s) + 2, f"Q{int(c) + 1}") for s, c in zip(samples, channels, strict=True)}
    return MotionLog(log.times, log.joints, forces, None, "spikes"), spikes


@pytest.mark.slow
def test_huber_fit_lists_the_spikes_and_keeps_honest_std(clean, spiked, truth):
    log, spikes = spiked
    plain = identify(log, tj.paper_robot())
    result = identify(log, tj.paper_robot(), robust="auto")  # detects the spikes
    assert result.robust is not None and result.robust.method == "huber"
    trim = trim_samples(RATE, result.cutoff)
    inside = {(line, c) for line, c in spikes if trim + 2 <= line < len(log) - trim + 2}
    assert inside and {(o.line, o.channel) for o in result.robust.outliers} == inside
    _within(result, truth)
    # honest: the sandwich std are those of the clean least squares (the Cramer-Rao bound) within
    # Huber's efficiency, not the understated weighted-LS ones, nor the inflated plain ones
    ratio = result.estimate.std / clean[2].estimate.std
    assert np.all((ratio > 0.97) & (ratio < 1.15)), np.round(ratio, 3)
    assert np.median(plain.estimate.std / clean[2].estimate.std) > 1.5  # spikes inflate plain LS
    np.testing.assert_allclose(result.robust.scale, NOISE, rtol=0.1)
    np.testing.assert_allclose(result.validation_rms, NOISE, rtol=0.15)
    assert np.any(plain.validation_rms > 1.5 * NOISE)  # a held-out spike counts in plain RMS


def test_auto_robust_leaves_a_clean_log_unchanged(clean):
    log, _, result = clean
    again = identify(log, tj.paper_robot(), robust="auto")
    assert again.robust is None
    np.testing.assert_array_equal(again.estimate.theta, result.estimate.theta)
    with pytest.raises(InputError, match="robust method 'tukey' must be one of"):
        identify(log, tj.paper_robot(), robust="tukey")


def test_robust_fit_of_a_poorly_exciting_log_uses_the_fitted_combinations():
    """A vertical sine on an asymmetric robot: most parameters only in combinations (kept at the
    file values). The robust passes take the residuals of the fitted combinations, so huber and
    auto find no outlier in a clean log and agree with least squares (their residuals at the file
    values made every sample an outlier and the sandwich singular)."""
    truth = tj.make_robot(base_radius=0.18, rod_length=0.34, platform_radius=0.08,
                          base_angles_deg=(10, 125, 250), platform_angles_deg=(5, 120, 245),
                          horizontal_slider_masses=(0.8, 0.6, 0.7), vertical_slider_masses=(0.9, 1.1, 0.75),
                          rod_mass=0.15, platform_mass=1.4, payload_mass=0.6,
                          coulomb_friction=(1.0, 3.0, 0.5, 2.0, 4.0, 1.5),
                          viscous_friction=(2.0, 7.0, 1.0, 3.0, 8.0, 2.5))
    nominal = tj.make_robot(base_radius=0.18, rod_length=0.34, platform_radius=0.08,
                            base_angles_deg=(10, 125, 250), platform_angles_deg=(5, 120, 245))
    centre = jax.numpy.array([0.0, 0.0, 0.45, 0.0, 0.0, 0.0])
    rise = jax.numpy.array([0.0, 0.0, 0.03, 0.0, 0.0, 0.0])
    log = simulate_log(truth, np.arange(3000) / 1000.0, force_noise=0.2, seed=1,
                       trajectory=lambda t: centre + rise * jax.numpy.sin(3 * jax.numpy.pi * t))
    plain = identify(log, nominal, robust="none")
    assert 0 < plain.estimate.identifiable.sum() < 21
    for method in ("auto", "huber"):
        result = identify(log, nominal, robust=method)
        assert result.robust is None or not result.robust.outliers, method
        np.testing.assert_array_equal(result.estimate.identifiable, plain.estimate.identifiable)
        ident = plain.estimate.identifiable
        np.testing.assert_allclose(result.estimate.theta[ident], plain.estimate.theta[ident],
                                   atol=0, rtol=0.05)
        np.testing.assert_allclose(result.validation_rms, 0.2, rtol=0.15)


def test_robust_fit_of_a_noise_free_log(tmp_path, capsys):
    """``ttrs simulate``'s output identified with --robust auto (the default) and huber: no noise,
    so the residuals are round-off and spline error. The robust scale is floored (SCALE_FLOOR of
    the RMS force) instead of giving Huber weights over many decades and singular normal
    equations, and the passes take the fitted combinations' residuals (the helix excites few
    parameters)."""
    from pathlib import Path

    from ttrs_jax.cli import main

    log, out = tmp_path / "log.csv", tmp_path / "identified.toml"
    robot_file = Path(tj.__file__).parent / "data" / "paper_robot.toml"
    assert main(["simulate", "--trajectory", "helix", "--rate", "500", "--out", str(log)]) == 0
    capsys.readouterr()
    for method in ("auto", "huber"):
        assert main(["identify", str(log), "--robot", str(robot_file), "--out", str(out),
                     "--robust", method, "--no-progress"]) == 0
        printed = capsys.readouterr().out
        rms = printed.split("held-out force RMS per actuator [N]:")[1].splitlines()[0].split()
        assert max(map(float, rms)) < 1e-3, printed


def test_outlier_threshold_keeps_the_false_alarm_rate_of_a_whole_log():
    from scipy.stats import norm

    from identification.robust import OUTLIER_THRESHOLD, outlier_threshold

    assert outlier_threshold(6 * 100) == OUTLIER_THRESHOLD  # short logs: the 5-scale floor
    for count in (6 * 48_000, 6 * 480_000, 6 * 2_880_000, 10**12):
        t = outlier_threshold(count)
        np.testing.assert_allclose(t, norm.isf(0.01 / (2 * count)), rtol=1e-9)
        # chance that some of count clean Gaussian residuals exceeds t: 1 % (Bonferroni, tight)
        np.testing.assert_allclose(-np.expm1(count * np.log1p(-2 * norm.sf(t))), 0.01, rtol=0.01)
    np.testing.assert_allclose([outlier_threshold(6 * n) for n in (48_000, 480_000, 2_880_000)],
                               [5.52, 5.91, 6.20], atol=0.01)  # 1 min, 10 min, 1 h fitted at 1 kHz
    assert outlier_threshold(6 * 2_880_000) < 20.0 / NOISE  # a 20 N spike on 0.2 N noise is caught


@pytest.mark.slow
def test_auto_detects_from_the_pilot_residuals_of_the_least_squares_pass(clean, spiked,
                                                                         monkeypatch):
    """A long log's auto detection tests the residuals at a pilot fit, returned by the least-squares
    pass (here the pilot is scaled down to the 3 s log: 2 chunks of 512 samples)."""
    import identification.robust as robust

    monkeypatch.setattr(robust, "PILOT_CHUNKS", 2)
    monkeypatch.setattr(robust, "PILOT_MIN_CHUNKS", 4)
    monkeypatch.setattr(robust, "PILOT_EXCESS", 1.0)

    def no_pass(*args, **kwargs):
        raise AssertionError("auto detection made a pass of its own")

    monkeypatch.setattr(robust, "detect", no_pass)
    log, _, plain = clean
    again = identify(log, tj.paper_robot(), robust="auto", chunk_size=512)
    assert again.robust is None
    np.testing.assert_allclose(again.estimate.theta, plain.estimate.theta, rtol=1e-9, atol=1e-12)
    bad, spikes = spiked
    result = identify(bad, tj.paper_robot(), robust="auto", chunk_size=512)
    trim = trim_samples(RATE, result.cutoff)
    inside = {(line, c) for line, c in spikes if trim + 2 <= line < len(bad) - trim + 2}
    assert result.robust is not None and {(o.line, o.channel) for o in result.robust.outliers} == inside


@pytest.mark.slow
def test_auto_robust_leaves_a_clean_ten_minute_log_least_squares(truth):
    """In a long clean log some residuals pass 5 scales by chance; auto must not call that an
    outlier (the threshold grows with the number of residuals)."""
    times = np.arange(int(600 * RATE)) / RATE
    log = simulate_log(truth, times, force_noise=NOISE, seed=1)  # a 5-scale residual or more
    result = identify(log, tj.paper_robot(), robust="auto")
    assert result.robust is None
    assert result.samples_fit > 450_000


@pytest.fixture(scope="module")
def two_payloads(truth, clean):
    """The clean log, and the same motion with 0.5 kg more payload (another noise draw)."""
    heavier = truth.replace(payload_mass=float(truth.payload_mass) + 0.5)
    log = simulate_log(heavier, clean[0].times, force_noise=NOISE, seed=12)
    return clean[0], MotionLog(log.times, log.joints, log.forces, None, "heavier")


def test_two_logs_with_known_added_payload(two_payloads, clean, truth):
    from identification.multilog import identify_logs

    light, heavy = two_payloads
    result = identify_logs([light, heavy], tj.paper_robot(), payload_added=[0.0, 0.5])
    assert result.estimate.unidentifiable == ()
    _within(result, truth)
    # twice the samples: std about 1/sqrt(2) of the single clean log's
    assert result.samples_fit == 2 * clean[2].samples_fit
    _std_bound(result, clean[2], factor=1.15)
    np.testing.assert_allclose(result.validation_rms, NOISE, rtol=0.15)
    # the known term matters: without it one payload cannot fit both logs (and is off by ~0.25 kg)
    blind = identify_logs([light, heavy], tj.paper_robot())
    k = PARAMETER_NAMES.index("payload")
    assert abs(blind.estimate.theta[k] - float(truth.payload_mass)) > 0.15
    assert np.max(blind.validation_rms) > 2 * NOISE
    # a whole log held out: the light log predicts the heavy one once told of its payload
    held = identify_logs([light, heavy], tj.paper_robot(), payload_added=[0.0, 0.5], validate=1)
    assert held.samples_validation == len(heavy) - 2 * trim_samples(RATE, held.cutoff)
    np.testing.assert_allclose(held.validation_rms, NOISE, rtol=0.15)
    with pytest.raises(InputError, match=r"--payload-added has 1 value\(s\) for 2 log\(s\)"):
        identify_logs([light, heavy], tj.paper_robot(), payload_added=[0.5])


def test_cli_two_payload_experiment(two_payloads, truth, tmp_path, capsys):
    import argparse

    from identification.cli import register
    from ttrs_jax.io import write_csv

    paths = []
    for name, log in zip(("light", "heavy"), two_payloads, strict=True):
        cols = {"t": log.times}
        cols.update({f"q{j + 1}": log.joints[:, j] for j in range(6)})
        cols.update({f"Q{j + 1}": log.forces[:, j] for j in range(6)})
        paths.append(str(tmp_path / f"{name}.csv"))
        write_csv(paths[-1], cols, fmt="%.10g")
    tj.save_robot(tj.paper_robot(), tmp_path / "robot.toml")

    def run(*extra):
        parser = argparse.ArgumentParser(prog="ttrs")
        register(parser.add_subparsers(dest="command", required=True))
        args = parser.parse_args(["identify", *paths, "--robot", str(tmp_path / "robot.toml"),
                                  "--out", str(tmp_path / "id.toml"), "--no-progress", *extra])
        return args.func(args)

    assert run("--payload-added", "0", "0.5", "--validate", paths[1]) == 0
    assert "held out" in capsys.readouterr().out
    robot = tj.load_robot(tmp_path / "id.toml")
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    std = tomllib.loads((tmp_path / "id.toml").read_text())["identification"]["std"]["masses"]
    assert abs(float(robot.payload_mass) - float(truth.payload_mass)) < 4 * std["payload"]
    with pytest.raises(InputError, match=r"--payload-added has 3 value\(s\) for 2 log\(s\)"):
        run("--payload-added", "0", "0.5", "1")
    with pytest.raises(InputError, match="--validate other.csv is not one of the logs"):
        run("--validate", "other.csv")
    # the same two logs as motor currents, force constants unknown: identified with the masses
    k_true = np.array([9.5, 10.4, 10.0, 9.2, 10.8, 9.9])
    for path, log in zip(paths, two_payloads, strict=True):
        np.savez(path.replace(".csv", ".npz"), **_current_columns(log, k_true))
    paths[:] = [path.replace(".csv", ".npz") for path in paths]
    assert run("--currents", "--payload-added", "0", "0.5") == 0
    line = next(s for s in capsys.readouterr().out.splitlines() if s.startswith("force constants"))
    pairs = [v.split("=")[1].split("+-") for v in line.split(":", 1)[1].split(";")]
    values, std = np.array(pairs, dtype=float).T
    assert np.all(np.abs(values - k_true) < 4 * std), (values, std)
    with pytest.raises(InputError, match="without torque constants and no known payload"):
        run("--currents", "--payload-added", "0", "0")


def _current_columns(log, k):
    cols = {"t": log.times}
    cols.update({f"q{j + 1}": log.joints[:, j] for j in range(6)})
    cols.update({f"i{j + 1}": log.forces[:, j] / k[j] for j in range(6)})
    return cols


def test_current_log_gives_the_forces(clean, tmp_path):
    from identification.currents import read_current_log
    from ttrs_jax.io import write_csv

    log = clean[0]
    k = 10.0 * (1.0 + 0.1 * np.random.default_rng(13).uniform(-1.0, 1.0, 6))  # 10 % off nominal
    cols = _current_columns(log, k)
    np.savez(tmp_path / "currents.npz", **cols)
    write_csv(tmp_path / "currents.csv", cols, fmt="%.12g")
    exact = read_current_log(tmp_path / "currents.npz", k)
    np.testing.assert_allclose(exact.forces, log.forces, rtol=1e-13, atol=1e-12)
    text = read_current_log(tmp_path / "currents.csv", k)
    np.testing.assert_allclose(text.forces, log.forces, rtol=1e-10, atol=1e-9)
    nominal = read_current_log(tmp_path / "currents.npz", np.full(6, 10.0))
    assert not np.allclose(nominal.forces, log.forces, rtol=1e-3)  # the constants matter
    with pytest.raises(InputError, match="current columns i1..i6 without torque constants and no known payload"):
        read_current_log(tmp_path / "currents.npz", None)
    with pytest.raises(InputError, match="torque constants must be six finite values > 0"):
        read_current_log(tmp_path / "currents.npz", [10.0] * 5)
    with pytest.raises(InputError, match="torque constants must be six finite values > 0"):
        read_current_log(tmp_path / "currents.npz", [10.0] * 5 + [-1.0])
    del cols["i4"]
    np.savez(tmp_path / "partial.npz", **cols)
    with pytest.raises(InputError, match="missing current column"):
        read_current_log(tmp_path / "partial.npz", k)


def test_cli_currents_need_torque_constants(clean, tmp_path):
    import argparse

    from identification.cli import register

    np.savez(tmp_path / "c.npz", **_current_columns(clean[0], np.full(6, 10.0)))
    tj.save_robot(tj.paper_robot(), tmp_path / "robot.toml")

    def run(*extra):
        parser = argparse.ArgumentParser(prog="ttrs")
        register(parser.add_subparsers(dest="command", required=True))
        args = parser.parse_args(["identify", str(tmp_path / "c.npz"), "--robot",
                                  str(tmp_path / "robot.toml"), "--out", str(tmp_path / "o.toml"),
                                  "--no-progress", *extra])
        return args.func(args)

    with pytest.raises(InputError, match="without torque constants and no known payload") as e:
        run("--currents")
    assert "\n" not in str(e.value)
    with pytest.raises(InputError, match="--torque-constants needs --currents"):
        run("--torque-constants", *["10"] * 6)
    with pytest.raises(InputError, match="missing column.*Q1"):  # currents read as forces
        run()


def test_force_constants_identified_with_a_known_added_payload(two_payloads, truth):
    from identification.multilog import identify_logs

    k_true = 10.0 * (1.0 + 0.1 * np.random.default_rng(14).uniform(-1.0, 1.0, 6))
    logs = [MotionLog(log.times, log.joints, log.forces / k_true, None, log.source)
            for log in two_payloads]  # currents [A]; the force noise 0.2 N is 0.02 A
    result = identify_logs(logs, tj.paper_robot(), payload_added=[0.0, 0.5], currents=True,
                           nominal_constants=np.full(6, 10.0))
    k = result.torque_constants
    z = (k.values - k_true) / k.std
    assert np.all(np.abs(z) < 4.0), z
    np.testing.assert_allclose(k.ratio, k.values / 10.0, rtol=1e-15)  # against the nominal ones
    assert abs(k.scale - np.prod(k_true / 10.0) ** (1 / 6)) < 4 * np.max(k.std) / 10.0
    from identification.report import identification_table

    record = _toml_text(identification_table(result))["identification"]["torque_constants"]
    np.testing.assert_allclose(record["std"], k.std, rtol=1e-15)
    assert record["nominal"] == [10.0] * 6 and "identified" in record["origin"]
    assert np.all(k.std / k_true < 0.01)  # the 0.5 kg fixes the scale to better than 1 %
    assert result.estimate.unidentifiable == ()
    _within(result, truth)
    np.testing.assert_allclose(result.validation_rms, NOISE, rtol=0.15)  # in N
    with pytest.raises(InputError, match="without torque constants and no known payload"):
        identify_logs(logs, tj.paper_robot(), payload_added=[0.0, 0.0], currents=True)


def _toml(path):
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    return tomllib.loads(path.read_text())


def _cli(tmp_path, paths, *extra, robot="robot.toml", out="id.toml"):
    import argparse

    from identification.cli import register

    parser = argparse.ArgumentParser(prog="ttrs")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["identify", *map(str, paths), "--robot", str(tmp_path / robot),
                              "--out", str(tmp_path / out), "--no-progress", *extra])
    return args.func(args)


def test_cli_currents_use_the_robot_files_actuators_table(clean, tmp_path, capsys):
    from ttrs_jax.robot import load_torque_constants, torque_constants_table

    log = clean[0]
    k = 10.0 * (1.0 + 0.1 * np.random.default_rng(15).uniform(-1.0, 1.0, 6))  # 10 % off nominal
    np.savez(tmp_path / "c.npz", **_current_columns(log, k))
    tj.save_robot(tj.paper_robot(), tmp_path / "robot.toml", extra_tables=torque_constants_table(k))
    tj.save_robot(tj.paper_robot(), tmp_path / "plain.toml")
    assert _cli(tmp_path, [tmp_path / "c.npz"], "--currents") == 0
    assert f"force constants [N/A] ([actuators] of {tmp_path / 'robot.toml'})" in capsys.readouterr().out
    # the same numbers as the force log itself (the currents times the file's constants)
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(tj.load_robot(tmp_path / "id.toml")), leaves(clean[2].robot), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(load_torque_constants(tmp_path / "id.toml"), k, rtol=1e-15)
    full = _toml(tmp_path / "id.toml")["identification"]
    record = full["torque_constants"]
    np.testing.assert_allclose(record["values"], k, rtol=1e-15)
    assert record["std"] == [0.0] * 6 and "[actuators]" in record["origin"]
    assert full["robust"]["method"] == "none" and full["robust"]["outliers"] == 0  # auto: clean
    assert full["segments"]["count"] == 1 and full["segments"]["resampled"] == [False]
    # --torque-constants wins over the file's table; no constants anywhere is one line
    assert _cli(tmp_path, [tmp_path / "c.npz"], "--currents", "--torque-constants",
                *map(str, 1.1 * k)) == 0
    np.testing.assert_allclose(load_torque_constants(tmp_path / "id.toml"), 1.1 * k)
    with pytest.raises(InputError, match="without torque constants and no known payload") as e:
        _cli(tmp_path, [tmp_path / "c.npz"], "--currents", robot="plain.toml")
    assert "\n" not in str(e.value) and "[actuators]" in str(e.value)
    # a robot file with a bad [actuators] table: one line naming the key, before any fit
    (tmp_path / "bad.toml").write_text((tmp_path / "robot.toml").read_text().replace(
        "torque_constants = [", "torque_constants = [-1.0, "))
    with pytest.raises(tj.RobotFileError, match="actuators.torque_constants must be a list of 6"):
        _cli(tmp_path, [tmp_path / "c.npz"], "--currents", robot="bad.toml")


def test_robot_file_and_summary_record_segments_and_offsets(all_defects):
    from identification.report import identification_table, summary_markdown

    log = all_defects
    result = identify(log, tj.paper_robot(), offsets=True)
    record = _toml_text(identification_table(result))["identification"]
    seg = record["segments"]
    assert seg["count"] == 4 == len(result.segments) and seg["dropped"] == 0
    assert seg["kept"] == [s.kept for s in result.segments]
    assert sum(seg["kept"]) == result.samples_fit + result.samples_validation
    assert seg["first_line"][0] == 2 and seg["last_line"][-1] == len(log) + 1
    assert seg["resampled"] == [True] * 4 and seg["log"] == ["all"] * 4
    steps = np.diff(log.times)
    for first in seg["first_line"][1:]:  # each segment after the first starts after a gap
        assert steps[first - 3] > 0.04
    off = record["offsets"]
    np.testing.assert_allclose(off["values"], result.offsets.values, rtol=1e-15)
    np.testing.assert_allclose(off["std"], result.offsets.std, rtol=1e-15)
    assert off["identifiable"] == [True] * 6 and off["unidentifiable"] == []
    assert np.all(np.abs((np.array(off["values"]) - OFFSETS) / np.array(off["std"])) < 4.0)
    assert "robust" not in record and "torque_constants" not in record
    text = summary_markdown(result)
    assert text.count("| yes |") == 4 and "Force offsets: offset[Q1] =" in text


@pytest.mark.slow
def test_robot_file_and_summary_record_the_outliers(all_defects, truth):
    from identification.report import identification_table, summary_markdown

    log = all_defects
    rng = np.random.default_rng(16)  # 0.2 % of the samples with a 20 N spike on one channel
    samples = np.sort(rng.choice(len(log), size=int(0.002 * len(log)) + 1, replace=False))
    channels = rng.integers(0, 6, samples.size)
    forces = log.forces.copy()
    forces[samples, channels] += 20.0 * rng.choice([-1.0, 1.0], samples.size)
    bad = MotionLog(log.times, log.joints, forces, None, "all.csv")
    result = identify(bad, tj.paper_robot(), offsets=True, robust="huber")
    rob = _toml_text(identification_table(result))["identification"]["robust"]
    kept = set(segment_states(log.times, log.joints, result.cutoff).index.tolist())
    inside = {(int(k) + 2, f"Q{int(c) + 1}") for k, c in zip(samples, channels, strict=True)
              if k in kept}
    listed = set(zip(rob["outlier_lines"], rob["outlier_channels"], strict=True))
    assert inside and listed == inside and rob["outliers"] == len(inside)
    assert rob["outlier_log"] == ["all.csv"] * len(inside) and rob["method"] == "huber"
    _within(result, truth)
    np.testing.assert_allclose(result.validation_rms, NOISE, rtol=0.15)
    text = summary_markdown(result)
    assert f"{rob['outliers']} outlier(s): line {rob['outlier_lines'][0]}" in text


def _toml_text(text):
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    return tomllib.loads(text)


def _joined(a, b, pause=10.0):
    """One log of a, then b after a pause of ``pause`` s (a gap)."""
    return MotionLog(np.r_[a.times, a.times[-1] + pause + b.times - b.times[0]],
                     np.r_[a.joints, b.joints], np.r_[a.forces, b.forces], None, "joined")


def test_several_logs_sum_the_normal_equations_also_with_a_mass_prior(two_payloads):
    from identification.multilog import identify_logs

    light, heavy = two_payloads
    # two logs are one log with a gap between them: the same segments, the same sums
    one = identify(_joined(light, heavy), tj.paper_robot(), holdout=0.0, mass_prior=0.2)
    two = identify_logs([light, heavy], tj.paper_robot(), holdout=0.0, mass_prior=0.2)
    assert [s.kept for s in one.segments] == [s.kept for s in two.segments]
    assert [s.source for s in two.segments] == [light.source, heavy.source]
    assert two.mass_prior == 0.2 and two.estimate.prior_std is not None
    np.testing.assert_allclose(two.estimate.theta, one.estimate.theta, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(two.estimate.std, one.estimate.std, rtol=1e-8)
    assert two.estimate.prior_dominated == one.estimate.prior_dominated
    # decimation: every other kept sample of each log (2880 kept: the same samples as one log's)
    one = identify(_joined(light, heavy), tj.paper_robot(), holdout=0.0, decimate=2)
    two = identify_logs([light, heavy], tj.paper_robot(), holdout=0.0, decimate=2)
    assert two.samples_fit == one.samples_fit == 2880 and two.decimate == 2
    np.testing.assert_allclose(two.estimate.theta, one.estimate.theta, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(two.estimate.std, one.estimate.std, rtol=1e-8)


@pytest.mark.slow
def test_several_logs_robust_fit_lists_spikes_by_log(two_payloads, truth):
    from identification.multilog import identify_logs

    light, heavy = two_payloads
    rng = np.random.default_rng(17)  # 0.2 % of the heavy log's samples with a 20 N spike
    samples = np.sort(rng.choice(len(heavy), size=int(0.002 * len(heavy)) + 1, replace=False))
    channels = rng.integers(0, 6, samples.size)
    forces = heavy.forces.copy()
    forces[samples, channels] += 20.0 * rng.choice([-1.0, 1.0], samples.size)
    spiked = MotionLog(heavy.times, heavy.joints, forces, None, "spiked")
    clean2 = identify_logs([light, heavy], tj.paper_robot(), payload_added=[0.0, 0.5])
    result = identify_logs([light, spiked], tj.paper_robot(), payload_added=[0.0, 0.5],
                           robust="auto")  # detects the spikes
    rob = result.robust
    assert rob is not None and {o.source for o in rob.outliers} == {"spiked"}
    trim = trim_samples(RATE, result.cutoff)
    inside = {(int(k) + 2, f"Q{int(c) + 1}") for k, c in zip(samples, channels, strict=True)
              if trim <= k < len(heavy) - trim}
    assert inside and {(o.line, o.channel) for o in rob.outliers} == inside
    _within(result, truth)
    ratio = result.estimate.std / clean2.estimate.std  # honest: the clean fit's, within Huber's
    assert np.all((ratio > 0.97) & (ratio < 1.15)), np.round(ratio, 3)  # efficiency
    np.testing.assert_allclose(result.validation_rms, NOISE, rtol=0.15)
    # the same as one log with a gap (the known payload aside): the IRLS sums over the logs
    one = identify(_joined(light, spiked), tj.paper_robot(), holdout=0.0, robust="huber")
    two = identify_logs([light, spiked], tj.paper_robot(), holdout=0.0, robust="huber")
    np.testing.assert_allclose(two.estimate.theta, one.estimate.theta, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(two.estimate.std, one.estimate.std, rtol=1e-7)
    assert [o.sample - len(light) for o in one.robust.outliers] == [
        o.sample for o in two.robust.outliers]


def test_force_constants_std_at_the_cramer_rao_bound(two_payloads, clean, truth):
    """The jointly identified force constants and masses: std against the Cramer-Rao bound of
    the current-space model i_j = Y_j (theta + dm e_payload) / k_j + noise (exact regressor)."""
    from identification.multilog import identify_logs

    k_true = 10.0 * (1.0 + 0.1 * np.random.default_rng(14).uniform(-1.0, 1.0, 6))
    logs = [MotionLog(log.times, log.joints, log.forces / k_true, None, log.source)
            for log in two_payloads]
    result = identify_logs(logs, tj.paper_robot(), payload_added=[0.0, 0.5], currents=True)
    exact = clean[1]
    trim = trim_samples(RATE, result.cutoff)
    n_fit = result.samples_fit // 2
    s = slice(trim, trim + n_fit)
    y, valid = jax.jit(jax.vmap(regressor, (None, 0, 0, 0)))(
        truth, exact["joints"][s], exact["qd"][s], exact["qdd"][s])
    assert np.all(np.asarray(valid)) and 2 * n_fit == result.samples_fit
    y = np.asarray(y)
    theta = np.asarray(parameter_vector(truth), dtype=float)
    k_p = PARAMETER_NAMES.index("payload")
    info = np.zeros((27, 27))
    for dm in (0.0, 0.5):
        t = theta.copy()
        t[k_p] += dm
        jac = np.zeros((y.shape[0], 6, 27))
        jac[:, :, :21] = y / k_true[None, :, None]  # d i / d theta
        for j in range(6):  # d i_j / d (1 / k_j)
            jac[:, j, 21 + j] = y[:, j] @ t
        info += np.einsum("j,njp,njq->pq", (k_true / NOISE) ** 2, jac, jac)
    bound = np.sqrt(np.diag(np.linalg.inv(info)))
    ratio = np.r_[result.estimate.std, result.torque_constants.std / k_true**2] / bound
    assert np.all((ratio > 0.9) & (ratio < 1.1)), np.round(ratio, 3)  # 0.99-1.01 measured


@pytest.mark.slow
def test_cli_several_logs_with_report_mass_prior_and_payload_com(two_payloads, tmp_path):
    from ttrs_jax.io import write_csv

    paths = []
    for name, log in zip(("light", "heavy"), two_payloads, strict=True):
        cols = {"t": log.times}
        cols.update({f"q{j + 1}": log.joints[:, j] for j in range(6)})
        cols.update({f"Q{j + 1}": log.forces[:, j] for j in range(6)})
        paths.append(tmp_path / f"{name}.csv")
        write_csv(paths[-1], cols, fmt="%.10g")
    tj.save_robot(tj.paper_robot(), tmp_path / "robot.toml")
    assert _cli(tmp_path, paths, "--payload-added", "0", "0.5", "--payload-com", *["0"] * 6,
                "--mass-prior", "0.2", "--report", str(tmp_path / "report")) == 0
    summary = (tmp_path / "report" / "summary.md").read_text()
    assert "Mass prior: Gaussian" in summary and (tmp_path / "report" / "parameters.png").exists()
    assert summary.count(str(paths[0])) >= 3 and summary.count(str(paths[1])) >= 3  # title, logs, segments
    record = _toml(tmp_path / "id.toml")["identification"]
    assert "prior_std" in record and record["logs"]["payload_added_kg"] == [0.0, 0.5]
    assert record["logs"]["names"] == [str(p) for p in paths]
    with pytest.raises(InputError, match="--payload-com needs --payload-added"):
        _cli(tmp_path, paths, "--payload-com", *["0"] * 6)
    with pytest.raises(InputError, match=r"--payload-com has 3 value\(s\) for 2 log\(s\)"):
        _cli(tmp_path, paths, "--payload-added", "0", "0.5", "--payload-com", "0", "0", "0")


@pytest.mark.slow
def test_known_added_payload_off_the_platform_centre(two_payloads, clean, truth):
    from identification.known_payload import point_mass_pi
    from identification.multilog import identify_logs
    from identification.payload_inertia import payload_regressor_from_joints

    light, heavy = two_payloads
    # c = 0 through the continuous-mass model is the lumped point mass at o (the known term)
    at_o = identify_logs([light, heavy], tj.paper_robot(), payload_added=[0.0, 0.5],
                         payload_com=[0.0] * 6)
    plain = identify_logs([light, heavy], tj.paper_robot(), payload_added=[0.0, 0.5])
    np.testing.assert_allclose(at_o.estimate.theta, plain.estimate.theta, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(at_o.estimate.std, plain.estimate.std, rtol=1e-7)
    # 0.5 kg added 6 cm off the centre: the exact forces of that body (the light log's truth
    # plus the body's, exact joint states), fresh noise
    com = np.array([0.06, -0.04, 0.03])
    exact = clean[1]
    yp = jax.jit(jax.vmap(payload_regressor_from_joints, (None, 0, 0, 0)))(
        truth, exact["joints"], exact["qd"], exact["qdd"])
    forces = (exact["forces"] + np.asarray(yp) @ point_mass_pi(0.5, com)
              + NOISE * np.random.default_rng(18).standard_normal(exact["forces"].shape))
    off = MotionLog(light.times, light.joints, forces, None, "off-centre")
    result = identify_logs([light, off], tj.paper_robot(), payload_added=[0.0, 0.5],
                           payload_com=[0, 0, 0, *com])
    assert result.estimate.unidentifiable == ()
    _within(result, truth)
    np.testing.assert_allclose(result.validation_rms, NOISE, rtol=0.15)
    assert result.payload_com == ((0.0, 0.0, 0.0), tuple(com))
    # the body taken at the centre: the moment of its weight is unexplained
    blind = identify_logs([light, off], tj.paper_robot(), payload_added=[0.0, 0.5])
    assert np.max(blind.validation_rms) > 1.5 * NOISE
    with pytest.raises(InputError, match=r"--payload-com has 3 value\(s\) for 2 log\(s\)"):
        identify_logs([light, off], tj.paper_robot(), payload_added=[0.0, 0.5], payload_com=com)
    # the same logs as motor currents, the force constants identified with the masses
    k_true = 10.0 * (1.0 + 0.1 * np.random.default_rng(19).uniform(-1.0, 1.0, 6))
    currents = [MotionLog(log.times, log.joints, log.forces / k_true, None, log.source)
                for log in (light, off)]
    result = identify_logs(currents, tj.paper_robot(), payload_added=[0.0, 0.5],
                           payload_com=[0, 0, 0, *com], currents=True)
    k = result.torque_constants
    assert np.all(np.abs((k.values - k_true) / k.std) < 4.0) and np.all(k.std / k_true < 0.01)
    assert result.estimate.unidentifiable == ()
    _within(result, truth)
    np.testing.assert_allclose(result.validation_rms, NOISE, rtol=0.15)
