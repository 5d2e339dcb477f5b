"""Physics benchmark: steps/s and real-time factor of the arm and the scene, batched rollouts on 1 and 2
threads, the cost and accuracy of ``control.execute`` (the per-step Python controller), and the physics
backend's rollouts (``physics.servo``: the controller inside the model, trials run by ``mujoco.rollout``)
against the bare stepping of their model.

    MUJOCO_GL=egl .venv/bin/python experiments/bench_physics.py [--quick] [--json OUT] [--against REV]

Single-thread figures are CPU time of this process (robust to other jobs sharing the machine); the rollout
thread comparison and the servo rollouts against bare stepping are wall time, measured interleaved
trial by trial in the same run. ``--json OUT`` writes the figures (``rollout_to_stepping_ratio``: a
physics learning rollout, ``PhysicsBackend.execute`` from request to body points, over the bare
``mj_step`` time of the same number of steps of its model).
``--against REV`` also runs the physics tip protocol (``stiffflop experiment tip``, 30 x 300 unless
``--protocol-runs``) on git revision REV, checked out as a temporary worktree and put first on
``PYTHONPATH``, and on this checkout, one after the other in the same shell (``tip_protocol_s``,
``tip_protocol_against_s``, ``tip_protocol_speedup``).
Targets (issue 3): arm K=3, N=10 >= 20x real time; full scene >= 5x; 2-thread batch >= 1.7x 1-thread.
Targets (issue 25): rollout_to_stepping_ratio <= 1.3; the tip protocol >= 3x faster than on the commit
before the controller moved into the model (``--against 7b4cf7b``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout

from stiffflop_mj.physics.arm_model import ArmParams, build_arm_spec
from stiffflop_mj.physics.control import ShapeController, execute, q_from_shape
from stiffflop_mj.physics.sim import Simulation


def _random_ctrl(model: mujoco.MjModel, rng: np.random.Generator, n: int) -> np.ndarray:
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    u = lo + (hi - lo) * rng.uniform(0.1, 0.9, model.nu)
    return np.tile(u, (n, 1))


def steps_per_second(model: mujoco.MjModel, seconds: float, rng: np.random.Generator) -> tuple[float, int]:
    """Single-thread steps per CPU second under random constant controls; and the warning count."""
    data = mujoco.MjData(model)
    if model.nkey:
        mujoco.mj_resetDataKeyframe(model, data, 0)
    data.ctrl[:] = _random_ctrl(model, rng, 1)[0]
    mujoco.mj_step(model, data, nstep=max(1, round(0.2 / model.opt.timestep)))
    n = max(1, round(seconds / model.opt.timestep))
    t0 = time.process_time()
    mujoco.mj_step(model, data, nstep=n)
    rate = n / (time.process_time() - t0)
    return rate, int(sum(w.number for w in data.warning))


_SCENE_STAGES = (
    ("collision", ("mjTIMER_POS_COLLISION",)),
    ("constraint make", ("mjTIMER_POS_MAKE", "mjTIMER_POS_PROJECT")),
    ("constraint solve", ("mjTIMER_CONSTRAINT",)),
    ("kinematics+inertia", ("mjTIMER_POS_KINEMATICS", "mjTIMER_POS_INERTIA")),
    ("velocity+actuation", ("mjTIMER_VELOCITY", "mjTIMER_ACTUATION")),
)


def scene_profile(model: mujoco.MjModel, seconds: float, rng: np.random.Generator) -> str:
    """Per-stage CPU time of mj_step (data.timer) under random constant controls, with mean ncon/nefc.

    "smooth acc + rest" is what the timers leave out: under the discrete integrator mostly the
    preconditioned CG solve of the smooth acceleration in the metric M + hD + h^2 K of the flex organs.
    """
    data = mujoco.MjData(model)
    if model.nkey:
        mujoco.mj_resetDataKeyframe(model, data, 0)
    data.ctrl[:] = _random_ctrl(model, rng, 1)[0]
    mujoco.mj_step(model, data, nstep=max(1, round(0.2 / model.opt.timestep)))
    for timer in data.timer:
        timer.duration, timer.number = 0.0, 0
    n = max(1, round(seconds / model.opt.timestep))
    ncon = nefc = 0
    for _ in range(n):
        mujoco.mj_step(model, data)
        ncon += data.ncon
        nefc += data.nefc
    def ms(*names: str) -> float:
        return sum(data.timer[getattr(mujoco.mjtTimer, name)].duration for name in names) * 1e3 / n
    step = ms("mjTIMER_STEP")
    parts = [(label, ms(*names)) for label, names in _SCENE_STAGES]
    parts.append(("smooth acc + rest", step - sum(v for _, v in parts)))
    text = ", ".join(f"{label} {v:.3f}" for label, v in parts)
    return f"  per step: {step:.3f} ms = {text} (ms); mean ncon {ncon / n:.1f}, nefc {nefc / n:.1f}"


def rollout_throughput(
    model: mujoco.MjModel, nthread: int, *, nbatch: int = 16, seconds: float = 1.0, rng: np.random.Generator
) -> float:
    """Steps per wall second of a batch of open-loop rollouts with mujoco.rollout on nthread threads."""
    nstep = max(1, round(seconds / model.opt.timestep))
    data = [mujoco.MjData(model) for _ in range(max(1, nthread))]
    d0 = mujoco.MjData(model)
    if model.nkey:
        mujoco.mj_resetDataKeyframe(model, d0, 0)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, d0, state0, spec)
    initial = np.tile(state0, (nbatch, 1))
    controls = np.stack([_random_ctrl(model, rng, nstep) for _ in range(nbatch)])
    with rollout.Rollout(nthread=nthread) as runner:
        runner.rollout(model, data, initial[:2], controls[:2, :10])  # warm up the pool
        t0 = time.perf_counter()
        runner.rollout(model, data, initial, controls)
        wall = time.perf_counter() - t0
    return nbatch * nstep / wall


def _trajectory(p: ArmParams, T: int, duration_s: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth random q(t) starting at rest (pressures moving inside [0.25, 0.75] p_max)."""
    t = np.linspace(0.0, duration_s, T)[:, None, None]
    K = p.n_segments
    mean, amp = rng.uniform(0.35, 0.65, (K, 3)), rng.uniform(-0.1, 0.1, (K, 3))
    freq = rng.uniform(0.2, 0.5, (K, 3))
    pressures = (mean + 2 * amp * np.sin(np.pi * freq * t) ** 2 - amp) * p.p_max_pa
    S = np.array([p.bend_stiffness_nm_per_rad] * 2 + [p.axial_stiffness_n_per_m])
    return q_from_shape(pressures @ p.chamber_matrix().T / S, p.rest_length_m)


def execute_cost(
    p: ArmParams, *, calls: int, control_dt_s: float, rng: np.random.Generator
) -> tuple[float, float, float, float, float]:
    """CPU seconds per execute() call (T = 100 over 4 s) and tip / backbone errors vs the analytic model
    [% of K L0]: (s/call, tip mean, tip max, backbone mean, backbone max)."""
    sim = Simulation(params=p)
    ctrl = ShapeController(sim)
    trajs = [_trajectory(p, 100, 4.0, rng) for _ in range(calls)]
    execute(sim, trajs[0], 4.0, controller=ctrl, control_dt_s=control_dt_s)  # warm-up
    tips, bbs = [], []
    t0 = time.process_time()
    outs = [execute(sim, q, 4.0, controller=ctrl, n_per_link=10, control_dt_s=control_dt_s) for q in trajs]
    per_call = (time.process_time() - t0) / calls
    for q, pts in zip(trajs, outs, strict=True):
        err = np.linalg.norm(pts - p.arm.backbone(q, 10), axis=-1) * 100 / p.arm_length_m
        tips.append(err[:, -1])
        bbs.append(err)
    tip, bb = np.concatenate(tips), np.concatenate(bbs)
    return per_call, float(tip.mean()), float(tip.max()), float(bb.mean()), float(bb.max())


def servo_vs_stepping(trajs: list[np.ndarray], duration_s: float) -> dict[str, float]:
    """Per trial (wall s, interleaved): bare ``mj_step`` of the backend's model for a rollout's steps
    (from the trial's start, constant set-points), the trial's time inside ``mujoco.rollout``, the whole
    ``PhysicsBackend.execute`` and the same request on the per-step Python controller."""
    from stiffflop_mj.kinematics.arm import ContinuumArm
    from stiffflop_mj.transfer.backends import PhysicsBackend

    arm = ContinuumArm()
    servo = PhysicsBackend(arm, duration_s=duration_s)
    python = PhysicsBackend(arm, duration_s=duration_s, servo_stiffness_ratio=0.0)
    servo.execute(trajs[0])  # warm-up: builds the models
    python.execute(trajs[0])
    runner = servo.rollouts
    model = runner.model
    steps = round(runner.settle_s / model.opt.timestep) + round(duration_s / model.opt.timestep) + 1
    data = mujoco.MjData(model)
    bare = inside = whole = old = 0.0
    for q in trajs:
        mujoco.mj_resetDataKeyframe(model, data, 0)
        data.ctrl[:9] = runner.controller.params.servo_gain_pa_per_m * 0.01 + 0.5e5
        mujoco.mj_forward(model, data)
        t0 = time.perf_counter()
        mujoco.mj_step(model, data, nstep=steps)
        bare += time.perf_counter() - t0
        before = runner.rollout_seconds
        t0 = time.perf_counter()
        servo.execute(q)
        whole += time.perf_counter() - t0
        inside += runner.rollout_seconds - before
        t0 = time.perf_counter()
        python.execute(q)
        old += time.perf_counter() - t0
    n = len(trajs)
    return {"steps_per_rollout": steps, "bare_stepping_s": bare / n, "rollout_call_s": inside / n,
            "rollout_s": whole / n, "python_controller_s": old / n,
            "rollout_to_stepping_ratio": whole / bare, "rollout_call_to_stepping_ratio": inside / bare,
            "python_controller_to_rollout_ratio": old / whole}  # fmt: skip


def servo_batch_threads(trajs: list[np.ndarray], duration_s: float) -> dict[str, float]:
    """Wall s per trial of ``PhysicsBackend.execute_many`` on 1 and 2 threads (the same bodies)."""
    from stiffflop_mj.kinematics.arm import ContinuumArm
    from stiffflop_mj.transfer.backends import PhysicsBackend

    out, bodies = {}, {}
    for nthread in (1, 2):
        backend = PhysicsBackend(ContinuumArm(), duration_s=duration_s, nthread=nthread)
        backend.execute_many(trajs[:2])
        t0 = time.perf_counter()
        bodies[nthread] = backend.execute_many(trajs)
        out[f"batch_{nthread}_thread_s_per_trial"] = (time.perf_counter() - t0) / len(trajs)
        backend.close()
    same = all(np.array_equal(a, b) for a, b in zip(bodies[1], bodies[2], strict=True))
    out["batch_threads_identical"] = float(same)
    return out


def servo_overhead_profile(trajs: list[np.ndarray], duration_s: float) -> dict[str, float]:
    """cProfile of ``PhysicsBackend.execute`` over ``trajs``: s per trial in all, inside ``mujoco.rollout``,
    in the set-points (``servo.servo_plan``: the motion's loads and the sag correction) and in the body
    points (``sim._sample``)."""
    import cProfile
    import pstats

    from stiffflop_mj.kinematics.arm import ContinuumArm
    from stiffflop_mj.transfer.backends import PhysicsBackend

    backend = PhysicsBackend(ContinuumArm(), duration_s=duration_s)
    backend.execute(trajs[0])  # warm-up: builds the model
    prof = cProfile.Profile()
    prof.enable()
    for q in trajs:
        backend.execute(q)
    prof.disable()
    stats = pstats.Stats(prof).stats  # {(file, line, name): (calls, primitive calls, own s, cumulative s, ...)}

    def per_trial(match: Callable[[str, str], bool]) -> float:
        return sum(v[3] for (file, _, name), v in stats.items() if match(file, name)) / len(trajs)

    return {"profile_total_s": sum(v[2] for v in stats.values()) / len(trajs),
            "profile_rollout_s": per_trial(lambda f, n: f == "~" and "_rollout.rollout" in n),
            "profile_servo_plan_s": per_trial(lambda f, n: n == "servo_plan" and f.endswith("servo.py")),
            "profile_sample_s": per_trial(lambda f, n: n == "_sample" and f.endswith("sim.py"))}  # fmt: skip

_RUN_CLI = "import sys; from stiffflop_mj.cli.main import main; sys.exit(main(sys.argv[1:]))"


def tip_protocol_against(rev: str, runs: int | None) -> dict[str, float | str]:
    """Wall s of ``stiffflop experiment tip`` (physics) on git revision ``rev`` (a temporary worktree first
    on ``PYTHONPATH``) and on this checkout, one after the other; prints each run's summary line."""
    root = Path(__file__).resolve().parent.parent
    extra = ["--runs", str(runs)] if runs else []
    with tempfile.TemporaryDirectory(prefix="bench_against_") as tmp:
        tree = Path(tmp) / "tree"
        made = subprocess.run(["git", "-C", str(root), "worktree", "add", "--detach", str(tree), rev],
                              capture_output=True, text=True)  # fmt: skip
        if made.returncode:
            raise SystemExit(f"--against {rev}: git worktree failed: {made.stderr.strip()}")
        try:
            walls = {}
            for label, path in ((rev, tree), ("this checkout", root)):
                cmd = [sys.executable, "-c", _RUN_CLI, "experiment", "tip", "--out", str(Path(tmp) / "out"),
                       "--overwrite", "--no-video", "--no-progress", *extra]  # fmt: skip
                env = {**os.environ, "PYTHONPATH": str(path)}
                t0 = time.perf_counter()
                done = subprocess.run(cmd, env=env, cwd=tmp, capture_output=True, text=True)
                walls[label] = time.perf_counter() - t0
                lines = (done.stdout.strip() or done.stderr.strip() or "(no output)").splitlines()
                if done.returncode:
                    raise SystemExit(f"tip protocol on {label} failed: {lines[-1]}")
                print(f"{label}: {lines[-1]} (wall {walls[label]:.0f} s)")
        finally:
            subprocess.run(["git", "-C", str(root), "worktree", "remove", "--force", str(tree)], capture_output=True)
    before, now = walls[rev], walls["this checkout"]
    print(f"tip protocol: {now:.0f} s against {before:.0f} s on {rev}: {before / now:.2f}x faster (target >= 3x)")
    return {"tip_protocol_s": now, "tip_protocol_against_s": before, "tip_protocol_speedup": before / now,
            "tip_protocol_against_rev": rev}  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter measurements")
    parser.add_argument("--accuracy", action="store_true", help="also compare timesteps (slow, ~1 min)")
    parser.add_argument("--json", type=Path, default=None, metavar="OUT", help="write the figures to OUT")
    parser.add_argument("--against", default=None, metavar="REV",
                        help="also time the physics tip protocol on git revision REV and on this checkout")
    parser.add_argument("--protocol-runs", type=int, default=None, metavar="N",
                        help="with --against: runs of the protocol (default: its 30)")
    args = parser.parse_args()
    if args.protocol_runs is not None and args.against is None:
        parser.error("--protocol-runs: only with --against REV")
    if args.protocol_runs is not None and args.protocol_runs < 1:
        parser.error(f"--protocol-runs: must be >= 1, got {args.protocol_runs}")
    if args.json is not None and args.json.is_dir():
        parser.error(f"--json {args.json}: is a folder; give a file")
    figures: dict[str, float | str] = {}
    rng = np.random.default_rng(0)
    seconds = 1.0 if args.quick else 3.0
    print(f"MuJoCo {mujoco.__version__}, {os.cpu_count()} cores (load average {os.getloadavg()[0]:.2f})")

    print("\n== arm alone, single thread (random constant pressures, gravity on)")
    arm_rates = {}
    for n_bodies, dt in ((10, 0.002), (10, 0.005), (5, 0.002), (5, 0.005)):
        p = ArmParams(n_bodies=n_bodies, timestep_s=dt)
        model = build_arm_spec(p).compile()
        rate, warnings = steps_per_second(model, seconds, rng)
        arm_rates[(n_bodies, dt)] = rate * dt
        print(
            f"K=3 N={n_bodies:>2} dt={dt * 1e3:.0f} ms  nv={model.nv:>3}: {rate:8.0f} steps/s, "
            f"{rate * dt:6.1f}x real time, warnings {warnings}"
        )

    print("\n== full scene, single thread")
    scene_rtf = float("nan")
    try:
        from stiffflop_mj.physics.scene import load_scene_model

        scene = load_scene_model()
        rate, warnings = steps_per_second(scene, seconds, rng)
        scene_rtf = rate * scene.opt.timestep
        print(
            f"scene (nv={scene.nv}, dt={scene.opt.timestep * 1e3:.0f} ms, integrator "
            f"{mujoco.mjtIntegrator(scene.opt.integrator).name}): {rate:8.0f} steps/s, {scene_rtf:6.1f}x "
            f"real time, warnings {warnings}"
        )
        print(scene_profile(scene, seconds / 3, np.random.default_rng(1)))  # own rng: later figures unchanged
    except (ImportError, FileNotFoundError, ValueError) as err:
        print(f"scene not available: {err}")

    print("\n== batch of 16 open-loop rollouts with mujoco.rollout (wall time, same run)")
    model = build_arm_spec(ArmParams()).compile()
    one = rollout_throughput(model, 1, rng=rng, seconds=0.5 if args.quick else 1.0)
    two = rollout_throughput(model, 2, rng=rng, seconds=0.5 if args.quick else 1.0)
    print(
        f"arm K=3 N=10 dt={model.opt.timestep * 1e3:.0f} ms: 1 thread {one:8.0f} steps/s, "
        f"2 threads {two:8.0f} steps/s, "
        f"speed-up {two / one:.2f}x"
    )

    print("\n== control.execute: T=100 samples over 4 s, K=3, gravity on, n_per_link=10 (CPU s per call)")
    calls = 2 if args.quick else 4
    for n_bodies, dt, cdt in ((10, 0.002, 0.01), (10, 0.005, 0.01), (5, 0.005, 0.01), (5, 0.005, 0.02)):
        p = ArmParams(n_bodies=n_bodies, timestep_s=dt)
        per_call, tip_mean, tip_max, bb_mean, bb_max = execute_cost(p, calls=calls, control_dt_s=cdt, rng=rng)
        budget = 9000 * per_call / 2 / 60
        print(
            f"N={n_bodies:>2} dt={dt * 1e3:.0f} ms control {cdt * 1e3:.0f} ms: {per_call:.3f} s/call "
            f"(9000 calls on 2 cores: {budget:4.1f} min) | error vs analytic, % of K L0: tip mean "
            f"{tip_mean:.3f} max {tip_max:.3f}, backbone mean {bb_mean:.3f} max {bb_max:.3f}"
        )

    if args.accuracy:
        print("\n== timestep accuracy: execute() backbone vs the same run at 0.5 ms (max over 2 trajectories)")
        trajs = [_trajectory(ArmParams(), 100, 4.0, rng) for _ in range(2)]
        for n_bodies in (10, 5):
            outs = {}
            for dt in (0.0005, 0.002, 0.005, 0.01):
                p = ArmParams(n_bodies=n_bodies, timestep_s=dt)
                sim = Simulation(params=p)
                ctrl = ShapeController(sim)
                outs[dt] = [execute(sim, q, 4.0, controller=ctrl) for q in trajs]
            for dt in (0.002, 0.005, 0.01):
                dev = (
                    max(
                        float(np.max(np.linalg.norm(a - b, axis=-1)))
                        for a, b in zip(outs[dt], outs[0.0005], strict=True)
                    )
                    * 100
                    / p.arm_length_m
                )
                print(f"N={n_bodies:>2} dt={dt * 1e3:4.1f} ms: max deviation {dev:.3f} % of K L0")

    print("\n== learning backends: CPU s per rollout of a 4 s trajectory, T = 201 (the tip task's), same run")
    from stiffflop_mj.kinematics.arm import ContinuumArm
    from stiffflop_mj.transfer.backends import BACKENDS, make_backend

    arm = ContinuumArm()
    brng = np.random.default_rng(2)  # own rng: the figures above are unchanged
    trajs = [_trajectory(ArmParams(), 201, 4.0, brng) for _ in range(2 if args.quick else 6)]
    per_rollout = {}
    from stiffflop_mj.transfer.backends import PhysicsBackend

    for name in (*BACKENDS, "physics-python"):
        backend = (PhysicsBackend(arm, duration_s=4.0, servo_stiffness_ratio=0.0) if name == "physics-python"
                   else make_backend(name, arm, duration_s=4.0))  # fmt: skip
        backend.execute(trajs[0])  # warm-up: builds the model once per process
        t0 = time.process_time()
        for q in trajs:
            backend.execute(q)
        per_rollout[name] = (time.process_time() - t0) / len(trajs)
    print(" | ".join(f"{name} {sec * 1e3:.2f} ms" for name, sec in per_rollout.items())
          + f" | physics / pneumatic {per_rollout['physics'] / per_rollout['pneumatic']:.0f}x")  # fmt: skip
    figures.update({f"{name}_cpu_s_per_rollout": sec for name, sec in per_rollout.items()})

    print("\n== physics backend rollouts against bare stepping (wall time per trial, interleaved, T = 201 over 4 s)")
    srng = np.random.default_rng(3)
    strajs = [_trajectory(ArmParams(), 201, 4.0, srng) for _ in range(4 if args.quick else 10)]
    sv = servo_vs_stepping(strajs, 4.0)
    figures.update(sv)
    print(
        f"bare mj_step x {sv['steps_per_rollout']}: {sv['bare_stepping_s'] * 1e3:.1f} ms | inside mujoco.rollout "
        f"{sv['rollout_call_s'] * 1e3:.1f} ms ({sv['rollout_call_to_stepping_ratio']:.2f}x) | whole rollout "
        f"(PhysicsBackend.execute) {sv['rollout_s'] * 1e3:.1f} ms: ratio {sv['rollout_to_stepping_ratio']:.2f}x "
        f"bare stepping | per-step Python controller {sv['python_controller_s'] * 1e3:.1f} ms "
        f"({sv['python_controller_to_rollout_ratio']:.2f}x the rollout)"
    )
    pf = servo_overhead_profile(strajs, 4.0)
    figures.update(pf)
    print(
        f"cProfile per trial: {pf['profile_total_s'] * 1e3:.1f} ms in all, mujoco.rollout "
        f"{pf['profile_rollout_s'] * 1e3:.1f} ms, set-points (servo_plan: motion loads, sag) "
        f"{pf['profile_servo_plan_s'] * 1e3:.1f} ms, body points {pf['profile_sample_s'] * 1e3:.1f} ms"
    )
    bt = servo_batch_threads(strajs, 4.0)
    figures.update(bt)
    print(
        f"execute_many of {len(strajs)}: 1 thread {bt['batch_1_thread_s_per_trial'] * 1e3:.1f} ms/trial, 2 threads "
        f"{bt['batch_2_thread_s_per_trial'] * 1e3:.1f} ms/trial, identical bodies: "
        f"{bool(bt['batch_threads_identical'])}"
    )

    print("\n== targets")
    dflt = ArmParams().timestep_s
    print(
        f"arm K=3 N=10 at the default {dflt * 1e3:.0f} ms: {arm_rates[(10, dflt)]:.1f}x real time (target >= 20x); "
        f"at 2 ms: {arm_rates[(10, 0.002)]:.1f}x"
    )
    print(f"full scene: {scene_rtf:.1f}x real time (target >= 5x)")
    print(f"2-thread rollout batch: {two / one:.2f}x the 1-thread batch (target >= 1.7x)")
    print(f"physics learning rollout: {sv['rollout_to_stepping_ratio']:.2f}x the bare stepping (target <= 1.3x)")
    figures.update({"arm_n10_default_dt_real_time_factor": arm_rates[(10, dflt)], "scene_real_time_factor": scene_rtf,
                    "rollout_2_thread_speedup": two / one, "load_average": os.getloadavg()[0]})  # fmt: skip
    if args.against is not None:
        print(f"\n== the physics tip protocol on {args.against} and on this checkout (wall time, one after the other)")
        figures.update(tip_protocol_against(args.against, args.protocol_runs))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2, sort_keys=True) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
