"""The `stiffflop` command line: one entry point, one subcommand per job.

Each subcommand lives in the module that owns the job; that module exposes
``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only when their
subcommand is chosen, so ``stiffflop --help`` is fast and never touches MuJoCo.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from stiffflop_mj import __version__

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "kinematics": ("stiffflop_mj.cli.kinematics", "Constant-curvature kinematics demo: table and plot."),
    "consistency": ("stiffflop_mj.cli.consistency", "Compare the MuJoCo arm against the analytic model."),
    "render": ("stiffflop_mj.cli.render", "Render the surgical scene headless to MP4 or PNG."),
    "demo": ("stiffflop_mj.cli.demo", "Record a demonstration on the rigid 7-DOF arm to CSV."),
    "experiment": ("stiffflop_mj.cli.experiment", "Run a skill-transfer experiment (tip, generalize, ...)."),
    "list": ("stiffflop_mj.cli.listing", "List the available experiments."),
    "sweep": ("stiffflop_mj.cli.sweep", "Grid of experiments (arm segments x tasks x seeds), local pool or Ray."),
    "teleop": ("stiffflop_mj.cli.teleop", "Drive the tip live (keyboard, scripted or replayed input); record to CSV."),
    "calibrate": ("stiffflop_mj.cli.calibrate", "Identify a one-segment MuJoCo module from real recordings."),
    "validate": ("stiffflop_mj.cli.validate", "Tip error of a calibrated module on a recording, beside the baseline."),
}


def _build_parser(chosen: str | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="stiffflop",
        description="STIFF-FLOP soft surgical arm in MuJoCo: kinematics, physics and skill transfer.",
    )
    parser.add_argument("--version", action="version", version=f"stiffflop-mj {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            module = importlib.import_module(module_name)
            module.add_arguments(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # Headless rendering on the CPU; must be set before mujoco is first imported.
    os.environ.setdefault("MUJOCO_GL", "egl")
    chosen = next((a for a in argv if not a.startswith("-")), None)
    chosen = chosen if chosen in COMMANDS else None
    parser = _build_parser(chosen)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[args.command][0])
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as err:  # bad input, or a path that cannot be read or written
        print(f"stiffflop {args.command}: error: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:
        from stiffflop_mj.physics.sim import SimulationDiverged  # imported here: it imports mujoco

        if not isinstance(err, SimulationDiverged):
            raise
        # settings the physics cannot integrate (e.g. too long a time step)
        print(f"stiffflop {args.command}: error: {err} (the physics is unstable with these settings: try a "
              "shorter time step or a gentler motion)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
