"""Kinematics benchmark: batched forward and analytic Jacobians vs central finite differences (K = 3).

Run: .venv/bin/python experiments/bench_kinematics.py [--batch 100000]
Pinned to one core through the BLAS/OpenMP thread variables set below before numpy is imported.

Every figure is measured twice in the same run: with glibc's default allocator settings, which give large
freed blocks (numpy's temporaries at this batch size) back to the system so that the next temporary
faults its pages in again, and with the heap kept (``mallopt``: no trimming, no mmap for large blocks),
which measures the arithmetic. On a host where page faults are expensive the two differ by up to 2x;
elsewhere they agree. Without glibc only the first is printed.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse  # noqa: E402
import ctypes  # noqa: E402
import ctypes.util  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from stiffflop_mj.kinematics.arm import ContinuumArm  # noqa: E402
from stiffflop_mj.kinematics.link import link_tip  # noqa: E402


def best_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def fd_jacobian(arm: ContinuumArm, q: np.ndarray, h: float = 1e-7) -> np.ndarray:
    cols = []
    for k in range(arm.dof):
        e = np.zeros(arm.dof)
        e[k] = h
        cols.append((arm.forward(q + e)[0] - arm.forward(q - e)[0]) / (2 * h))
    return np.stack(cols, axis=-1)


def keep_heap() -> bool:
    """Ask glibc to keep freed memory in the heap (no trimming, no mmap for large blocks); False without glibc."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        mallopt = libc.mallopt if libc is not None else None
    except (OSError, AttributeError):
        return False
    if mallopt is None:
        return False
    m_trim_threshold, m_top_pad, m_mmap_threshold, m_mmap_max = -1, -2, -3, -4
    big = 1 << 30
    return all(mallopt(opt, val) == 1 for opt, val in ((m_trim_threshold, big), (m_top_pad, 1 << 28),
                                                        (m_mmap_threshold, big), (m_mmap_max, 0)))  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--batch", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if args.batch < 1000 or args.repeats < 1:
        parser.error("--batch must be >= 1000 and --repeats >= 1")
    arm = ContinuumArm(n_links=3)
    rng = np.random.default_rng(0)
    n, K = args.batch, arm.n_links
    L = arm.rest_length_m * (1 + arm.max_elongation * rng.random((n, K)))
    beta = arm.max_bend_rad * rng.random((n, K)) + 1e-12
    q = link_tip(L / beta, rng.uniform(-np.pi, np.pi, (n, K)), beta).reshape(n, -1)
    err = np.abs(arm.jacobian(q[:1000]) - fd_jacobian(arm, q[:1000])).max()
    print(f"K = 3, batch {n:,}, one core, numpy {np.__version__}; max |J - J_fd| = {err:.1e}")
    measure(arm, q, args.repeats, "glibc defaults (freed blocks go back to the system)")
    if keep_heap():
        measure(arm, q, args.repeats, "heap kept (mallopt): the arithmetic")


def measure(arm: ContinuumArm, q: np.ndarray, repeats: int, label: str) -> None:
    n = q.shape[0]
    t_fwd = best_time(lambda: arm.forward(q), repeats)
    t_jac = best_time(lambda: arm.jacobian(q), repeats)
    t_task = best_time(lambda: arm.task_jacobian(q), repeats)
    t_fd = best_time(lambda: fd_jacobian(arm, q), max(1, repeats // 2))
    print(f"{label}:")
    print(f"  forward:            {n / t_fwd:12,.0f} configurations/s   (target >= 1,000,000)")
    print(f"  analytic jacobian:  {n / t_jac:12,.0f} Jacobians/s        (target >= 200,000)")
    print(f"  task jacobian (5-D):{n / t_task:12,.0f} Jacobians/s")
    print(f"  finite differences: {n / t_fd:12,.0f} Jacobians/s")
    print(f"  analytic / FD speed ratio: {t_fd / t_jac:.1f}x   (target >= 5x)")


if __name__ == "__main__":
    main()
