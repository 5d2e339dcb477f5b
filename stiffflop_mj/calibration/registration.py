"""Tracker registration: the rigid transform from a model's base frame to a recording's tracker frame,
fitted by least squares (Kabsch), and the tip errors after it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["Registration", "fit_registration", "tip_errors"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Registration:
    """x_tracker = rotation @ x_model + translation_m: rotation (3, 3), translation_m (3,) [m]."""

    rotation: Array
    translation_m: Array

    def apply(self, points: Array) -> Array:
        """Model-frame points (..., 3) -> tracker frame (..., 3)."""
        return points @ self.rotation.T + self.translation_m

    @classmethod
    def identity(cls) -> Registration:
        return cls(np.eye(3), np.zeros(3))

    def to_json(self) -> dict[str, list]:
        return {"rotation": self.rotation.round(9).tolist(), "translation_m": self.translation_m.round(9).tolist()}


def fit_registration(model_points: Array, measured_points: Array) -> Registration:
    """The rigid transform (6 parameters) minimizing sum |R x_i + t - y_i|^2 over points (T, 3) (Kabsch)."""
    x = np.asarray(model_points, dtype=np.float64)
    y = np.asarray(measured_points, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 3:
        raise ValueError(f"registration: expected two (T >= 3, 3) point sets, got {x.shape} and {y.shape}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("registration: the point sets contain NaN or inf")
    cx, cy = x.mean(axis=0), y.mean(axis=0)
    H = (x - cx).T @ (y - cy)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0)])
    R = Vt.T @ D @ U.T
    return Registration(R, cy - R @ cx)


def tip_errors(model_points: Array, measured_points: Array) -> tuple[Array, Registration]:
    """Per-sample tip error norms (T,) [m] after the fitted registration, and the registration."""
    reg = fit_registration(model_points, measured_points)
    return np.linalg.norm(reg.apply(model_points) - measured_points, axis=1), reg
