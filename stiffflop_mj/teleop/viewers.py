"""The live front ends of a session: the MuJoCo passive viewer (keyboard) and MuJoCo Studio (web page).

Both run ``run_session`` paced to the wall clock and show the arm through ``SessionView``.
Keyboard (in the viewer window): arrows move the tip in x / y, Page Up / Page Down in z (``step_m`` per
press; keypad 4/6, 8/2, 9/3 too), Insert (or keypad Enter / 0) marks the tip position as a via-point,
Delete drops the last one, Home returns to the start, End (or closing the window) ends the session.
Studio: the same actions are buttons of the "STIFF-FLOP teleop" panel in the browser page.
"""

from __future__ import annotations

from stiffflop_mj.teleop.controller import StepInfo, TeleopController
from stiffflop_mj.teleop.inputs import KEY_HELP, KeyboardInput, studio_panel
from stiffflop_mj.teleop.scene import SessionView
from stiffflop_mj.teleop.session import SessionLog, run_session

__all__ = ["run_keyboard", "run_studio", "viewer_status"]

_HELP_KEYS = "\n".join(("Right/Left  Up/Down  PgUp/PgDn", "Insert", "Delete", "Home", "End"))
_HELP_WHAT = "\n".join(("tip x / y / z", "mark via-point", "drop last via-point", "back to start", "quit"))


def viewer_status(controller: TeleopController, info: StepInfo | None, forces: dict[str, float] | None = None) -> str:
    """One status line of the last step (mm, N), as the viewers show it."""
    if info is None:
        return "starting"
    organs = "".join(f" | {name.removeprefix('organ_')} {f:.2f} N" for name, f in (forces or {}).items())
    return (
        f"tip error {1e3 * info.tip_error_m:.2f} mm | trocar {1e3 * info.trocar_error_m:.3f} mm | "
        f"sphere {1e3 * info.body_sphere_distance_m:.1f} mm{organs} | via-points {len(controller.via_points)}"
    )


def run_keyboard(controller: TeleopController, source: KeyboardInput, duration_s: float | None,
                 view: SessionView | None = None) -> SessionLog:  # fmt: skip
    """A session in the MuJoCo passive viewer (needs a display) showing ``view`` (default: the surgical
    scene of the session's params); keys -> ``source.key_callback``."""
    try:
        import mujoco.viewer
    except Exception as err:  # noqa: BLE001 - missing GLFW and the like: one clean message
        raise ValueError(f"--input keyboard: cannot load the MuJoCo viewer ({err})") from None

    view = SessionView(controller.params) if view is None else view
    view.show(controller.q, controller.tip_m, controller.via_points)
    print(KEY_HELP)
    p = controller.params
    with mujoco.viewer.launch_passive(
        view.model, view.data, key_callback=source.key_callback, show_left_ui=False, show_right_ui=False
    ) as viewer:
        with viewer.lock():  # the console camera's view: the trocar, the arm and the task
            viewer.cam.lookat[:], viewer.cam.distance, viewer.cam.azimuth, viewer.cam.elevation = view.free_camera()

        def on_step(t: float, info: StepInfo) -> bool:
            if not viewer.is_running():
                return False
            if round(t * p.control_rate_hz) % 10 == 0:
                status = viewer_status(controller, info, view.last_forces).replace(" | ", "\n")
                viewer.set_texts([
                    (None, mujoco.mjtGridPos.mjGRID_BOTTOMLEFT, _HELP_KEYS, _HELP_WHAT),
                    (None, mujoco.mjtGridPos.mjGRID_TOPRIGHT, f"t = {t:.1f} s", status),
                ])  # fmt: skip
            viewer.sync()
            return True

        return run_session(controller, source, duration_s=duration_s, on_step=on_step, realtime=True,
                           input_name="keyboard", view=view)  # fmt: skip


def run_studio(
    controller: TeleopController, source: KeyboardInput, duration_s: float | None, http_port: int,
    view: SessionView | None = None,
) -> SessionLog:
    """A session in MuJoCo Studio's web viewer (headless: serves a page) with a button panel, showing
    ``view`` (default: the surgical scene of the session's params)."""
    try:
        from mujoco.studio import launch_web, viewer_protocol
    except Exception as err:  # noqa: BLE001 - an install without mujoco-studio
        raise ValueError(f"--input studio: MuJoCo Studio is not available ({err})") from None

    view = SessionView(controller.params) if view is None else view
    view.show(controller.q, controller.tip_m, controller.via_points)
    last: list[StepInfo | None] = [None]
    config = viewer_protocol.ViewerConfig(gfx="web", http_port=int(http_port), title="STIFF-FLOP teleop")
    handle = launch_web.launch(
        config, plugins=[studio_panel(source, status=lambda: viewer_status(controller, last[0], view.last_forces),
                              camera=view.free_camera())]
    )
    print("open the URL above in a browser; use the 'STIFF-FLOP teleop' panel buttons (" + KEY_HELP + ")")
    rate = controller.params.control_rate_hz
    every = max(1, round(rate / 30.0))
    try:

        def on_step(t: float, info: StepInfo) -> bool:
            last[0] = info
            if not handle.is_running():
                return False
            if round(t * rate) % every == 0:
                handle.sync(view.model, view.data)
            return True

        return run_session(controller, source, duration_s=duration_s, on_step=on_step, realtime=True,
                           input_name="studio", view=view)  # fmt: skip
    finally:
        handle.close()
