"""Input sources of ``stiffflop teleop``: what the surgeon asks of the tip, polled once per control step.

A source implements the small ``TipInput`` protocol: ``start(tip_m)`` once with the arm's tip position
at the start of the session, then ``poll(t_s) -> TipCommand`` every control step. A command carries an
absolute tip target (``position_m``) or a tip velocity (``velocity_m_per_s``), or neither (hold), plus
discrete actions: ``mark`` (the current tip position becomes a via-point for the body), ``unmark``
(drop the last via-point) and ``quit``.

Sources:

* ``ScriptedInput`` — a time-stamped tip path (linear interpolation) with mark times; tests use it.
* ``ReplayInput`` (``stiffflop_mj.teleop.recording``) — a recorded session played back, marks included.
* ``KeyboardInput`` — key presses: each press of a motion key moves the tip target by ``step_m``. Its
  ``key_callback`` plugs into ``mujoco.viewer.launch_passive(..., key_callback=...)`` (GLFW key codes,
  see ``KEYMAP``); ``press(action)`` is the same entry point for any other front end, e.g. the buttons of
  the MuJoCo Studio panel (``studio_panel``). Studio's web mode (``mujoco.studio.launch_web``) needs no
  display: it serves the viewer at http://localhost:PORT/ and streams the scene and the panel to the
  browser (the panel is built only while a browser is connected).

Lengths in meters, in the task frame (see ``stiffflop_mj.teleop.params``).
"""

from __future__ import annotations

import math
import queue
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = [
    "ACTIONS",
    "KEYMAP",
    "KEY_HELP",
    "KeyboardInput",
    "ScriptedInput",
    "TipCommand",
    "TipInput",
    "studio_panel",
]


@dataclass(frozen=True)
class TipCommand:
    """One poll's worth of input: at most one of position_m (3,) [m] / velocity_m_per_s (3,) [m/s]."""

    position_m: Array | None = None
    velocity_m_per_s: Array | None = None
    mark: bool = False
    unmark: bool = False
    quit: bool = False

    def __post_init__(self) -> None:
        if self.position_m is not None and self.velocity_m_per_s is not None:
            raise ValueError("TipCommand: give position_m or velocity_m_per_s, not both")
        for name in ("position_m", "velocity_m_per_s"):
            v = getattr(self, name)
            if v is None:
                continue
            a = np.array(v, dtype=float)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ValueError(f"TipCommand.{name}: expected 3 finite numbers, got {v!r}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)


@runtime_checkable
class TipInput(Protocol):
    """A source of tip commands."""

    def start(self, tip_m: Array) -> None:
        """Called once before the first poll with the tip position (3,) [m] at the start."""

    def poll(self, t_s: float) -> TipCommand:
        """The command for session time t_s [s] (non-decreasing from call to call)."""
        ...


# --------------------------------------------------------------------------------------------------
# Scripted paths
# --------------------------------------------------------------------------------------------------
class ScriptedInput:
    """A tip path: positions (N, 3) [m] at times (N,) [s] (strictly increasing), linearly interpolated
    and held after the end; ``mark_times_s``: a mark fires at the first poll at or after each time.
    ``relative=True`` adds the start tip position to every path point (a path given as offsets).
    ``quit_at_end``: a quit command once the path is over (ends the session)."""

    def __init__(
        self,
        times_s: ArrayLike,
        positions_m: ArrayLike,
        *,
        mark_times_s: ArrayLike = (),
        relative: bool = False,
        quit_at_end: bool = False,
    ) -> None:
        t = np.asarray(times_s, dtype=float)
        p = np.asarray(positions_m, dtype=float)
        if t.ndim != 1 or t.size < 2:
            raise ValueError(f"times_s: expected (N >= 2,) times, got shape {t.shape}")
        if p.shape != (t.size, 3):
            raise ValueError(f"positions_m: expected shape ({t.size}, 3), got {p.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError("times_s / positions_m: must be finite")
        if np.any(np.diff(t) <= 0):
            raise ValueError("times_s: must be strictly increasing")
        marks = np.sort(np.asarray(mark_times_s, dtype=float).reshape(-1))
        if not np.all(np.isfinite(marks)):
            raise ValueError("mark_times_s: must be finite")
        self.times_s = t
        self.path_m = p
        self.mark_times_s = marks
        self.relative = relative
        self.quit_at_end = quit_at_end
        self._offset = np.zeros(3)
        self._next_mark = 0

    @property
    def duration_s(self) -> float:
        """Time of the last path sample [s]."""
        return float(self.times_s[-1])

    def start(self, tip_m: Array) -> None:
        self._offset = np.asarray(tip_m, dtype=float).copy() if self.relative else np.zeros(3)
        self._next_mark = 0

    def position(self, t_s: float) -> Array:
        """Commanded tip position at t_s (3,) [m] (after ``start``)."""
        return self._offset + np.array([np.interp(t_s, self.times_s, self.path_m[:, k]) for k in range(3)])

    def poll(self, t_s: float) -> TipCommand:
        mark = False
        while self._next_mark < self.mark_times_s.size and t_s >= self.mark_times_s[self._next_mark] - 1e-12:
            mark = True
            self._next_mark += 1
        return TipCommand(position_m=self.position(t_s), mark=mark, quit=self.quit_at_end and t_s > self.duration_s)


# --------------------------------------------------------------------------------------------------
# Keyboard (MuJoCo passive viewer) and buttons (MuJoCo Studio)
# --------------------------------------------------------------------------------------------------
ACTIONS = ("+x", "-x", "+y", "-y", "+z", "-z", "mark", "unmark", "home", "quit")
_DIRECTIONS = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}

# GLFW key codes -> actions. Chosen among the keys the MuJoCo viewer leaves alone (its letters toggle
# rendering flags): arrows, Page Up/Down, Insert/Delete, Home/End and the keypad.
KEYMAP: dict[int, str] = {
    262: "+x",  # Right
    263: "-x",  # Left
    265: "+y",  # Up
    264: "-y",  # Down
    266: "+z",  # Page Up
    267: "-z",  # Page Down
    326: "+x",  # KP 6
    324: "-x",  # KP 4
    328: "+y",  # KP 8
    322: "-y",  # KP 2
    329: "+z",  # KP 9
    323: "-z",  # KP 3
    260: "mark",  # Insert
    335: "mark",  # KP Enter
    320: "mark",  # KP 0
    261: "unmark",  # Delete
    330: "unmark",  # KP decimal
    268: "home",  # Home
    269: "quit",  # End
}

KEY_HELP = (
    "tip: arrows = x/y, Page Up/Down = z (keypad 4/6, 8/2, 9/3 too); Insert or keypad Enter/0 = mark "
    "via-point; Delete = remove last via-point; Home = back to the start; End = quit"
)


class KeyboardInput:
    """Discrete key presses -> an absolute tip target: each motion press moves it by ``step_m`` [m].

    A queue of commands, not a sampled state: every ``press`` / ``key_callback`` is applied exactly once,
    in order, at the next ``poll`` (the moves queued since the last poll together, up to and including
    the first mark / unmark / quit; the rest at the next polls).
    Thread-safe: presses may come from a viewer or web-server thread while the control loop polls. The
    target is ``start``-ed at the arm's tip; the controller's speed limit smooths the steps. ``applied``
    lists every command applied: (session time [s], action, sequence number or None).
    """

    def __init__(self, *, step_m: float = 0.003, keymap: dict[int, str] | None = None) -> None:
        if not (math.isfinite(step_m) and step_m > 0):
            raise ValueError(f"step_m: must be > 0, got {step_m!r}")
        self.step_m = float(step_m)
        self.keymap = dict(KEYMAP if keymap is None else keymap)
        bad = sorted(set(self.keymap.values()) - set(ACTIONS))
        if bad:
            raise ValueError(f"keymap: unknown action(s) {bad} (known: {', '.join(ACTIONS)})")
        self._events: queue.SimpleQueue[tuple[str, int | None]] = queue.SimpleQueue()
        self._home = np.zeros(3)
        self._target = np.zeros(3)
        self.applied: list[tuple[float, str, int | None]] = []

    def start(self, tip_m: Array) -> None:
        self._home = np.asarray(tip_m, dtype=float).copy()
        self._target = self._home.copy()

    def press(self, action: str, seq: int | None = None) -> None:
        """Queue an action (one of ACTIONS), optionally tagged with the front end's sequence number."""
        if action not in ACTIONS:
            raise ValueError(f"action: expected one of {', '.join(ACTIONS)}, got {action!r}")
        self._events.put((action, seq))

    def key_callback(self, keycode: int) -> None:
        """For ``mujoco.viewer.launch_passive(key_callback=...)``: GLFW key code -> action (others ignored)."""
        action = self.keymap.get(int(keycode))
        if action is not None:
            self._events.put((action, None))

    def poll(self, t_s: float) -> TipCommand:
        mark = unmark = quit_ = False
        while not (mark or unmark or quit_):  # at most one discrete action per poll: order kept
            try:
                action, seq = self._events.get_nowait()
            except queue.Empty:
                break
            self.applied.append((float(t_s), action, seq))
            if action in _DIRECTIONS:
                self._target = self._target + self.step_m * np.asarray(_DIRECTIONS[action], dtype=float)
            elif action == "home":
                self._target = self._home.copy()
            elif action == "mark":
                mark = True
            elif action == "unmark":
                unmark = True
            elif action == "quit":
                quit_ = True
        return TipCommand(position_m=self._target.copy(), mark=mark, unmark=unmark, quit=quit_)


_STUDIO_KEYS = (("RightArrow", "+x"), ("LeftArrow", "-x"), ("UpArrow", "+y"), ("DownArrow", "-y"),
                ("PageUp", "+z"), ("PageDown", "-z"), ("Insert", "mark"), ("Delete", "unmark"), ("Home", "home"),
                ("End", "quit"))  # fmt: skip


def studio_panel(source: KeyboardInput, *, status: Any = None, camera: Any = None) -> Any:
    """A MuJoCo Studio viewer plugin (``mujoco.studio.plugin.ViewerPlugin``) with one button per action
    of ``source`` and the keys of ``KEYMAP`` (arrows, Page Up/Down, Insert, Delete, Home, End: each press
    queued once, from Dear ImGui's input queue); ``status()`` (optional) returns a line of text shown in
    the panel; ``camera`` (optional: lookat (3,) [m], distance [m], azimuth, elevation [deg]) is the free
    camera set whenever a model is loaded. Pass it in ``plugins=[...]`` to ``mujoco.studio.launch_web.launch``."""
    from mujoco.studio import messages, plugin
    from mujoco.studio.dear_imgui import dear_imgui as imgui

    keys = [(getattr(imgui.Key, name), action) for name, action in _STUDIO_KEYS]

    def on_build_gui(self: Any, event: Any) -> None:
        model = getattr(self.viewer, "model", None)
        if camera is not None and model is not None and model is not getattr(self, "_framed", None):
            self._framed = model
            cam = self.viewer.camera
            cam.lookat[:], cam.distance, cam.azimuth, cam.elevation = camera
        for key, action in keys:
            if imgui.IsKeyPressed(key, False):
                source.press(action)
        if imgui.Begin("STIFF-FLOP teleop"):
            for row in (("-x", "+x"), ("-y", "+y"), ("-z", "+z"), ("mark", "unmark"), ("home", "quit")):
                for k, action in enumerate(row):
                    if k:
                        imgui.SameLine()
                    if imgui.Button(f"{action:^8}"):
                        source.press(action)
            if status is not None:
                imgui.TextUnformatted(str(status()))
        imgui.End()

    # the real annotation (this module's postponed annotations would hide the class from Studio)
    on_build_gui.__annotations__ = {"event": messages.BuildGuiEvent, "return": None}
    TeleopPanel = type("TeleopPanel", (plugin.ViewerPlugin,), {"on_build_gui": messages.handler(on_build_gui)})
    return TeleopPanel()
