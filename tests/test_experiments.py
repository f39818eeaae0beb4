"""The paper's five experiments, shortened (half length), through scripts/paper_experiments.py.

Each figure is asserted against the property the paper claims (tolerances stated inline). The
script runs as a background job (tests/background.py) beside the in-process tests.
"""

import json
import sys

import background
import pytest

pytestmark = pytest.mark.background("paper_experiments")


@background.job("paper_experiments")
def _run_experiments(out):
    cmd = [sys.executable, "scripts/paper_experiments.py", "--out", str(out),
           "--steps-scale", "0.5"]
    return out, background.run(cmd, capture_output=True, text=True, timeout=1100)


@pytest.fixture(scope="module")
def summary():
    out, res = background.result("paper_experiments")
    assert res.returncode == 0, res.stderr[-3000:]
    figures = ("fig4_tracking_errors.png", "fig5_error_norms.png", "fig8_wrist_pitch_torque.png",
               "gravity.png", "compliance.png", "nullspace.png")
    for name in figures:
        assert (out / name).stat().st_size > 1000, name
    return json.loads((out / "summary.json").read_text())


@pytest.mark.timeout(1200)
def test_gravity_compensation(summary):
    # Holds still (no push yet): < 0.01 mm; yields to the push; with damping it comes to rest.
    assert summary["gravity_drift_mm"] < 0.01
    assert summary["gravity_push_displacement_mm"] > 5.0
    assert summary["gravity_damped_push_displacement_mm"] > 1.0
    assert summary["gravity_damped_final_joint_speed_rad_s"] < 1e-3


@pytest.mark.timeout(1200)
def test_tracking_all_methods_within_paper_figure(summary):
    # The paper's real robot: within about 3 mm. Same torque for rhqp and hqp (1e-6 rel).
    for meth in ("rhqp", "hqp", "osf"):
        for arm, err in summary["tracking_max_err_mm"][meth].items():
            assert err < 3.0, (meth, arm, err)
    assert summary["rhqp_vs_hqp_max_rel_diff"] < 1e-6


@pytest.mark.timeout(1200)
def test_compliance_redundancy_gives_way(summary):
    # Hands within a few mm (< 10) while the redundant joints move by more than a degree.
    assert summary["compliance_hand_dev_mm"] < 10.0
    assert summary["compliance_max_joint_dev_deg"] > 1.0


@pytest.mark.timeout(1200)
def test_nullspace_motion(summary):
    # Shoulder yaws reach 45° ± 1° while the hands move ≤ 1 mm.
    for yaw in summary["nullspace_yaw_final_deg"]:
        assert abs(yaw - 45.0) <= 1.0
    assert summary["nullspace_hand_dev_mm"] <= 1.0


@pytest.mark.timeout(1200)
def test_wrist_pitch_torque_limit(summary):
    # Never exceeded (1e-9 N m), and it was binding: without it the wrist needs more.
    assert summary["wrist_pitch_max_abs_torque_Nm"] <= 2.3 + 1e-9
    assert summary["wrist_pitch_unlimited_max_abs_torque_Nm"] > 2.3
    assert summary["wrist_pitch_time_at_limit_frac"] > 0.0
