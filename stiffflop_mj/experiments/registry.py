"""The experiment registry: each experiment's tasks, protocol and controlled point, and the quick setting."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EXPERIMENTS", "QUICK", "ExperimentSpec", "QuickSetting"]


@dataclass(frozen=True)
class ExperimentSpec:
    """An experiment: its default task files (one sub-experiment each), its protocol (runs x iterations),
    the task its demonstration is recorded on (None: its own) and its controlled point ("tip" or
    "midpoint")."""

    name: str
    description: str
    tasks: tuple[str, ...]
    runs: int
    iterations: int
    demo_task: str | None = "tip"
    point: str = "tip"

    def __post_init__(self) -> None:
        if self.point not in ("tip", "midpoint"):
            raise ValueError(f"point: 'tip' or 'midpoint', got {self.point!r}")
        if self.runs < 1 or self.iterations < 0 or not self.tasks:
            raise ValueError(f"experiment {self.name!r}: needs tasks, runs >= 1 and iterations >= 0")


EXPERIMENTS: dict[str, ExperimentSpec] = {
    "tip": ExperimentSpec(
        "tip",
        "Paper §5.1: tip through two via-points, avoiding a sphere with the whole body; one irrelevant "
        "candidate via-point.",
        ("tip",),
        runs=30,
        iterations=300,
        demo_task=None,
    ),
    "generalize": ExperimentSpec(
        "generalize",
        "Paper Fig. 8: the via-points moved to new positions, refined with the same settings from the "
        "same demonstration.",
        ("generalize_1", "generalize_2", "generalize_3"),
        runs=30,
        iterations=300,
    ),
    "midpoint": ExperimentSpec(
        "midpoint",
        "Paper §5.2: the surgeon's cut at the tip; the mid-point learns to pass via-points in the nullspace "
        "while the body avoids a sphere (same demonstration as tip).",
        ("midpoint",),
        runs=20,
        iterations=850,
        point="midpoint",
    ),
}


@dataclass(frozen=True)
class QuickSetting:
    """The small setting of ``--quick``: two runs of the tip protocol's 300 trials on the analytic model,
    a few seconds of refinement per run."""

    backend: str = "kinematic"
    runs: int = 2
    iterations: int = 300


QUICK = QuickSetting()
