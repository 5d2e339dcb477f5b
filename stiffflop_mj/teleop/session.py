"""The teleoperation loop: poll the input, limit the tip command, step the controller, log every step.

``run_session`` is headless (input -> controller -> ``SessionLog``); the live viewers
(``stiffflop_mj.teleop.viewers``, ``stiffflop_mj.teleop.web``) run the same loop paced to the wall clock.
With a ``SessionView`` (the surgical scene) every step also poses the arm in the scene and advances the
soft organs, and the log keeps the arm-organ contact forces. A session stopped by Ctrl-C (or a SIGTERM
turned into ``KeyboardInterrupt``) returns the log of the steps it ran. The tip command is
rate-limited to ``max_tip_speed_m_per_s`` and kept within 0.2 L0 of the actual tip (no wind-up when the
arm cannot follow). ``default_script`` is the scripted surgeon of ``stiffflop teleop --input scripted``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.physics.control import pressures_from_q
from stiffflop_mj.teleop.controller import StepInfo, TeleopController, arm_params
from stiffflop_mj.teleop.inputs import ScriptedInput, TipCommand, TipInput
from stiffflop_mj.teleop.params import TeleopParams

if TYPE_CHECKING:
    from stiffflop_mj.teleop.scene import SessionView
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
    via-points were marked (nan for preset ones); solve_time_s (T,) controller time per step;
    body_sphere_distance_m (T,) from the body's surface to the sphere's; organ_names (n,) and
    organ_force_n (T, n) the arm-organ contact forces [N] (n = 0 without a scene); commands: the input's
    applied commands (time [s], action, sequence number); ended_by: "duration", "quit", "viewer" (the
    front end closed), "page closed" (the console page) or "interrupt" (Ctrl-C, SIGTERM); wall_s: the
    wall-clock time of a session paced to it (None: headless). Lengths in m.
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
    body_sphere_distance_m: Array
    organ_names: tuple[str, ...] = ()
    organ_force_n: Array = field(default_factory=lambda: np.zeros((0, 0)))
    commands: tuple[tuple[float, str, int | None], ...] = ()
    ended_by: str = "duration"
    input_name: str = ""
    wall_s: float | None = None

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
            "body_sphere_distance_m_min": float(np.min(self.body_sphere_distance_m)),
            "organ_force_n_max": {n: float(np.max(self.organ_force_n[:, k])) for k, n in enumerate(self.organ_names)},
            "commands": len(self.commands),
            "ended_by": self.ended_by,
            "via_points": len(self.via_points_m),
            "via_distance_m_max": via_max,
            "solve_time_ms": {
                "mean": 1e3 * float(np.mean(self.solve_time_s)),
                "p95": 1e3 * float(np.percentile(self.solve_time_s, 95)),
            },
            "rate_hz": float(1.0 / max(np.mean(self.solve_time_s), 1e-9)),
            "chamber_pressure_fraction": {"min": float(u.min()), "max": float(u.max())},
            # steps whose shapes need a pressure outside [0, p_max]: the tip task won over the chambers' range
            "steps_beyond_chamber_range": int(np.sum(np.any((u < 0.0) | (u > 1.0), axis=(1, 2)))),
            "wall_s": self.wall_s,
            "wall_rate_hz": None if not self.wall_s else self.n_steps / self.wall_s,
        }

    def summary_line(self) -> str:
        """One line of the headline figures, in mm and Hz."""
        s = self.summary()
        via = ", ".join("-" if d is None else f"{1e3 * d:.2f}" for d in s["via_distance_m_max"]) or "none"
        clear = s["sphere_clearance_m_min"]
        body = s["body_sphere_distance_m_min"]
        clear_txt = "no sphere" if not math.isfinite(clear) else f"{1e3 * clear:.1f} mm (surface {1e3 * body:.1f} mm)"
        forces = ", ".join(f"{n.removeprefix('organ_')} {f:.2f} N" for n, f in s["organ_force_n_max"].items())
        return (
            f"{s['steps']} steps over {s['duration_s']:.2f} s; tip error mean {1e3 * s['tip_error_m']['mean']:.3f} "
            f"max {1e3 * s['tip_error_m']['max']:.3f} mm; trocar error max {1e3 * s['trocar_error_m_max']:.4f} mm; "
            f"sphere clearance min {clear_txt}; {s['via_points']} via-point(s), body distance max [{via}] mm; "
            f"chamber pressures [{s['chamber_pressure_fraction']['min']:.2f}, "
            f"{s['chamber_pressure_fraction']['max']:.2f}] p_max"
            + (f" (beyond [0, 1] in {s['steps_beyond_chamber_range']} steps: shapes the chambers cannot hold)"
               if s["steps_beyond_chamber_range"] else "")
            + "; "
            f"controller {s['solve_time_ms']['mean']:.2f} ms/step ({s['rate_hz']:.0f} Hz)"
            + (f"; organ contact max {forces}" if forces else "")
            + ("" if s["wall_rate_hz"] is None
               else f"; paced to the wall clock: {s['wall_rate_hz']:.0f} of {self.params.control_rate_hz:.0f} Hz")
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
    """The per-step rows of a session log while it runs (one append per step: a Ctrl-C between steps
    leaves them whole)."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, Array, StepInfo, list[float]]] = []

    def add(self, t: float, command: Array, info: StepInfo, forces: dict[str, float]) -> None:
        self.rows.append((t, command, info, list(forces.values())))

    def log(self, controller: TeleopController, marks_t: list[float], input_name: str, *,
            organs: tuple[str, ...], commands: tuple[tuple[float, str, int | None], ...],
            ended_by: str) -> SessionLog:  # fmt: skip
        n = len(self.rows)
        steps = [r[2] for r in self.rows]
        V = len(controller.via_points)
        vd = np.full((n, V), np.nan)
        for i, info in enumerate(steps):  # columns of via-points dropped later (unmark) are left out
            row = info.via_distances_m
            vd[i, : min(row.size, V)] = row[:V]

        def column(name: str) -> Array:
            return np.asarray([getattr(info, name) for info in steps])

        return SessionLog(
            params=controller.params, t_s=np.asarray([r[0] for r in self.rows]),
            command_m=np.asarray([r[1] for r in self.rows]),
            target_m=column("target_m"), tip_m=column("tip_m"), q=column("q"), tip_error_m=column("tip_error_m"),
            trocar_error_m=column("trocar_error_m"), sphere_clearance_m=column("sphere_clearance_m"),
            via_distances_m=vd, via_points_m=np.asarray(controller.via_points).reshape(-1, 3),
            marks_t_s=np.asarray(marks_t, dtype=float), solve_time_s=column("solve_time_s"),
            body_sphere_distance_m=column("body_sphere_distance_m"), organ_names=organs,
            organ_force_n=np.asarray([r[3] for r in self.rows], dtype=float).reshape(n, len(organs)), commands=commands,
            ended_by=ended_by, input_name=input_name,
        )  # fmt: skip


def run_session(
    controller: TeleopController,
    source: TipInput,
    *,
    duration_s: float | None,
    on_step: Callable[[float, StepInfo], bool] | None = None,
    realtime: bool = False,
    input_name: str = "",
    view: SessionView | None = None,
) -> SessionLog:
    """Poll ``source`` and step ``controller`` at the control rate for ``duration_s`` [s] (None: until
    the source quits, ``on_step`` returns False or Ctrl-C). ``realtime`` paces the loop to the wall clock
    (the interactive modes); headless runs go as fast as they can. ``view``: the surgical scene, posed
    and its organs advanced every step (before ``on_step``). Returns the log."""
    p = controller.params
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s: must be > 0 or None, got {duration_s!r}")
    n_max = None if duration_s is None else int(round(duration_s / p.dt_s)) + 1
    marks_t: list[float] = [math.nan] * len(controller.via_points)
    rows = _Rows()
    source.start(controller.tip_m)
    loop = _Loop(controller, source, rows, marks_t, view)
    ended_by = "duration"
    wall0 = time.perf_counter()
    try:
        while n_max is None or loop.n < n_max:
            info = loop.step()
            if info is None:
                ended_by = "quit"
                break
            if on_step is not None and on_step(loop.n * p.dt_s - p.dt_s, info) is False:
                ended_by = "viewer"
                break
            if realtime:
                lag = wall0 + loop.n * p.dt_s - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
    except KeyboardInterrupt:
        ended_by = "interrupt"
    if loop.n == 0:
        raise ValueError("the session ended before its first step (the input quit at once)")
    commands = tuple(getattr(source, "applied", ()))
    organs = () if view is None else view.organs
    log = rows.log(controller, marks_t, input_name, organs=organs, commands=commands, ended_by=ended_by)
    return dataclasses.replace(log, wall_s=time.perf_counter() - wall0) if realtime else log


class _Loop:
    """One control step of a session: poll, limit, mark, solve, pose the scene, log."""

    def __init__(self, controller: TeleopController, source: TipInput, rows: _Rows, marks_t: list[float],
                 view: SessionView | None) -> None:  # fmt: skip
        self.controller, self.source, self.rows, self.marks_t, self.view = controller, source, rows, marks_t, view
        self.target = controller.tip_m
        self.n = 0
        # backbone samples about 1 cm apart at the rest length, for the scene's organ proximity test (with
        # the spacing at the links' longest)
        K, L0 = controller.arm.n_links, controller.params.rest_length_m
        per_link = max(2, math.ceil(L0 / 0.01))
        self._body_s = np.linspace(0.0, K, K * per_link + 1)
        self._spacing_m = (1.0 + controller.params.max_elongation) * L0 / per_link

    def step(self) -> StepInfo | None:
        """The next step (None: the input quit)."""
        c, p = self.controller, self.controller.params
        t = self.n * p.dt_s
        cmd: TipCommand = self.source.poll(t)
        if cmd.quit:
            return None
        wanted = _wanted(cmd, self.target, p.dt_s)
        self.target = _limited(wanted, self.target, c.tip_m, p)
        if cmd.unmark and c.unmark() is not None:
            self.marks_t.pop()
        if cmd.mark:
            c.mark()
            self.marks_t.append(t)
        info = c.step(self.target)
        self.target = info.target_m  # the fixture may have moved it
        forces: dict[str, float] = {}
        if self.view is not None:
            self.view.show(info.q, info.target_m, c.via_points, forward=False)
            forces = self.view.step_organs(p.dt_s, c.pose().points(self._body_s), self._spacing_m)
        self.rows.add(t, wanted, info, forces)
        self.n += 1
        return info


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
