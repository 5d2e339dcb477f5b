"""CMA-ES baseline (pycma, the optional ``cma`` extra) behind the same ask/tell interface as RWEM.

``CMAES(mean0, cov0).ask() -> theta``, ``.tell(theta, ret)`` with *returns to maximize* (pycma minimizes,
so it is told -ret). pycma works on whole populations: ``ask`` hands out one member at a time and the
population is passed to pycma once all its members are told. The search runs in whitened coordinates
z = L^-1 (theta - mean0), L L^T = cov0, so the initial search distribution is exactly N(mean0, cov0).
All randomness comes from ``rng`` (pycma's ``randn`` option); numpy's global random state is not used.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from stiffflop_mj.learning.checks import as_cov, as_rng
from stiffflop_mj.learning.rwem import RolloutHistory

__all__ = ["CMAES", "CMAUnavailable"]


class CMAUnavailable(ImportError):
    """The optional ``cma`` package (pycma) is not installed."""


def _import_cma() -> Any:
    try:
        import cma
    except ImportError as exc:
        raise CMAUnavailable(
            "the CMA-ES baseline needs the optional 'cma' package: pip install 'stiffflop-mj[cma]' (or pip install cma)"
        ) from exc
    return cma


class CMAES(RolloutHistory):
    """CMA-ES with ask/tell over theta (P,), maximizing returns.

    mean0 (P,), cov0 (P, P) (or scalar / (P,) variances) define the initial N(mean0, cov0).
    popsize: pycma's lambda (default 4 + floor(3 ln P)). options: extra pycma options.
    """

    def __init__(
        self,
        mean0: object,
        cov0: object,
        *,
        popsize: int | None = None,
        rng: np.random.Generator | int | None = None,
        options: dict[str, Any] | None = None,
    ) -> None:
        cma = _import_cma()
        mean = np.array(mean0, dtype=float)
        if mean.ndim != 1 or mean.size < 2 or not np.all(np.isfinite(mean)):
            raise ValueError(f"mean0 must be a finite 1-D array with at least 2 entries, got shape {mean.shape}")
        P = mean.size
        self._P = P
        self._mean0 = mean
        cov, self._L = as_cov("cov0", cov0, P)
        self.rng = as_rng(rng)
        opts: dict[str, Any] = {
            "randn": lambda *shape: self.rng.standard_normal(shape),
            "seed": np.nan,  # never touch numpy's global seed
            "verbose": -9,
            "verb_log": 0,
            "verb_disp": 0,
        }
        if popsize is not None:
            if isinstance(popsize, bool) or not isinstance(popsize, (int, np.integer)) or popsize < 2:
                raise ValueError(f"popsize must be an integer >= 2, got {popsize!r}")
            opts["popsize"] = int(popsize)
        if options:
            opts.update(options)
        self._es = cma.CMAEvolutionStrategy(np.zeros(P), 1.0, opts)
        self._pending: list[dict[str, Any]] = []  # outstanding populations: z, theta, returns
        self._thetas: list[np.ndarray] = []
        self._returns: list[float] = []
        self._best_i: int | None = None

    @property
    def n_params(self) -> int:
        return self._P

    @property
    def popsize(self) -> int:
        return int(self._es.popsize)

    def _to_theta(self, z: np.ndarray) -> np.ndarray:
        return self._mean0 + self._L @ z

    def ask(self) -> np.ndarray:
        """Next parameter vector theta (P,) of the current (or a new) population."""
        for pop in self._pending:
            if pop["next"] < len(pop["z"]):
                break
        else:
            zs = [np.asarray(z, dtype=float) for z in self._es.ask()]
            pop = {"z": zs, "theta": [self._to_theta(z) for z in zs], "ret": [None] * len(zs), "next": 0}
            self._pending.append(pop)
        i = pop["next"]
        pop["next"] += 1
        return pop["theta"][i].copy()

    def tell(self, theta: object, ret: float) -> None:
        """Report the return (finite; larger is better) of a theta handed out by ``ask``."""
        th, r = self._check_told(theta, ret)
        for pop in self._pending:
            for i in range(pop["next"]):
                if pop["ret"][i] is None and np.array_equal(pop["theta"][i], th):
                    pop["ret"][i] = r
                    break
            else:
                continue
            break
        else:
            raise ValueError("theta was not handed out by ask() or was already told")
        self._thetas.append(th.copy())
        self._returns.append(r)
        if self._best_i is None or r > self._returns[self._best_i]:
            self._best_i = len(self._returns) - 1
        while self._pending and all(v is not None for v in self._pending[0]["ret"]):
            done = self._pending.pop(0)
            self._es.tell(done["z"], [-v for v in done["ret"]])

    @property
    def mean(self) -> np.ndarray:
        """Current search mean (P,) in theta coordinates."""
        return self._to_theta(np.asarray(self._es.mean, dtype=float))

    @property
    def cov(self) -> np.ndarray:
        """Current search covariance sigma^2 L C L^T (P, P) in theta coordinates."""
        C = np.asarray(self._es.sm.covariance_matrix if hasattr(self._es.sm, "covariance_matrix") else self._es.C)
        return self._es.sigma**2 * (self._L @ C @ self._L.T)

    @property
    def n_told(self) -> int:
        return len(self._returns)

    @property
    def best(self) -> tuple[np.ndarray, float]:
        """Best told rollout: (theta (P,), return)."""
        if self._best_i is None:
            raise ValueError("no rollout has been told yet")
        return self._thetas[self._best_i].copy(), self._returns[self._best_i]
