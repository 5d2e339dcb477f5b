"""The CMA-ES baseline behind the RWEM ask/tell interface, against pycma used directly."""

from __future__ import annotations

import sys

import numpy as np
import pytest

cma = pytest.importorskip("cma")

from stiffflop_mj.learning.cmaes import CMAES, CMAUnavailable  # noqa: E402

PEAK = np.array([1.5, -1.0, 0.5])


def _reward(theta: np.ndarray) -> float:
    return float(np.exp(-0.5 * np.sum((theta - PEAK) ** 2)))


def _raw_cma(f_z, P: int, n_evals: int, seed: int) -> np.ndarray:
    """pycma used directly in whitened coordinates z, minimizing -reward."""
    rng = np.random.default_rng(seed)
    opts = {"randn": lambda *s: rng.standard_normal(s), "seed": np.nan, "verbose": -9, "verb_log": 0, "verb_disp": 0}
    es = cma.CMAEvolutionStrategy(np.zeros(P), 1.0, opts)
    told = 0
    while told < n_evals:
        Z = es.ask()
        es.tell(Z, [-f_z(z) for z in Z])
        told += len(Z)
    return np.asarray(es.mean)


def test_wrapper_reproduces_pycma_in_whitened_coordinates() -> None:
    mean0 = np.array([0.3, 0.1, -0.2])
    cov0 = np.array([[0.5, 0.1, 0.0], [0.1, 0.8, 0.2], [0.0, 0.2, 0.3]])
    L = np.linalg.cholesky(cov0)
    es = CMAES(mean0, cov0, rng=4)
    n = 10 * es.popsize
    for _ in range(n):
        theta = es.ask()
        es.tell(theta, _reward(theta))
    z_mean = _raw_cma(lambda z: _reward(mean0 + L @ z), 3, n, seed=4)
    np.testing.assert_allclose(es.mean, mean0 + L @ z_mean, atol=1e-12)
    assert es.n_told == n


def test_cmaes_solves_the_toy_and_reports_best() -> None:
    es = CMAES(np.zeros(3), np.eye(3), rng=0)
    for _ in range(300):
        theta = es.ask()
        es.tell(theta, _reward(theta))
    assert np.linalg.norm(es.mean - PEAK) < 0.05
    theta, ret = es.best
    assert ret == max(r for _, r in es.history) and ret > 0.99
    assert np.all(np.linalg.eigvalsh(es.cov) > 0)


def test_initial_population_follows_cov0() -> None:
    mean0 = np.array([1.0, 2.0])
    cov0 = np.array([[4.0, 1.0], [1.0, 1.0]])
    es = CMAES(mean0, cov0, popsize=4000, rng=1)
    S = np.array([es.ask() for _ in range(4000)])
    np.testing.assert_allclose(S.mean(0), mean0, atol=0.1)
    np.testing.assert_allclose(np.cov(S.T), cov0, atol=0.25)
    np.testing.assert_allclose(es.cov, cov0, atol=1e-3)  # nothing told yet: sigma = 1, C ~ I


def test_out_of_order_tells_and_overlapping_populations() -> None:
    es = CMAES(np.zeros(2), np.eye(2), popsize=4, rng=3)
    thetas = [es.ask() for _ in range(6)]  # one and a half populations outstanding
    for th in thetas[::-1]:
        es.tell(th, _reward(np.r_[th, 0.0]))
    assert es.n_told == 6
    with pytest.raises(ValueError, match="ask"):
        es.tell(thetas[0], 0.5)  # already told
    with pytest.raises(ValueError, match="ask"):
        es.tell(np.array([9.0, 9.0]), 0.5)  # never asked


def test_negative_returns_allowed_but_not_nan() -> None:
    es = CMAES(np.zeros(2), np.eye(2), rng=0)
    th = es.ask()
    with pytest.raises(ValueError, match="finite"):
        es.tell(th, float("nan"))
    with pytest.raises(ValueError, match="shape"):
        es.tell(np.zeros(3), 1.0)
    es.tell(th, -5.0)
    assert es.best[1] == -5.0


def test_deterministic_and_no_global_random_state() -> None:
    before = np.random.get_state()[1].copy()
    runs = []
    for _ in range(2):
        es = CMAES(np.zeros(3), np.eye(3), rng=np.random.default_rng(8))
        for _ in range(40):
            theta = es.ask()
            es.tell(theta, _reward(theta))
        runs.append(es.thetas)
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(np.random.get_state()[1], before)


def test_missing_cma_gives_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "cma", None)
    with pytest.raises(CMAUnavailable, match="pip install"):
        CMAES(np.zeros(2), np.eye(2))
