"""The surgeon's console: a web page on localhost that drives a session from a browser (``--input web``).

The page shows the surgical scene (``SessionView``, camera ``console``) as JPEG frames rendered on the
server, a status line (tip, the body's distance to the proscribed sphere, the arm-organ contact forces,
via-points, applied commands) and one button per action; the keys are those of the desktop viewer:
Arrow Right / Left = +x / -x, Arrow Up / Down = +y / -y, Page Up / Down = +z / -z, Insert = mark the tip as
a via-point, Delete = drop the last one, Home = back to the start, End = end the session.

Every key or button press is a command with a sequence number. The page sends them one at a time, in
order, and resends one that was not acknowledged; the server queues each sequence number once
(``KeyboardInput.press``), so each press is applied exactly once however loaded the machine. Closing the
page (its ``pagehide`` beacon) ends the session like End or the quit button.

Routes: ``GET /`` the page, ``GET /frame.jpg`` the latest frame, ``GET /status`` the status (JSON, with
the number of the latest frame: the page loads a frame only when it changed),
``POST /command`` ``{"seq": n, "action": a}``, ``POST /closed``. The server binds 127.0.0.1 only.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import threading
from collections.abc import Callable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import mujoco
import numpy as np

from stiffflop_mj.teleop.controller import StepInfo, TeleopController
from stiffflop_mj.teleop.inputs import ACTIONS, KeyboardInput
from stiffflop_mj.teleop.page import CONSOLE_PAGE
from stiffflop_mj.teleop.scene import SessionView
from stiffflop_mj.teleop.session import SessionLog, run_session

__all__ = ["ConsoleServer", "FrameStream", "console_status", "run_web"]

FRAME_SIZE_PX = (640, 480)
FRAME_PERIOD_S = 0.25  # pause after each frame (software GL: a frame of this scene costs ~0.1 s of a core)
FIRST_PORT = 8080


def console_status(t_s: float, info: StepInfo, forces: dict[str, float], n_via: int, n_applied: int) -> dict[str, Any]:
    """The status of one step: its figures (tip in mm, sphere distance in mm, forces in N) and the line
    the page shows, made of the same rounded figures."""
    tip_mm = [round(1e3 * float(x), 1) for x in info.tip_m]
    dist = info.body_sphere_distance_m
    sphere_mm = round(1e3 * dist, 1) if math.isfinite(dist) else None
    forces_n = {name: round(float(f), 2) for name, f in forces.items()}
    parts = [f"t {t_s:.2f} s", "tip " + ", ".join(f"{x:.1f}" for x in tip_mm) + " mm",
             "sphere " + ("none" if sphere_mm is None else f"{sphere_mm:.1f} mm")]  # fmt: skip
    parts += [f"{name.removeprefix('organ_')} {f:.2f} N" for name, f in forces_n.items()]
    parts += [f"via-points {n_via}", f"commands {n_applied}"]
    return {"t_s": round(t_s, 6), "tip_mm": tip_mm, "sphere_mm": sphere_mm, "forces_n": forces_n,
            "via_points": n_via, "applied": n_applied, "line": " | ".join(parts)}  # fmt: skip


def _render_worker(model: mujoco.MjModel, conn: Any, size_px: tuple[int, int], camera: str) -> None:
    """The render process: (qpos, mocap_pos, mocap_quat, geom_rgba) in, JPEG bytes out, until None."""
    from PIL import Image

    os.nice(5)  # the control loop comes first
    os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's software GL: one core, not all of them
    w, h = size_px
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, h, w)
    option = mujoco.MjvOption()
    option.geomgroup[1] = 0  # the translucent abdominal wall and the trocar collar: not in the way
    try:
        while (state := conn.recv()) is not None:
            data.qpos[:], data.mocap_pos[:], data.mocap_quat[:], model.geom_rgba[:] = state
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera, scene_option=option)
            buf = io.BytesIO()
            Image.fromarray(renderer.render()).save(buf, format="JPEG", quality=80)
            conn.send(buf.getvalue())
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        renderer.close()


class FrameStream:
    """The latest published state of ``view`` as a JPEG (``frame()``), at most about every
    ``FRAME_PERIOD_S`` and only when something moved, rendered by a separate, niced process (software GL
    would hold this one's interpreter lock for the ~0.1 s of a frame and stall the control loop).
    ``publish()`` (control thread) copies the state."""

    def __init__(self, view: SessionView, *, size_px: tuple[int, int] = FRAME_SIZE_PX, camera: str = "console") -> None:
        import multiprocessing

        self.view = view
        self._lock = threading.Lock()
        self._state: tuple[np.ndarray, ...] | None = None
        self._published: tuple[np.ndarray, ...] | None = None
        self._jpeg = b""
        self.count = 0  # frames rendered so far (the page loads a frame when this changes)
        self._stop = threading.Event()
        self._fresh = threading.Event()
        if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
            os.environ["MUJOCO_GL"] = "egl"  # the render process (which inherits it) has no display to use
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_render_worker, args=(view.model, child, size_px, camera),
                                    name="teleop-render", daemon=True)  # fmt: skip
        self._process.start()
        child.close()
        self.publish()
        self._thread = threading.Thread(target=self._run, name="teleop-frames", daemon=True)
        self._thread.start()

    def publish(self) -> None:
        """Copy the view's current state for the next frame (unless nothing moved since the last one)."""
        d, m = self.view.data, self.view.model
        state = (d.qpos.copy(), d.mocap_pos.copy(), d.mocap_quat.copy(), m.geom_rgba.copy())
        last = self._published
        if last is not None and all(np.allclose(a, b, rtol=0.0, atol=1e-6) for a, b in zip(state, last, strict=True)):
            return
        self._published = state
        with self._lock:
            self._state = state
        self._fresh.set()

    def frame(self) -> bytes:
        """The latest frame (JPEG bytes; empty before the first)."""
        return self._jpeg

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._fresh.wait(FRAME_PERIOD_S)
                self._fresh.clear()
                with self._lock:
                    state, self._state = self._state, None
                if state is None:  # nothing new since the last frame: no work
                    continue
                self._conn.send(state)
                self._jpeg = self._conn.recv()
                self.count += 1
                self._stop.wait(FRAME_PERIOD_S)
        except (EOFError, OSError):  # the render process is gone: no more frames
            pass

    def close(self) -> None:
        self._stop.set()
        self._fresh.set()
        self._thread.join(timeout=5.0)
        try:
            self._conn.send(None)
        except OSError:
            pass
        self._process.join(timeout=5.0)
        if self._process.is_alive():
            self._process.terminate()
        self._conn.close()


class ConsoleServer:
    """The console's HTTP server on 127.0.0.1 (a thread). ``port`` 0: the first free port >= 8080.
    Commands go to ``source.press(action, seq)``, each sequence number once; ``status()`` -> JSON dict."""

    def __init__(self, source: KeyboardInput, status: Callable[[], dict[str, Any]],
                 frame: Callable[[], bytes], *, port: int = 0,
                 frame_count: Callable[[], int] = lambda: 0) -> None:  # fmt: skip
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ValueError(f"--http-port: expected 0..65535, got {port!r}")
        self.source, self.status, self.frame, self.frame_count = source, status, frame, frame_count
        self.last_seq = 0
        self.closed = threading.Event()
        self._lock = threading.Lock()
        self.page = CONSOLE_PAGE.encode()
        self._httpd = self._bind(port)
        self.port = int(self._httpd.server_address[1])
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="teleop-web", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    def _bind(self, port: int) -> ThreadingHTTPServer:
        handler = _handler(self)
        ports = [port] if port else list(range(FIRST_PORT, FIRST_PORT + 100))
        for p in ports:
            try:
                httpd = ThreadingHTTPServer(("127.0.0.1", p), handler)
            except OSError as err:
                last = err
                continue
            httpd.daemon_threads = True
            return httpd
        raise ValueError(f"--http-port: cannot listen on 127.0.0.1:{port or f'{FIRST_PORT}+'} ({last})")

    def command(self, seq: int, action: str) -> bool:
        """Queue ``action`` unless its sequence number was seen (a resend); True if queued."""
        if action not in ACTIONS:
            raise ValueError(f"unknown action {action!r}")
        with self._lock:
            if seq <= self.last_seq:
                return False
            self.last_seq = seq
            self.source.press(action, seq)
        return True

    def page_closed(self) -> None:
        """The page was closed: end the session."""
        self.closed.set()
        self.source.press("quit")

    def close(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=5.0)


def _handler(server: ConsoleServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
            pass

        def _send(self, body: bytes, kind: str, code: int = HTTPStatus.OK) -> None:
            self.send_response(code)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, value: Any, code: int = HTTPStatus.OK) -> None:
            self._send(json.dumps(value).encode(), "application/json", code)

        def do_GET(self) -> None:  # noqa: N802 - the base class's name
            path = self.path.split("?", 1)[0]
            if path in ("/", "/index.html"):
                self._send(server.page, "text/html; charset=utf-8")
            elif path == "/frame.jpg":
                self._send(server.frame(), "image/jpeg")
            elif path == "/status":
                self._json({**server.status(), "last_seq": server.last_seq, "frame": server.frame_count()})
            else:
                self._json({"error": f"no such page {path}"}, HTTPStatus.NOT_FOUND)

        def do_POST(self) -> None:  # noqa: N802 - the base class's name
            body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
            if self.path == "/closed":
                server.page_closed()
                self._json({"ok": True})
                return
            if self.path != "/command":
                self._json({"error": f"no such command path {self.path}"}, HTTPStatus.NOT_FOUND)
                return
            try:
                msg = json.loads(body or b"{}")
                queued = server.command(int(msg["seq"]), str(msg["action"]))
            except (ValueError, KeyError, TypeError) as err:
                self._json({"error": f"bad command {body[:80]!r}: {err}"}, HTTPStatus.BAD_REQUEST)
                return
            self._json({"ok": True, "seq": int(msg["seq"]), "queued": queued})

    return Handler


def run_web(
    controller: TeleopController, source: KeyboardInput, duration_s: float | None, http_port: int,
    view: SessionView, *, announce: Callable[[str], None] = print,
) -> SessionLog:  # fmt: skip
    """A session driven from the console page (see the module docstring), paced to the wall clock."""
    view.show(controller.q, controller.tip_m, controller.via_points)
    latest: dict[str, Any] = {"line": "starting", "applied": 0, "t_s": 0.0}
    frames = FrameStream(view)
    try:
        server = ConsoleServer(source, lambda: latest, frames.frame, port=http_port, frame_count=lambda: frames.count)
    except BaseException:
        frames.close()
        raise
    every = max(1, round(FRAME_PERIOD_S * controller.params.control_rate_hz / 2))
    count = [0]

    def on_step(t: float, info: StepInfo) -> bool:
        latest.update(console_status(t, info, view.last_forces, len(controller.via_points), len(source.applied)))
        count[0] += 1
        if count[0] % every == 0:
            frames.publish()
        return True

    announce(f"console: {server.url} (keys: arrows = x/y, Page Up/Down = z, Insert = mark, Delete = drop "
             f"the last mark, Home = back to the start, End = end; or the page's buttons)")  # fmt: skip
    try:
        log = run_session(controller, source, duration_s=duration_s, on_step=on_step, realtime=True,
                          input_name="web", view=view)  # fmt: skip
    finally:
        server.close()
        frames.close()
    if server.closed.is_set() and log.ended_by == "quit":
        log = dataclasses.replace(log, ended_by="page closed")
    return log
