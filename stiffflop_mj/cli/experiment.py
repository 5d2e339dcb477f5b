"""`stiffflop experiment NAME`: a skill-transfer experiment with its files (see ``experiments.outputs``).

The options come from one table, ``SETTING_OPTIONS``, that ``stiffflop sweep`` shares: this module parses
them, builds the validated ``ExperimentSettings``, runs the library and prints the one-line summary.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stiffflop_mj.experiments.executors import EXECUTORS
from stiffflop_mj.experiments.outputs import check_writable
from stiffflop_mj.experiments.registry import EXPERIMENTS, QUICK
from stiffflop_mj.experiments.runner import execute_experiment
from stiffflop_mj.experiments.settings import METHODS, ExperimentSettings, build_settings
from stiffflop_mj.experiments.summary import one_line_summary
from stiffflop_mj.transfer.adapt import INITS
from stiffflop_mj.transfer.backends import BACKENDS, PhysicsBackend
from stiffflop_mj.transfer.refinement import (
    CREDITS,
    FINALS,
    FINISH_CORRECTIONS,
    FLOOR_RULES,
    FLOOR_SHAPES,
    POLICY_SPACES,
)

__all__ = ["RUN_OPTIONS", "SETTING_OPTIONS", "HelpFormatter", "Option", "add_options", "add_arguments",
           "check_executor", "run", "setting_values", "settings_from_args"]  # fmt: skip


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the description's layout and appends "(default: X)" to every option whose help does not
    state its default (flags that are off by default excepted)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        off = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if "default" in text or off or not action.option_strings:
            return text
        return text + " (default: %(default)s)"


@dataclass(frozen=True)
class Option:
    """One command-line option: its flag, ``argparse`` keywords and the settings field it sets (None: an
    option of the command, not a setting)."""

    flag: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    setting: str | None = None


SETTING_OPTIONS: tuple[Option, ...] = (
    Option("--runs", {"type": int, "help": "independent runs (default: the experiment's protocol, see "
                      f"`stiffflop list`; {QUICK.runs} with --quick)"}, "runs"),  # fmt: skip
    Option("--iterations", {"type": int, "help": "refinement trials per run (default: the experiment's protocol; "
                            f"{QUICK.iterations} with --quick)"}, "iterations"),  # fmt: skip
    Option("--backend", {"choices": BACKENDS, "help": "physics (the MuJoCo arm), pneumatic (the analytic model "
                         "within the chambers' range) or kinematic (the analytic model) (default: physics; "
                         f"{QUICK.backend} with --quick)"}, "backend"),  # fmt: skip
    Option("--workers", {"type": int, "help": "parallel runs (default: every core)"}, "workers"),
    Option("--quick", {"action": "store_true", "help": f"a small setting that shows the method working: "
                       f"{QUICK.backend}, {QUICK.runs} runs x {QUICK.iterations} trials, about a quarter of a "
                       "minute"}),  # fmt: skip
    Option("--demo", {"type": Path, "help": "demonstration CSV (default: record one on the demonstrator arm)"},
           "demo_path"),
    Option("--method", {"choices": METHODS, "default": "default",
                        "help": "paper: the paper's Eq. 3 as written (--credit episode --floor fixed --floor-shape "
                                "isotropic --policy-space q --init demo --final mean --finish 0, Theta's time "
                                "coordinates searched too); "
                                "default: the refinements documented in docs/method_notes.md"}, "method"),  # fmt: skip
    Option("--init", {"choices": INITS,
                      "help": "the initial policy: adapt, the demonstration moved onto each via-point while "
                              "its mask is active, its body held off the sphere (midpoint: onto the via-points "
                              "whose executed start scores highest); demo, the "
                              "retargeted demonstration as it is (default: adapt; demo with --method paper)"},
           "init"),  # fmt: skip
    Option("--credit", {"choices": CREDITS,
                        "help": "phase: each policy component is refined on the rewards earned while it acts; "
                                "episode: the paper's Eq. 3 with the whole return (default: phase; episode with "
                                "--method paper)"}, "credit"),  # fmt: skip
    Option("--floor", {"choices": FLOOR_RULES,
                       "help": "success: the exploration floor Sigma_0 widens by the one-fifth success rule while "
                               "trials keep improving; fixed: Eq. 3's constant Sigma_0 (default: success with "
                               "--credit phase, fixed with --credit episode)"}, "floor"),  # fmt: skip
    Option("--floor-scale-min", {"type": float, "metavar": "S",
                                 "help": "with --floor success: the smallest scale of Sigma_0's std, in (0, 1]; "
                                         "below 1 a stalled phase explores less than Sigma_0 (default: 1)"},
           "floor_scale_min"),  # fmt: skip
    Option("--final", {"choices": FINALS,
                       "help": "the policy each run returns: mean, the search mean after the last trial (Eq. 3); "
                               "best, the highest-return policy the run executed, that mean included "
                               "(default: best for tip and generalize, mean for midpoint and with --method "
                               "paper)"}, "final"),  # fmt: skip
    Option("--finish", {"type": int, "metavar": "N",
                        "help": "midpoint: N corrections of each run's returned policy toward the via-points, "
                                "each executed, the one passing the farthest via-point nearest kept; 0: none (default: "
                                f"{FINISH_CORRECTIONS}; 0 with --method paper)"}, "finish"),  # fmt: skip
    Option("--policy-space", {"choices": POLICY_SPACES,
                              "help": "pressure: the policy over the chambers' pressures, where their range is a "
                                      "box; q: over the segment tips Q_i, the paper's (default: pressure for tip "
                                      "and generalize on physics and pneumatic, else q)"}, "policy_space"),  # fmt: skip
    Option("--floor-shape", {"choices": FLOOR_SHAPES,
                             "help": "shape of the exploration floor Sigma_0: motion, isotropic in the controlled "
                                     "point's motion on the analytic model; isotropic in the search parameters; "
                                     "policy, by the initial policy's own variances (default: motion for tip and "
                                     "generalize with --credit phase, else policy)"}, "floor_shape"),  # fmt: skip
    Option("--plan-smoothing", {"type": float, "metavar": "S",
                                "help": "physics backend: over what time [s] the planner smooths the motions it "
                                        f"sends to the arm (default: {PhysicsBackend.smoothing_s:g})"},
           "plan_smoothing_s"),  # fmt: skip
    Option("--no-video", {"action": "store_true", "help": "skip the MP4 of the best final policy"}),
    Option("--no-progress", {"action": "store_true", "help": "no progress bar: one line per finished run"}),
    Option("--no-scene", {"action": "store_true",
                          "help": "midpoint on the physics backend: the arm alone, without the trocar and organs"}),
)
RUN_OPTIONS: tuple[Option, ...] = (
    Option("--executor", {"choices": EXECUTORS, "default": "local",
                          "help": "local process pool, or Ray (the 'distributed' extra)"}),  # fmt: skip
    Option("--address", {"help": "Ray cluster address (default: start a local Ray)"}),
    Option("--resume", {"action": "store_true", "help": "continue an interrupted experiment of the same "
                        "configuration in --out"}),  # fmt: skip
    Option("--overwrite", {"action": "store_true",
                           "help": "replace what --out holds (with --resume: only if it holds a different "
                                   "experiment)"}),
)


def add_options(parser: argparse.ArgumentParser, options: tuple[Option, ...]) -> None:
    for opt in options:
        parser.add_argument(opt.flag, **opt.kwargs)


def setting_values(args: argparse.Namespace) -> dict[str, Any]:
    """The settings ``SETTING_OPTIONS`` parsed into ``args``, as ``settings.build_settings`` takes them."""
    values = {o.setting: getattr(args, o.flag[2:].replace("-", "_")) for o in SETTING_OPTIONS if o.setting}
    if values["demo_path"] is not None:
        values["demo_path"] = str(values["demo_path"])
    return {**values, "quick": args.quick, "video": not args.no_video, "progress": not args.no_progress,
            "scene": not args.no_scene}  # fmt: skip


def settings_from_args(args: argparse.Namespace, experiment: str, **axes: Any) -> ExperimentSettings:
    """The validated settings of ``SETTING_OPTIONS`` as parsed, with the grid ``axes`` (seed, n_links,
    task_paths) given by the command; ``--no-scene`` where there is no scene to leave out is refused."""
    settings = build_settings(experiment, **setting_values(args), **axes)
    if args.no_scene and not (settings.backend == "physics" and settings.point.has_scene):
        raise ValueError(f"--no-scene applies to the mid-point experiment on the physics backend (the "
                         f"{experiment} experiment on the {settings.backend} backend has no surgical scene)")
    return settings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = HelpFormatter
    parser.epilog = "experiments:\n" + "\n".join(f"  {k:<12}{v.description}" for k, v in EXPERIMENTS.items())
    parser.add_argument("name", choices=sorted(EXPERIMENTS), metavar="NAME", help="experiment (see below)")
    parser.add_argument("--seed", type=int, default=0, help="master seed")
    parser.add_argument("--n-links", type=int, default=3, help="segments of the soft arm")
    parser.add_argument("--task", type=Path, action="append",
                        help="task JSON, repeat for several variants (default: the experiment's); with one file "
                             "the demonstration is recorded on it, with several on the experiment's own task and "
                             "every variant refined from it, as generalize does")
    parser.add_argument("--out", type=Path, help="output folder (default: out/<experiment>)")
    add_options(parser, SETTING_OPTIONS + RUN_OPTIONS)


def check_executor(args: argparse.Namespace) -> None:
    """Refuse a Ray address without the Ray executor (it would be ignored)."""
    if args.address is not None and args.executor != "ray":
        raise ValueError(f"--address {args.address} is used only with --executor ray (got --executor {args.executor})")


def run(args: argparse.Namespace) -> int:
    tasks = () if not args.task else tuple(str(p) for p in args.task)
    settings = settings_from_args(args, args.name, seed=args.seed, n_links=args.n_links, task_paths=tasks)
    out = args.out or Path("out") / args.name
    check_writable(out)  # before any work; the library checks what the folder holds
    check_executor(args)
    summary = execute_experiment(settings, out, resume=args.resume, overwrite=args.overwrite,
                                 executor=args.executor, address=args.address)  # fmt: skip
    print(one_line_summary(summary))
    return 0
