"""scripts/bench_qp.py's reduced-precision accuracy: the error of a float32 solve is split into
what the data's rounding costs (the exact solution of the float32-rounded problem against the
original's, ``_ceiling_err``) and what the solver adds (its answer against the rounded
problem's exact solution), each against daqp in float64.
"""

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts"))
import bench_qp  # noqa: E402

pytestmark = pytest.mark.timeout(60)


E, D = 3e-5, 1.7e-5


def _problem(e: float = E, d: float = D) -> dict:
    """min 1/2 |x|^2 s.t. x1 + x2 = 1, x1 + (1 + e) x2 = 1 + d: two nearly parallel rows, so
    x2 = d / e moves by ~1/e times any change of the data (float32 spacing near 1: 1.2e-7)."""
    return dict(P=np.eye(2), q=np.zeros(2), A=np.array([[1.0, 1.0], [1.0, 1.0 + e]]),
                l=np.array([1.0, 1.0 + d]), u=np.array([1.0, 1.0 + d]), kind="t")


def _closed_form(e, d):
    return np.array([1.0 - d / e, d / e])


def test_rounded_reference_separates_the_data_from_the_solver():
    ill = _problem()
    well = dict(_problem(), A=np.array([[1.0, 1.0], [1.0, -1.0]]))
    bench_qp.add_references([ill, well], np.float32)
    np.testing.assert_allclose(ill["_xref"], _closed_form(E, D), atol=1e-9)
    # the rows as float32 stores them: 1 + e_r and 1 + d_r
    e_r = float(np.float32(1.0 + E)) - 1.0
    d_r = float(np.float32(1.0 + D)) - 1.0
    np.testing.assert_allclose(ill["_xref_rounded"], _closed_form(e_r, d_r), atol=1e-9)
    ceiling = np.max(np.abs(_closed_form(e_r, d_r) - _closed_form(E, D)))
    assert ceiling > 5e-4  # ~1e4 x float32's eps: what rounding the data alone costs here
    np.testing.assert_allclose(ill["_ceiling_err"], ceiling, rtol=1e-6)
    assert well["_ceiling_err"] < 1e-6  # a well-conditioned problem loses ~eps only
    assert bench_qp.rounded_ok(ill) and bench_qp.rounded_ok(well)


def test_float64_adds_no_rounded_reference():
    p = _problem()
    bench_qp.add_references([p])
    assert "_rounded" not in p and "_ceiling_err" not in p


def test_a_failed_rounded_reference_is_not_scored():
    p = dict(_ref_rounded="proxsuite:primal infeasible", _xref_rounded=np.zeros(2))
    assert not bench_qp.rounded_ok(p)
    assert not bench_qp.rounded_ok(dict(_ref_rounded="daqp", _xref_rounded=np.array([np.nan])))


def test_latency_reports_the_split_at_float32():
    import jax

    from hqp_jax import ipm

    ill = _problem(1e-5, 5.5e-6)  # the rounding moves x by 2.4e-3
    well = dict(_problem(), A=np.array([[1.0, 1.0], [1.0, -1.0]]))
    bench_qp.add_references([ill, well], np.float32)
    assert ill["_ceiling_err"] > 2e-3
    row = bench_qp.latency({"t": [ill, well]}, ipm.IPMSettings(), np.float32,
                           jax.devices("cpu")[0], 2, ())["t"]
    assert row["rounded_refs_failed"] == 0
    assert row["rounded_ceiling_1e-3"] == 0.5  # the ill-conditioned one cannot be had
    # the well-conditioned one is solved; the ill one (condition ~1e5) is beyond float32
    # arithmetic even for the data it was given
    assert row["within_1e-3_of_rounded"] == 0.5
    assert row["within_1e-3"] == 0.5
    assert "realtime" not in row or row["realtime"] is None  # float64-only columns
