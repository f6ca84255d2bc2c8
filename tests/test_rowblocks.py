"""The row-block checks and derivatives of long logs equal the whole-array ones (identification.rowblocks).

Blocks of 256 rows on four threads, so that a 3 s log spans a dozen blocks."""

import threading

import numpy as np
import pytest

import identification.rowblocks as rowblocks
import ttrs_jax as tj
from identification.filtering import central_derivatives
from identification.log import check_joint_jumps, validate_columns
from identification.pipeline import check_joint_geometry
from identification.robust import outliers_of, robust_scale
from identification.synthetic import simulate_log
from ttrs_jax.errors import InputError


@pytest.fixture(autouse=True)
def small_blocks(monkeypatch):
    monkeypatch.setattr(rowblocks, "BLOCK_ROWS", 256)
    monkeypatch.setattr(rowblocks, "usable_cores", lambda: 4)


@pytest.fixture(scope="module")
def columns():
    log = simulate_log(tj.paper_robot(), np.arange(3000) / 1000.0, force_noise=0.2, seed=3)
    cols = {"t": log.times}
    cols.update({f"q{j + 1}": log.joints[:, j].copy() for j in range(6)})
    cols.update({f"Q{j + 1}": log.forces[:, j].copy() for j in range(6)})
    return cols


def edited(columns, **changes):
    """A copy of the columns with {name: {row: value}} changes."""
    out = {k: v.copy() for k, v in columns.items()}
    for name, rows in changes.items():
        for row, value in rows.items():
            out[name][row] = value
    return out


def test_blocks_cover_every_row_once_in_order_on_several_threads():
    seen, threads = [], set()

    def fn(lo, hi):
        threads.add(threading.get_ident())
        return list(range(lo, hi))

    for start, stop in ((0, 3000), (2, 2998), (5, 5), (0, 255), (0, 1025)):
        seen = [i for block in rowblocks.map_row_blocks(fn, stop, start) for i in block]
        assert seen == list(range(start, stop))
    assert len(threads) > 1


def test_log_columns_stack_into_the_same_arrays(columns):
    log = validate_columns(columns, "x")
    np.testing.assert_array_equal(log.joints, np.column_stack([columns[f"q{j}"] for j in range(1, 7)]))
    np.testing.assert_array_equal(log.forces, np.column_stack([columns[f"Q{j}"] for j in range(1, 7)]))
    assert log.joints.flags.c_contiguous and log.forces.flags.c_contiguous


@pytest.mark.parametrize("changes, message", [
    # the first column with a NaN/inf wins over a later line or an earlier out-of-range value
    ({"q2": {600: 5e3}, "Q3": {2500: np.nan}, "Q5": {100: np.inf}}, "line 2502, column Q3: value is nan"),
    ({"t": {2900: np.inf}, "q1": {10: np.nan}}, "line 2902, column t: value is inf"),
    ({"Q6": {2000: 2e9}, "q2": {2600: 5e3}}, "line 2602, column q2: 5000 is beyond"),
    ({"Q6": {1800: -2e9}, "Q4": {2999: 2e9}}, "line 3001, column Q4: 2e\\+09 is beyond"),
])
def test_the_first_bad_value_is_named_as_by_the_column_loop(columns, changes, message):
    with pytest.raises(InputError, match=message):
        validate_columns(edited(columns, **changes), "x")


def test_the_first_joint_jump_and_geometry_break_are_named(columns):
    log = validate_columns(columns, "x")
    joints = log.joints.copy()
    joints[[1700, 2800], 1] += 0.5  # one-sample spikes in q2 (500 m/s) in two different blocks
    spiked = log.__class__(log.times, joints, log.forces, None, "x")
    with pytest.raises(InputError, match=r"line 1702, sample 1700 .* column q2: jumps"):
        check_joint_jumps(spiked)
    joints = log.joints.copy()
    joints[[900, 2100], 4] += 5.0  # q5 five metres up: out of reach of both other rods
    broken = log.__class__(log.times, joints, log.forces, None, "x")
    with pytest.raises(InputError, match=r"line 902, sample 900 .* column q5 .* 2 such line"):
        check_joint_geometry(broken, tj.paper_robot())
    check_joint_jumps(log)
    check_joint_geometry(log, tj.paper_robot())


def test_outliers_equal_the_whole_array_search():
    rng = np.random.default_rng(5)
    residuals = rng.normal(size=(3000, 6))
    residuals[[7, 255, 256, 1999, 2999], [0, 5, 5, 2, 3]] = [30.0, -40.0, 25.0, 50.0, -60.0]
    scale = robust_scale(residuals)
    found = outliers_of(residuals, scale, np.arange(3000) + 10, "x", threshold=5.0)
    rows, cols = np.nonzero(np.abs(residuals / scale) > 5.0)
    assert [(o.sample, o.channel) for o in found] == [(r + 10, f"Q{c + 1}") for r, c in zip(rows, cols, strict=True)]
    assert [o.scaled for o in found] == (residuals / scale)[rows, cols].tolist()
    assert len(found) == 5


def test_derivatives_equal_the_whole_array_stencils():
    x = np.random.default_rng(2).normal(size=(3000, 6))
    first, second = central_derivatives(x, 1e-3)
    m2, m1, c, p1, p2 = x[:-4], x[1:-3], x[2:-2], x[3:-1], x[4:]
    near = 8.0 * (p1 - m1)
    near -= p2 - m2
    far = 16.0 * (p1 + m1)
    far -= p2 + m2
    far -= 30.0 * c
    np.testing.assert_array_equal(first[2:-2], near * (1.0 / 12e-3))
    np.testing.assert_array_equal(second[2:-2], far * (1.0 / (12.0 * 1e-6)))
    np.testing.assert_array_equal(first[:2], np.gradient(x[:5], 1e-3, axis=0, edge_order=2)[:2])
