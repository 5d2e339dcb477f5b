"""`stiffflop list`: the available experiments with their protocols."""

from __future__ import annotations

import argparse

from stiffflop_mj.experiments.registry import EXPERIMENTS

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:  # noqa: ARG001 - no options
    return None


def run(args: argparse.Namespace) -> int:  # noqa: ARG001
    for spec in EXPERIMENTS.values():
        print(f"{spec.name:<12}{spec.runs} runs x {spec.iterations} iterations  {spec.description}")
    return 0
