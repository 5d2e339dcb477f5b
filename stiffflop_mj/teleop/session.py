"""The teleoperation loop: poll the input, limit the tip command, step the controller, log every step.

``run_session`` is headless (input -> controller -> ``SessionLog``); the live viewers
(``stiffflop_mj.teleop.viewers``) run the same loop paced to the wall clock. The tip command is
rate-limited to ``max_tip_speed_m_per_s`` and kept within 0.2 L0 of the actual tip (no wind-up when the
arm cannot follow). ``default_script`` is the scripted surgeon of ``stiffflop teleop --input scripted``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.physics.control import pressures_from_q
from stiffflop_mj.teleop.controller import StepInfo, TeleopController, arm_params
from stiffflop_mj.teleop.inputs import ScriptedInput, TipCommand, TipInput
from stiffflop_mj.teleop.params import TeleopParams

if TYPE_CHECKING:
    from stiffflop_mj.transfer.task import Task

Array = NDArray[np.float64]

__all__ = ["SessionLog", "default_script", "run_session"]

LEASH_LINKS = 0.2  # the tip target stays within this many rest lengths of the actual tip


@dataclass(frozen=True, eq=False)
class SessionLog:
    """What happened in a session, one row per control step (T steps).

    t_s (T,); command_m (T, 3) the input's target; target_m (T, 3) after the speed limit and fixture;
    tip_m (T, 3); q (T, 3K + 6); tip_error_m, trocar_error_m, sphere_clearance_m (T,); via_distances_m
    (T, V) (nan before a via-point exists); via_points_m (V, 3); marks_t_s (V,) the times the
    via-points were marked (nan for preset ones); solve_time_s (T,) controller time per step. Lengths in m.
    """

    params: TeleopParams
    t_s: Array
    command_m: Array
    target_m: Array
    tip_m: Array
    q: Array
    tip_error_m: Array
    trocar_error_m: Array
    sphere_clearance_m: Array
    via_distances_m: Array
    via_points_m: Array
    marks_t_s: Array
    solve_time_s: Array
    input_name: str = ""

    @property
    def n_steps(self) -> int:
        """Number of logged control steps T."""
        return int(self.t_s.size)

    def chamber_pressures(self) -> Array:
        """Static chamber pressures p / p_max holding the logged link shapes (no gravity): (T, K, 3)."""
        u = pressures_from_q(arm_params(self.params), self.q[:, 6:])
        return u.reshape(self.n_steps, self.params.n_links, 3)

    def summary(self) -> dict[str, Any]:
        """Headline figures (JSON-ready)."""
        u = self.chamber_pressures()
        vd = self.via_distances_m
        bound = np.isfinite(vd)
        via_max = [float(np.max(vd[bound[:, k], k])) if bound[:, k].any() else None for k in range(vd.shape[1])]
        return {
            "steps": self.n_steps,
            "duration_s": float(self.t_s[-1]) if self.n_steps else 0.0,
            "tip_error_m": {"mean": float(np.mean(self.tip_error_m)), "max": float(np.max(self.tip_error_m))},
            "trocar_error_m_max": float(np.max(self.trocar_error_m)),
            "sphere_clearance_m_min": float(np.min(self.sphere_clearance_m)),
            "via_points": len(self.via_points_m),
            "via_distance_m_max": via_max,
            "solve_time_ms": {
                "mean": 1e3 * float(np.mean(self.solve_time_s)),
                "p95": 1e3 * float(np.percentile(self.solve_time_s, 95)),
            },
            "rate_hz": float(1.0 / max(np.mean(self.solve_time_s), 1e-9)),
            "chamber_pressure_fraction": {"min": float(u.min()), "max": float(u.max())},
        }

    def summary_line(self) -> str:
        """One line of the headline figures, in mm and Hz."""
        s = self.summary()
        via = ", ".join("-" if d is None else f"{1e3 * d:.2f}" for d in s["via_distance_m_max"]) or "none"
        clear = s["sphere_clearance_m_min"]
        clear_txt = "no sphere" if not math.isfinite(clear) else f"{1e3 * clear:.1f} mm"
        return (
            f"{s['steps']} steps over {s['duration_s']:.2f} s; tip error mean {1e3 * s['tip_error_m']['mean']:.3f} "
            f"max {1e3 * s['tip_error_m']['max']:.3f} mm; trocar error max {1e3 * s['trocar_error_m_max']:.4f} mm; "
            f"sphere clearance min {clear_txt}; {s['via_points']} via-point(s), body distance max [{via}] mm; "
            f"chamber pressures [{s['chamber_pressure_fraction']['min']:.2f}, "
            f"{s['chamber_pressure_fraction']['max']:.2f}] p_max; "
            f"controller {s['solve_time_ms']['mean']:.2f} ms/step ({s['rate_hz']:.0f} Hz)"
        )


def _wanted(cmd: TipCommand, target: Array, dt: float) -> Array:
    """The tip position the command asks for (3,) [m]: absolute, integrated velocity, or hold."""
    if cmd.position_m is not None:
        return np.asarray(cmd.position_m, dtype=float)
    if cmd.velocity_m_per_s is not None:
        return target + dt * np.asarray(cmd.velocity_m_per_s, dtype=float)
    return target


def _limited(wanted: Array, target: Array, tip_now: Array, params: TeleopParams) -> Array:
    """The next target (3,) [m]: at most the speed limit from the last one, and no wind-up (the target
    stays within a leash of the actual tip)."""
    move = wanted - target
    cap = params.max_tip_speed_m_per_s * params.dt_s
    norm = float(np.linalg.norm(move))
    target = target + (move * (cap / norm) if norm > cap else move)
    leash = LEASH_LINKS * params.rest_length_m
    off = target - tip_now
    if np.linalg.norm(off) > leash:
        target = tip_now + off * (leash / np.linalg.norm(off))
    return target


class _Rows:
    """The per-step columns of a session log while it runs."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.command: list[Array] = []
        self.steps: list[StepInfo] = []

    def add(self, t: float, command: Array, info: StepInfo) -> None:
        self.t.append(t)
        self.command.append(command)
        self.steps.append(info)

    def log(self, controller: TeleopController, marks_t: list[float], input_name: str) -> SessionLog:
        n = len(self.t)
        V = len(controller.via_points)
        vd = np.full((n, V), np.nan)
        for i, info in enumerate(self.steps):  # columns of via-points dropped later (unmark) are left out
            row = info.via_distances_m
            vd[i, : min(row.size, V)] = row[:V]

        def column(name: str) -> Array:
            return np.asarray([getattr(info, name) for info in self.steps])

        return SessionLog(
            params=controller.params, t_s=np.asarray(self.t), command_m=np.asarray(self.command),
            target_m=column("target_m"), tip_m=column("tip_m"), q=column("q"), tip_error_m=column("tip_error_m"),
            trocar_error_m=column("trocar_error_m"), sphere_clearance_m=column("sphere_clearance_m"),
            via_distances_m=vd, via_points_m=np.asarray(controller.via_points).reshape(-1, 3),
            marks_t_s=np.asarray(marks_t, dtype=float), solve_time_s=column("solve_time_s"),
            input_name=input_name,
        )  # fmt: skip


def run_session(
    controller: TeleopController,
    source: TipInput,
    *,
    duration_s: float | None,
    on_step: Callable[[float, StepInfo], bool] | None = None,
    realtime: bool = False,
    input_name: str = "",
) -> SessionLog:
    """Poll ``source`` and step ``controller`` at the control rate for ``duration_s`` [s] (None: until
    the source quits or ``on_step`` returns False). ``realtime`` paces the loop to the wall clock (the
    interactive modes); headless runs go as fast as they can. Returns the log."""
    p = controller.params
    dt = p.dt_s
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s: must be > 0 or None, got {duration_s!r}")
    n_max = None if duration_s is None else int(round(duration_s / dt)) + 1
    marks_t: list[float] = [math.nan] * len(controller.via_points)
    rows = _Rows()
    source.start(controller.tip_m)
    target = controller.tip_m
    wall0 = time.perf_counter()
    n = 0
    while n_max is None or n < n_max:
        t = n * dt
        cmd: TipCommand = source.poll(t)
        if cmd.quit:
            break
        wanted = _wanted(cmd, target, dt)
        target = _limited(wanted, target, controller.tip_m, p)
        if cmd.unmark and controller.unmark() is not None:
            marks_t.pop()
        if cmd.mark:
            controller.mark()
            marks_t.append(t)
        info = controller.step(target)
        target = info.target_m  # the fixture may have moved it
        rows.add(t, wanted, info)
        n += 1
        if on_step is not None and on_step(t, info) is False:
            break
        if realtime:
            lag = wall0 + n * dt - time.perf_counter()
            if lag > 0:
                time.sleep(lag)
    if n == 0:
        raise ValueError("the session ended before its first step (the input quit at once)")
    return rows.log(controller, marks_t, input_name)


def default_script(tip0_m: ArrayLike, *, duration_s: float = 5.0, task: Task | None = None) -> ScriptedInput:
    """The scripted surgeon of ``--input scripted``: approach, mark a via-point, a back-and-forth cut,
    withdraw. With a task that has a ``cut`` polyline (the whole cutting motion, as in
    ``experiments/tasks/midpoint.json``): approach from ``tip0_m`` to its first point in 30% of the time
    (the half-way point is marked as a via-point), then the polyline at constant speed. Otherwise a
    generic path relative to the start tip ``tip0_m``: forward and sideways to A (marked at 30% of the
    time), on in about the same heading to B (the body follows through A), cut B <-> C twice (1.5 cm
    across), withdraw 1 cm. At the default 5 s the tip speed stays below 5 cm/s, and the shapes stay
    within what the pneumatic chambers can produce (``--physics`` tracks them to ~0.6 mm mean tip error).
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s: must be > 0, got {duration_s!r}")
    tip0 = np.asarray(tip0_m, dtype=float)
    D = float(duration_s)
    if task is not None and task.cut_m is not None:
        cut = np.asarray(task.cut_m, dtype=float)
        seg = np.linalg.norm(np.diff(cut, axis=0), axis=1)
        frac = np.concatenate([[0.0], np.cumsum(seg)]) / max(float(seg.sum()), 1e-12)
        times = np.concatenate([[0.0], 0.3 * D + 0.7 * D * frac])
        times[1:] += np.arange(cut.shape[0]) * 1e-9  # strictly increasing even for repeated vertices
        return ScriptedInput(times, np.concatenate([tip0[None], cut]), mark_times_s=[0.15 * D])
    A = tip0 + np.array([0.02, 0.0, 0.02])
    B = A + np.array([0.02, 0.0, 0.015])
    C = B + np.array([0.0, 0.015, 0.0])
    W = C + np.array([-0.005, 0.0, -0.008])
    times = np.array([0.0, 0.3, 0.5, 0.6, 0.7, 0.8, 1.0]) * D
    return ScriptedInput(times, np.stack([tip0, A, B, C, B, C, W]), mark_times_s=[0.3 * D])
