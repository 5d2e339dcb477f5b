"""Reward-weighted EM policy search with importance sampling (paper §3.2, Eq. 3), behind ask/tell.

The search distribution N(mean, cov) over a flat parameter vector theta (P,) is re-estimated after every
told rollout (once ``n_initial`` rollouts have been told) from the ``n_best`` best rollouts seen so far,
weighted by their raw non-negative returns, plus a minimum exploration covariance Sigma_0 (``min_cov``):

    mean <- sum_m R_m theta_m / sum_m R_m
    cov  <- sum_m R_m (theta_m - c)(theta_m - c)^T / sum_m R_m + Sigma_0

with c the *new* mean by default (``cov_around="new"``, the paper's Eq. 3) or the mean before the update
(``cov_around="old"``, as PbDlib's code and PoWER do). Until ``n_initial`` rollouts are told, ``ask`` samples
the initial distribution N(mean0, cov0) (PbDlib: 10 initial samples, then one per iteration).

Credit groups (optional, ``groups``): theta is partitioned into G groups (e.g. the parameters of each
GMM component) and every rollout's return is told split into G non-negative credits that sum to it
(e.g. R_i = sum_n h_i(t_n) sum_j mu^r_jn r_jn, the rewards earned while component i is active). Each group
is then re-estimated by the same update from the M best rollouts *by its own credit*, as PoWER weights
exploration by the rewards it is responsible for; the covariance is block-diagonal over the groups plus
Sigma_0. One group (the default) is exactly Eq. 3.

Exploration floor (optional, ``floor_rule="success"``): Eq. 3 has no step-size control, so a search whose
optimum lies far from the initial policy walks there in steps of about Sigma_0 (the scatter of the M best
shrinks onto them). The success rule scales each group's Sigma_0 by s_g^2, with s_g adapted by the
one-fifth success rule of the (1+1)-ES: s_g <- s_g exp(1/3) when a rollout enters the group's M best and
s_g exp(-1/12) when it does not (a stationary success rate of 1/5), clipped to [``floor_scale_min``,
``floor_scale_max``] ([1, 10] by default).
Sigma_0 stays the minimum exploration; consistent progress widens it and stalling shrinks it back, so the
final precision is that of the fixed floor. ``floor_scale_min`` < 1 lets stalling shrink it below Sigma_0
too (a finer finish, and less exploration where a search is stuck). ``floor_rule="fixed"`` (the default)
is Eq. 3 as written.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np

from stiffflop_mj.learning.checks import as_cov, as_rng, spd

__all__ = ["FLOOR_RULES", "RewardWeightedEM", "rng_state_to_json", "rng_from_json"]

_STATE_VERSION = 3  # 2 added credit groups, 3 the floor rule; older states load as one group / fixed floor

FLOOR_RULES = ("fixed", "success")
_SUCCESS_TARGET = 0.2  # the one-fifth rule
_SUCCESS_DAMPING = 3.0  # exp(1/3) per success, exp(-1/12) per failure


def rng_state_to_json(rng: np.random.Generator) -> str:
    """The bit-generator state of ``rng`` as a JSON string (no pickle)."""
    return json.dumps(rng.bit_generator.state, default=lambda o: np.asarray(o).tolist())


def rng_from_json(text: str) -> np.random.Generator:
    """A Generator whose bit generator resumes exactly from ``rng_state_to_json`` output."""
    state = json.loads(str(text))
    name = state.get("bit_generator")
    bitgen_cls = getattr(np.random, str(name), None)
    if bitgen_cls is None or not isinstance(bitgen_cls, type) or not issubclass(bitgen_cls, np.random.BitGenerator):
        raise ValueError(f"unknown bit generator {name!r} in rng state")
    bitgen = bitgen_cls()
    reference = bitgen.state

    def restore(value: Any, ref: Any) -> Any:
        if isinstance(ref, dict):
            return {k: restore(value[k], ref[k]) for k in ref}
        if isinstance(ref, np.ndarray):
            return np.asarray(value, dtype=ref.dtype)
        return value

    bitgen.state = restore(state, reference)
    return np.random.Generator(bitgen)


def _as_groups(groups: object, P: int) -> np.ndarray:
    """Credit-group labels (P,) as ints 0..G-1 with every label used; None -> one group."""
    if groups is None:
        return np.zeros(P, dtype=int)
    g = np.asarray(groups)
    if g.shape != (P,):
        raise ValueError(f"groups must have shape ({P},), got {g.shape}")
    if g.dtype.kind not in "iu" and not (g.dtype.kind == "f" and np.all(np.isfinite(g)) and np.all(g == np.round(g))):
        raise ValueError(f"groups must be integer labels, got dtype {g.dtype}")
    g = g.astype(int)
    if g.min() < 0 or set(np.unique(g).tolist()) != set(range(int(g.max()) + 1)):
        raise ValueError(f"groups must use every label 0..G-1, got {sorted(set(g.tolist()))}")
    return g


def _block_index(idx: np.ndarray) -> tuple[slice | np.ndarray, Any]:
    """(entries, block) indices of a group's parameters idx (n,): slices when they are contiguous (as
    the per-component groups are), so the update reads and writes views instead of fancy-index copies."""
    if idx.size and np.all(np.diff(idx) == 1):
        sl = slice(int(idx[0]), int(idx[-1]) + 1)
        return sl, (sl, sl)
    return idx, np.ix_(idx, idx)


class RolloutHistory:
    """Read-outs of the rollouts told to an ask/tell optimizer (shared by RWEM and the CMA-ES baseline).

    Subclasses keep ``_thetas`` (list of (P,) arrays), ``_returns`` (list of floats) and ``_P``.
    """

    _thetas: list[np.ndarray]
    _returns: list[float]
    _P: int

    def _check_told(self, theta: object, ret: float) -> tuple[np.ndarray, float]:
        """Validated (theta (P,), return) of a tell: ValueError on a wrong shape, NaN/inf or a non-number."""
        th = np.array(theta, dtype=float)
        if th.shape != (self._P,):
            raise ValueError(f"theta must have shape ({self._P},), got {th.shape}")
        if not np.all(np.isfinite(th)):
            raise ValueError("theta contains NaN or infinite values")
        try:
            r = float(ret)
        except (TypeError, ValueError):
            raise ValueError(f"ret must be a real number, got {ret!r}") from None
        if not np.isfinite(r):
            raise ValueError(f"ret must be finite, got {r}")
        return th, r

    @property
    def history(self) -> list[tuple[np.ndarray, float]]:
        """All told rollouts in order: [(theta (P,), return), ...]."""
        return [(t.copy(), r) for t, r in zip(self._thetas, self._returns, strict=True)]

    @property
    def thetas(self) -> np.ndarray:
        """Told parameter vectors (n, P)."""
        return np.array(self._thetas).reshape(-1, self._P)

    @property
    def returns(self) -> np.ndarray:
        """Told returns (n,)."""
        return np.array(self._returns, dtype=float)


class RewardWeightedEM(RolloutHistory):
    """Reward-weighted EM (paper Eq. 3) with the M best rollouts so far as importance sampling.

    mean0 (P,), cov0 (P, P) (or a scalar / (P,) variances): initial search distribution.
    n_best: M, the number of best rollouts reused. min_cov: Sigma_0, scalar s (s I), (P,) or (P, P).
    n_initial: rollouts sampled from the initial distribution before the first update.
    cov_around: "new" (paper) or "old" (PbDlib, PoWER) mean for the covariance estimate.
    groups: None (one group: Eq. 3 on the whole of theta) or (P,) integer labels 0..G-1, every label
    used: the credit groups; ``tell`` then takes ``credits`` (G,).
    floor_rule: "fixed" (Sigma_0 as given, Eq. 3) or "success" (each group's Sigma_0 scaled by s_g^2, the
    one-fifth success rule, s_g in [floor_scale_min, floor_scale_max], floor_scale_min in (0, 1], 1 by
    default; see the module docstring).
    Returns must be finite and >= 0. A group whose M best credits sum to zero keeps its mean and its block
    of the covariance (with one group: the whole distribution is kept unchanged).
    """

    def __init__(
        self,
        mean0: object,
        cov0: object,
        *,
        n_best: int = 5,
        min_cov: object = 0.1,
        n_initial: int = 10,
        cov_around: Literal["new", "old"] = "new",
        groups: object = None,
        floor_rule: Literal["fixed", "success"] = "fixed",
        floor_scale_max: float = 10.0,
        floor_scale_min: float = 1.0,
        rng: np.random.Generator | int | None = None,
    ) -> None:
        mean = np.array(mean0, dtype=float)
        if mean.ndim != 1 or mean.size == 0:
            raise ValueError(f"mean0 must be a non-empty 1-D array (P,), got shape {mean.shape}")
        if not np.all(np.isfinite(mean)):
            raise ValueError("mean0 contains NaN or infinite values")
        P = mean.size
        if isinstance(n_best, bool) or not isinstance(n_best, (int, np.integer)) or n_best < 1:
            raise ValueError(f"n_best must be a positive integer, got {n_best!r}")
        if isinstance(n_initial, bool) or not isinstance(n_initial, (int, np.integer)) or n_initial < 1:
            raise ValueError(f"n_initial must be a positive integer, got {n_initial!r}")
        if cov_around not in ("new", "old"):
            raise ValueError(f"cov_around must be 'new' or 'old', got {cov_around!r}")
        if floor_rule not in FLOOR_RULES:
            raise ValueError(f"floor_rule must be one of {FLOOR_RULES}, got {floor_rule!r}")
        try:
            scale_max = float(floor_scale_max)
        except (TypeError, ValueError):
            raise ValueError(f"floor_scale_max must be a number >= 1, got {floor_scale_max!r}") from None
        if not (np.isfinite(scale_max) and scale_max >= 1.0):
            raise ValueError(f"floor_scale_max must be a finite number >= 1, got {floor_scale_max!r}")
        try:
            scale_min = float(floor_scale_min)
        except (TypeError, ValueError):
            raise ValueError(f"floor_scale_min must be a number in (0, 1], got {floor_scale_min!r}") from None
        if not (np.isfinite(scale_min) and 0.0 < scale_min <= 1.0):
            raise ValueError(f"floor_scale_min must be a finite number in (0, 1], got {floor_scale_min!r}")
        self._P = P
        self._groups = _as_groups(groups, P)
        self._G = int(self._groups.max()) + 1
        self._blocks = [_block_index(np.flatnonzero(self._groups == g)) for g in range(self._G)]
        self._mean0 = mean
        self._cov0, self._chol0 = as_cov("cov0", cov0, P)
        self._min_cov, _ = as_cov("min_cov", min_cov, P)
        self.n_best = int(n_best)
        self.n_initial = int(n_initial)
        self.cov_around: str = cov_around
        self.floor_rule: str = floor_rule
        self.floor_scale_max = scale_max
        self.floor_scale_min = scale_min
        self._floor_scales = np.ones(self._G)
        self.rng = as_rng(rng)
        self._mean = mean.copy()
        self._cov = self._cov0.copy()
        self._chol = self._chol0.copy()
        self._thetas: list[np.ndarray] = []
        self._returns: list[float] = []
        self._credits: list[np.ndarray] = []  # (G,) per told rollout
        self._best: list[list[int]] = [[] for _ in range(self._G)]  # per group: history indices, best first

    # ----------------------------------------------------------------- ask / tell
    @property
    def n_params(self) -> int:
        return self._P

    @property
    def groups(self) -> np.ndarray:
        """Credit group of each parameter (P,), labels 0..G-1."""
        return self._groups.copy()

    @property
    def n_groups(self) -> int:
        return self._G

    def ask(self) -> np.ndarray:
        """A new parameter vector theta (P,) sampled from the current search distribution."""
        z = self.rng.standard_normal(self._P)
        return self._mean + self._chol @ z

    def tell(self, theta: object, ret: float, credits: object = None) -> None:
        """Report the return (finite, >= 0) of a rollout with parameters theta (P,).

        credits (G,): the return split over the credit groups (non-negative, summing to ``ret``); required
        with more than one group, optional ([ret]) with one."""
        th, r = self._check_told(theta, ret)
        if r < 0:
            raise ValueError(f"ret must be non-negative (rewards are treated as likelihoods), got {r}")
        c = self._check_credits(credits, r)
        n = len(self._returns)
        self._thetas.append(th)
        self._returns.append(r)
        self._credits.append(c)
        entered = [self._insert_best(g, n) for g in range(self._G)]
        if self.floor_rule == "success" and n >= self.n_initial:  # sampled from an updated distribution
            step = (np.asarray(entered, dtype=float) - _SUCCESS_TARGET) / (_SUCCESS_DAMPING * (1 - _SUCCESS_TARGET))
            self._floor_scales = np.clip(
                self._floor_scales * np.exp(step), self.floor_scale_min, self.floor_scale_max
            )
        if n + 1 >= self.n_initial:
            self._update()

    def _check_credits(self, credits: object, ret: float) -> np.ndarray:
        if credits is None:
            if self._G > 1:
                msg = f"credits: this optimizer has {self._G} credit groups; give the return split over them"
                raise ValueError(msg)
            return np.array([ret])
        c = np.array(credits, dtype=float)
        if c.shape != (self._G,):
            raise ValueError(f"credits must have shape ({self._G},), got {c.shape}")
        if not np.all(np.isfinite(c)) or np.any(c < 0):
            raise ValueError(f"credits must be finite and non-negative, got {c}")
        if abs(c.sum() - ret) > 1e-9 * max(1.0, abs(ret)):
            raise ValueError(f"credits must sum to the return {ret!r}, got {c.sum()!r}")
        return c

    def _insert_best(self, g: int, n: int) -> bool:
        """Insert rollout n into group g's best list (descending credit; ties: earlier first); True if it
        entered."""
        best = self._best[g]
        r = self._credits[n][g]
        pos = len(best)
        while pos > 0 and self._credits[best[pos - 1]][g] < r:
            pos -= 1
        if pos < self.n_best:
            best.insert(pos, n)
            del best[self.n_best :]
            return True
        return False

    def _update(self) -> None:
        new_mean = self._mean.copy()
        new_cov = np.zeros_like(self._cov)
        informed = np.zeros(self._P, dtype=bool)
        for g, (sl, block) in enumerate(self._blocks):
            idx = self._best[g]
            R = np.array([self._credits[i][g] for i in idx])
            with np.errstate(over="ignore"):  # an overflowing sum is handled just below
                total = R.sum()
            if total == np.inf:  # returns near the float range: the same weights from returns scaled down
                R = R / R.max()
                total = R.sum()
            if not total > 0:  # no information on this group in its best rollouts: keep its block
                new_cov[block] = self._cov[block]
                continue
            w = R / total
            T = np.stack([self._thetas[i][sl] for i in idx])
            m = w @ T
            centre = m if self.cov_around == "new" else self._mean[sl]
            diff = T - centre
            new_mean[sl] = m
            new_cov[block] = (w * diff.T) @ diff
            informed[sl] = True
        floor = self._min_cov
        if self.floor_rule == "success":
            scale = self._floor_scales[self._groups]
            floor = floor * np.outer(scale, scale)
        if informed.all():
            new_cov += floor
        elif informed.any():
            new_cov[np.ix_(informed, informed)] += floor[np.ix_(informed, informed)]
        else:
            return  # keep the current distribution
        new_cov = 0.5 * (new_cov + new_cov.T)
        if not (np.all(np.isfinite(new_cov)) and np.all(np.isfinite(new_mean))):
            raise ValueError("theta: the best rollouts' parameters are too large for their covariance to be finite "
                             "(rescale the parameters)")
        self._mean = new_mean
        self._cov = new_cov
        self._chol = np.linalg.cholesky(new_cov)

    # ----------------------------------------------------------------- read-outs
    @property
    def mean(self) -> np.ndarray:
        """Current search mean (P,)."""
        return self._mean.copy()

    @property
    def cov(self) -> np.ndarray:
        """Current search covariance (P, P)."""
        return self._cov.copy()

    @property
    def min_cov(self) -> np.ndarray:
        return self._min_cov.copy()

    @property
    def floor_scales(self) -> np.ndarray:
        """The exploration-floor scale s_g of each group (G,): Sigma_0 is scaled by s_g^2 (ones when fixed)."""
        return self._floor_scales.copy()

    @property
    def n_told(self) -> int:
        return len(self._returns)

    @property
    def best(self) -> tuple[np.ndarray, float]:
        """Best rollout so far by its return: (theta (P,), return). Ties go to the earliest."""
        if not self._returns:
            raise ValueError("no rollout has been told yet")
        i = int(np.argmax(self._returns))
        return self._thetas[i].copy(), self._returns[i]

    @property
    def credits(self) -> np.ndarray:
        """Told credits (n, G) (one group: the returns)."""
        return np.array(self._credits, dtype=float).reshape(-1, self._G)

    # ----------------------------------------------------------------- checkpointing
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume identically, as numpy arrays, ints and strings (npz / JSON friendly).

        For JSON, convert arrays with ``.tolist()``; ``from_state_dict`` accepts lists, arrays, 0-d arrays.
        """
        return {
            "version": _STATE_VERSION,
            "mean0": self._mean0.copy(),
            "cov0": self._cov0.copy(),
            "min_cov": self._min_cov.copy(),
            "n_best": self.n_best,
            "n_initial": self.n_initial,
            "cov_around": self.cov_around,
            "groups": self._groups.copy(),
            "floor_rule": self.floor_rule,
            "floor_scale_max": np.asarray(self.floor_scale_max),
            "floor_scale_min": np.asarray(self.floor_scale_min),
            "floor_scales": self._floor_scales.copy(),
            "credits": self.credits,
            "mean": self._mean.copy(),
            "cov": self._cov.copy(),
            "thetas": self.thetas,
            "returns": self.returns,
            "rng_state": rng_state_to_json(self.rng),
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> RewardWeightedEM:
        """Rebuild from ``state_dict()`` output (also after a round trip through npz or JSON)."""
        required = (
            "mean0",
            "cov0",
            "min_cov",
            "n_best",
            "n_initial",
            "cov_around",
            "mean",
            "cov",
            "thetas",
            "returns",
            "rng_state",
        )
        missing = [k for k in required if k not in state]
        if missing:
            raise ValueError(f"state is missing {missing}")
        version = int(np.asarray(state.get("version", _STATE_VERSION)))
        if version not in (1, 2, _STATE_VERSION):
            raise ValueError(f"unsupported state version {version}")
        missing = [k for k in ("floor_rule", "floor_scale_max", "floor_scales") if version >= 3 and k not in state]
        if missing:
            raise ValueError(f"state is missing {missing}")
        groups = state.get("groups") if version >= 2 else None
        obj = cls(
            np.asarray(state["mean0"], dtype=float),
            np.asarray(state["cov0"], dtype=float),
            n_best=int(np.asarray(state["n_best"])),
            min_cov=np.asarray(state["min_cov"], dtype=float),
            n_initial=int(np.asarray(state["n_initial"])),
            cov_around=str(np.asarray(state["cov_around"])),  # type: ignore[arg-type]
            groups=None if groups is None else np.asarray(groups),
            floor_rule=str(np.asarray(state["floor_rule"])) if version >= 3 else "fixed",  # type: ignore[arg-type]
            floor_scale_max=float(np.asarray(state["floor_scale_max"])) if version >= 3 else 10.0,
            floor_scale_min=float(np.asarray(state["floor_scale_min"])) if "floor_scale_min" in state else 1.0,
            rng=rng_from_json(str(np.asarray(state["rng_state"]))),
        )
        P = obj._P
        returns = np.asarray(state["returns"], dtype=float).reshape(-1)
        thetas = np.asarray(state["thetas"], dtype=float).reshape(-1, P)
        if thetas.shape[0] != returns.shape[0]:
            raise ValueError(f"state has {thetas.shape[0]} thetas but {returns.shape[0]} returns")
        if not (np.all(np.isfinite(returns)) and np.all(returns >= 0) and np.all(np.isfinite(thetas))):
            raise ValueError("state history contains invalid thetas or returns")
        if version >= 2 and "credits" in state:
            credits = np.asarray(state["credits"], dtype=float).reshape(-1, obj._G)
        elif obj._G == 1:
            credits = returns[:, None]
        else:
            raise ValueError("state has credit groups but no credits")
        if credits.shape[0] != returns.shape[0]:
            raise ValueError(f"state has {credits.shape[0]} credits but {returns.shape[0]} returns")
        if not (np.all(np.isfinite(credits)) and np.all(credits >= 0)):
            raise ValueError("state history contains invalid credits")
        obj._thetas = [t.copy() for t in thetas]
        obj._returns = [float(r) for r in returns]
        obj._credits = [c.copy() for c in credits]
        for g in range(obj._G):
            order = np.argsort(-credits[:, g], kind="stable")
            obj._best[g] = [int(i) for i in order[: obj.n_best]]
        mean = np.asarray(state["mean"], dtype=float)
        if mean.shape != (P,) or not np.all(np.isfinite(mean)):
            raise ValueError(f"state mean must be a finite ({P},) array")
        obj._mean = mean.copy()
        obj._cov, obj._chol = spd("state cov", state["cov"], P)
        if version >= 3:
            scales = np.asarray(state["floor_scales"], dtype=float).reshape(-1)
            if scales.shape != (obj._G,) or not np.all(np.isfinite(scales)) or np.any(scales < obj.floor_scale_min):
                msg = f"state floor_scales must be ({obj._G},) finite values >= floor_scale_min {obj.floor_scale_min}"
                raise ValueError(msg)
            obj._floor_scales = scales.copy()
        return obj
