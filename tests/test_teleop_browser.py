"""The surgeon's console in a real browser: `stiffflop teleop --input web` driven by Playwright on Chromium.

The page is loaded in headless Chromium (Debian's ``chromium``), keys are pressed and buttons clicked at
0.2 s intervals, and the recorded session (CSV and NAME.session.json) is checked against what was pressed:
every command applied once and in order, the tip moved by the expected steps, the via-points marked,
and the status line's figures equal to the recorded ones. Skipped, with the reason, where Chromium or
the Playwright package is missing. Also: the session ends and is written on SIGTERM and on closing the page.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stiffflop_mj.transfer import read_demo_csv

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]  # fmt: skip
STEP_M = 0.003
PRESS_INTERVAL_S = 0.2
URL_RE = re.compile(r"console: (http://127\.0\.0\.1:\d+/)")


def _playwright():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("the Playwright package is not installed (pip install -e '.[test]')")
    if CHROMIUM is None:
        pytest.skip("no Chromium on this machine (apt-get install chromium)")
    return sync_playwright


def _free_port() -> int:
    """A port the system has free now (other tests scan upwards from 8080)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(record: Path, *extra: str) -> tuple[subprocess.Popen[str], str]:
    """``stiffflop teleop --input web`` in a subprocess; returns it and the console URL it printed."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "stiffflop_mj.cli", "teleop", "--input", "web", "--http-port", str(_free_port()),
           "--record", str(record), *extra]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    deadline = time.monotonic() + 60.0
    assert proc.stdout is not None
    for line in proc.stdout:
        match = URL_RE.search(line)
        if match:
            return proc, match.group(1)
        if time.monotonic() > deadline:
            break
    proc.kill()
    pytest.fail(f"the console did not start: {proc.communicate()[0]}")


def _finish(proc: subprocess.Popen[str], timeout_s: float = 60.0) -> str:
    out, _ = proc.communicate(timeout=timeout_s)
    assert proc.returncode == 0, out
    return out


def _status(page) -> dict:  # type: ignore[no-untyped-def]
    return page.evaluate("async () => (await fetch('/status')).json()")


def _wait_applied(page, n: int, timeout_s: float = 60.0) -> dict:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = _status(page)
        if status["applied"] >= n:
            return status
        time.sleep(0.2)
    pytest.fail(f"only {status['applied']} of {n} commands applied in {timeout_s} s")


def _launch(p):  # type: ignore[no-untyped-def]
    """Chromium with the flags this machine needs (Playwright gives it a fresh, empty profile)."""
    return p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS)


# 20 keys: the six motion keys, Insert (mark) three times, Delete (drop the last mark) once, Home once
KEYS = (["ArrowRight"] * 3 + ["Insert"] + ["ArrowUp"] * 3 + ["PageUp"] * 2 + ["Insert", "Delete"]
        + ["ArrowLeft", "ArrowDown", "PageDown", "Home"]
        + ["ArrowRight"] * 2 + ["PageDown"] * 2 + ["Insert"])  # fmt: skip
# 20 buttons
BUTTONS = ["+y"] * 4 + ["-x"] * 3 + ["+z"] * 3 + ["mark"] + ["-y"] * 2 + ["unmark"] + ["+x"] * 4 + ["-z"] * 2
KEY_ACTION = {"ArrowRight": "+x", "ArrowLeft": "-x", "ArrowUp": "+y", "ArrowDown": "-y", "PageUp": "+z",
              "PageDown": "-z", "Insert": "mark", "Delete": "unmark", "Home": "home", "End": "quit"}  # fmt: skip
DIRS = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}


def _expected_offset(actions: list[str]) -> np.ndarray:
    """Where the presses put the tip target, from the start tip (m): an independent replay of the keys."""
    offset = np.zeros(3)
    for a in actions:
        if a in DIRS:
            offset += STEP_M * np.asarray(DIRS[a], dtype=float)
        elif a == "home":
            offset[:] = 0.0
    return offset


def test_console_keys_and_buttons_are_applied_in_order_and_recorded(tmp_path: Path) -> None:
    sync_playwright = _playwright()
    record = tmp_path / "session.csv"
    proc, url = _start(record)
    try:
        with sync_playwright() as p:
            browser = _launch(p)
            page = browser.new_page(viewport={"width": 1000, "height": 620})
            page.goto(url)
            page.wait_for_function("document.getElementById('scene').naturalWidth > 0", timeout=60_000)
            page.focus("body")
            start = _status(page)
            for key in KEYS:
                page.keyboard.press(key)
                time.sleep(PRESS_INTERVAL_S)
            for action in BUTTONS:
                page.click(f'button[data-action="{action}"]')
                time.sleep(PRESS_INTERVAL_S)
            status = _wait_applied(page, len(KEYS) + len(BUTTONS))
            time.sleep(1.5)  # the tip reaches the last target (3 mm at 5 cm/s), the page's status catches up
            shown = page.inner_text("#status")
            page.screenshot(path=str(tmp_path / "console.png"))
            page.keyboard.press("End")
            out = _finish(proc)
            browser.close()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "ended by quit" in out, out
    session = json.loads((tmp_path / "session.session.json").read_text())
    actions = [KEY_ACTION[k] for k in KEYS] + BUTTONS + ["quit"]
    applied = session["commands"]
    assert [c[1] for c in applied] == actions  # each press once, in order
    assert [c[2] for c in applied] == list(range(1, len(actions) + 1))
    assert all(b[0] >= a[0] for a, b in zip(applied, applied[1:], strict=False))
    demo = read_demo_csv(record)
    tip0 = np.array(start["tip_mm"]) * 1e-3
    moved = demo.positions[-1] - demo.positions[0]
    np.testing.assert_allclose(demo.positions[0], tip0, atol=1e-4)
    np.testing.assert_allclose(moved, _expected_offset(actions), atol=2e-4)
    # marks: keys mark, mark, unmark, mark; buttons mark, unmark -> 2 via-points
    assert len(session["via_points_m"]) == 2
    # the status line the page shows: its figures are the recorded session's at its time
    fig = _parse_status(shown)
    row = int(np.argmin(np.abs(np.asarray(session["t_s"]) - fig["t_s"])))
    assert session["t_s"][row] == pytest.approx(fig["t_s"], abs=0.0051)
    np.testing.assert_allclose(fig["tip_mm"], 1e3 * demo.positions[row], atol=0.051)
    assert fig["sphere_mm"] == pytest.approx(1e3 * session["body_sphere_distance_m"][row], abs=0.051)
    assert set(fig["forces_n"]) == {"liver", "balloon"}
    for organ, force in fig["forces_n"].items():
        assert force == pytest.approx(session["organ_force_n"][f"organ_{organ}"][row], abs=0.0051)
    assert fig["via_points"] == 2 and fig["commands"] == len(actions) - 1
    assert status["applied"] == len(actions) - 1


def _parse_status(line: str) -> dict:
    """The figures of the page's status line 't T s | tip X, Y, Z mm | sphere D mm | ORGAN F N | ...'."""
    parts = [p.strip() for p in line.split("|")]
    out: dict = {"forces_n": {}}
    for part in parts:
        words = part.split()
        if words[0] == "t":
            out["t_s"] = float(words[1])
        elif words[0] == "tip":
            out["tip_mm"] = [float(w.rstrip(",")) for w in words[1:4]]
        elif words[0] == "sphere":
            out["sphere_mm"] = float(words[1])
        elif words[0] == "via-points":
            out["via_points"] = int(words[1])
        elif words[0] == "commands":
            out["commands"] = int(words[1])
        elif words[-1] == "N":
            out["forces_n"][words[0]] = float(words[1])
    return out


def test_console_closing_the_page_or_sigterm_ends_and_writes_the_session(tmp_path: Path) -> None:
    sync_playwright = _playwright()
    record = tmp_path / "closed.csv"
    proc, url = _start(record)
    try:
        with sync_playwright() as p:
            browser = _launch(p)
            page = browser.new_page()
            page.goto(url)
            page.wait_for_function("document.getElementById('status').textContent.startsWith('t ')", timeout=60_000)
            page.keyboard.press("PageDown")
            _wait_applied(page, 1)
            page.close(run_before_unload=True)
            out = _finish(proc)
            browser.close()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "ended by page closed" in out, out
    assert read_demo_csv(record).positions.shape[1] == 3
    # SIGTERM (no browser needed)
    record = tmp_path / "term.csv"
    proc, _ = _start(record)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    out = _finish(proc)
    assert "ended by interrupt" in out, out
    assert json.loads((tmp_path / "term.session.json").read_text())["ended_by"] == "interrupt"
