"""The kept-out start's search over the keep-out's margin (transfer.start)."""

import numpy as np
import pytest

import stiffflop_mj.transfer.start as start
from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.transfer.refinement import RefinementConfig
from stiffflop_mj.transfer.task import default_task_path, load_task


class _Coords:
    def to_q(self, q: np.ndarray) -> np.ndarray:
        return q


class _Policy:
    def __init__(self, q: np.ndarray) -> None:
        self.q = q

    def predict(self, t: np.ndarray) -> np.ndarray:
        return self.q


def _search(monkeypatch, gap_mm, miss_mm=lambda extra_mm: 0.0):
    """Run the kept-out search with fits whose commanded body clears the sphere by gap_mm(margin) and whose
    tip misses its anchor by miss_mm(margin); returns the margins tried [mm] and the margin returned."""
    arm, task = ContinuumArm(), load_task(default_task_path("tip"))
    T = len(task.times_s)
    tried: list[float] = []

    def fake_fit(arm_, task_, path_m, q, err, keep_out, config, rng, backend, anchors):
        extra = round((keep_out.margin_m - 0.1 * arm.radius_m) * 1e3, 9)
        tried.append(extra)
        shapes = np.tile(arm.rest_q(), (T, 1))
        shapes[:, 2] += miss_mm(extra) * 1e-3  # the first link longer: the tip off the path along z
        return shapes, np.zeros(T), _Coords(), _Policy(shapes)

    monkeypatch.setattr(start, "_fit_start", fake_fit)
    monkeypatch.setattr(start, "sphere_clearance_m",
                        lambda body, c, r, body_radius_m: np.array([gap_mm(tried[-1]) * 1e-3]))
    path = arm.forward(np.tile(arm.rest_q(), (T, 1)))[0]
    q, *_ = start._kept_out_start(arm, task, path, None, None, RefinementConfig(), np.random.default_rng(0), None,
                                  np.array([10, 50]))  # fmt: skip
    return tried, round(float(q[0, 2] - arm.rest_q()[2]) * 1e3, 9)


def test_the_margin_is_widened_then_bisected_and_the_narrowest_clear_fit_kept(monkeypatch):
    tried, _ = _search(monkeypatch, lambda extra: extra - 4.0)  # clear from a 4 mm margin on
    assert tried == pytest.approx([0.0, 4.0, 2.0, 3.0])
    assert len(tried) == start.KEEP_OUT_FITS


def test_a_clear_plain_margin_is_the_only_fit(monkeypatch):
    tried, _ = _search(monkeypatch, lambda extra: 1.0)
    assert tried == [0.0]


def test_of_the_clear_fits_the_one_nearest_the_via_points_is_kept(monkeypatch):
    """Fits at 0, 2, 1 and 0.5 mm; those at 2 and 1 mm clear the sphere. The one whose tip misses its
    anchors least is kept."""
    gap = {0.0: -2.0, 2.0: 0.5, 1.0: 0.5, 0.5: -1.0}.get
    tried, miss = _search(monkeypatch, gap, miss_mm=lambda extra: {2.0: 1.0}.get(extra, 3.0))
    assert tried == pytest.approx([0.0, 2.0, 1.0, 0.5]) and miss == pytest.approx(1.0)  # the 2 mm fit
    tried, miss = _search(monkeypatch, gap, miss_mm=lambda extra: {1.0: 1.0}.get(extra, 3.0))
    assert miss == pytest.approx(1.0)  # the 1 mm fit
    tried, miss = _search(monkeypatch, gap, miss_mm=lambda extra: 2.0 + extra)
    assert miss == pytest.approx(3.0)  # the 1 mm fit


def test_when_no_fit_clears_the_one_least_on_the_sphere_is_kept(monkeypatch):
    tried, miss = _search(monkeypatch, lambda extra: -5.0 + 0.1 * extra, miss_mm=lambda extra: extra)
    assert tried == pytest.approx([0.0, 5.0, 9.5, 13.55])
    assert miss == pytest.approx(13.55)  # the widest margin came least onto the sphere
