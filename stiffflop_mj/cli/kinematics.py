"""`stiffflop kinematics`: a tour of the analytic model — a table of poses and a plot of tracking."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.ik import IKDidNotConverge, solve_position, track
from stiffflop_mj.kinematics.link import link_tip
from stiffflop_mj.kinematics.tasks import PointTask, TipTask


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--n-links", type=int, default=3, help="number of segments K, 3 or more (default 3)")
    parser.add_argument("--rest-length", type=float, default=0.05, help="rest length per segment [m] (default 0.05)")
    parser.add_argument("--out", type=Path, default=Path("out/kinematics"),
                        help="output folder for kinematics.png (default out/kinematics)")


def run(args: argparse.Namespace) -> int:
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out: {args.out} is a file; give a folder")
    if args.n_links < 3:
        raise ValueError(f"--n-links: the tour's tip circle with a vertical tip axis needs 3 or more segments, "
                         f"got {args.n_links}")
    arm = ContinuumArm(n_links=args.n_links, rest_length_m=args.rest_length)
    K, L0 = arm.n_links, arm.rest_length_m
    poses = {
        "rest": arm.rest_q(),
        "elongated +80%": arm.rest_q() * 1.8,
        "one link bent 180 deg": np.concatenate([link_tip(L0 / np.pi, 0.0, np.pi), arm.rest_q()[3:]]),
        "S-shape": np.concatenate([link_tip(1.3 * L0 / 1.2, 0.0 if i % 2 == 0 else np.pi, 1.2) for i in range(K)]),
    }
    print(f"STIFF-FLOP arm: K = {K} links of L0 = {L0 * 1e3:.0f} mm")
    print(f"{'pose':<24}{'tip x [mm]':>11}{'tip y [mm]':>11}{'tip z [mm]':>11}  lengths [mm]   bends [deg]")
    for name, q in poses.items():
        y, _ = arm.forward(q)
        lengths = " ".join(f"{v * 1e3:4.0f}" for v in arm.lengths(q))
        bends = " ".join(f"{np.degrees(v):4.0f}" for v in arm.bends(q))
        print(f"{name:<24}{y[0] * 1e3:11.1f}{y[1] * 1e3:11.1f}{y[2] * 1e3:11.1f}  {lengths:<14} {bends}")

    # tip circle with a fixed tip axis, then mid-point moved in the nullspace of the tip task
    T = 120
    th = np.linspace(0, 2 * np.pi, T)
    radius, height = 0.2 * arm.length_m, 0.9 * arm.length_m
    circle = np.stack([radius * np.cos(th), radius * np.sin(th), np.full(T, height)], -1)
    try:
        q0 = solve_position(arm, circle[0], direction=[0, 0, 1])
    except IKDidNotConverge as err:
        raise ValueError(f"--n-links: an arm of {K} segments cannot reach the tour's tip circle with a vertical "
                         f"tip axis ({err})") from err
    res = track(arm, q0, [TipTask(circle, directions=[0, 0, 1])])
    tip_err = np.linalg.norm(arm.forward(res.q)[0] - circle, axis=-1).max()
    hold = np.tile(arm.forward(res.q[-1])[0], (60, 1))
    m0 = arm.point(res.q[-1], K / 2)
    goal = m0 + np.linspace(0, 1, 60)[:, None] * np.array([-0.06, 0.06, 0.0]) * arm.length_m
    res2 = track(arm, res.q[-1], [TipTask(hold), PointTask(K / 2, goal)])
    tip_drift = np.abs(arm.forward(res2.q)[0] - hold).max()
    mid_moved = np.linalg.norm(arm.point(res2.q[-1], K / 2) - m0)
    print(f"tip circle (r = {radius * 1e3:.0f} mm, fixed axis): max tip error {tip_err * 1e6:.3f} um")
    print(f"nullspace mid-point motion: mid-point moved {mid_moved * 1e3:.1f} mm, tip drift {tip_drift * 1e6:.2f} um")

    args.out.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(10, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    for name, q in poses.items():
        bb = arm.backbone(q, 20)
        ax.plot(bb[:, 0], bb[:, 1], bb[:, 2], label=name)
    ax.set_title("poses")
    ax.legend(fontsize=7)
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    for q in res.q[::20]:
        bb = arm.backbone(q, 20)
        ax2.plot(bb[:, 0], bb[:, 1], bb[:, 2], color="0.6", lw=0.8)
    for q in res2.q[::15]:
        bb = arm.backbone(q, 20)
        ax2.plot(bb[:, 0], bb[:, 1], bb[:, 2], color="tab:blue", lw=0.8)
    ax2.plot(*circle.T, color="tab:red", label="tip circle")
    mids = arm.point(res2.q, K / 2)
    ax2.plot(*mids.T, color="tab:green", label="mid-point (nullspace)")
    ax2.set_title("tracking and nullspace motion")
    ax2.legend(fontsize=7)
    for a in (ax, ax2):
        a.set_xlabel("x [m]")
        a.set_ylabel("y [m]")
        a.set_zlabel("z [m]")
    fig.tight_layout()
    path = args.out / "kinematics.png"
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")
    return 0
