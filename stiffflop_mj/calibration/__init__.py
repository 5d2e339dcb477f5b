"""Calibration against a real STIFF-FLOP module: recordings, the one-segment MuJoCo module, identification,
tracker registration, the baseline model and validation (an edge package: it uses physics, files in/out)."""

from stiffflop_mj.calibration.baseline import baseline_tips, fit_baseline, registered_baseline
from stiffflop_mj.calibration.identify import (
    PARAMETERS,
    Fit,
    follower_loads,
    identify,
    loads_in_model,
    module_from_vector,
    registered,
    simulate_tips,
)
from stiffflop_mj.calibration.module_model import ModuleModel, build_module_spec
from stiffflop_mj.calibration.recordings import CSV_COLUMNS, Recording, read_recording, write_csv
from stiffflop_mj.calibration.registration import Registration, fit_registration, tip_errors
from stiffflop_mj.calibration.validate import error_stats, plot_validation, validate

__all__ = [
    "CSV_COLUMNS",
    "Fit",
    "ModuleModel",
    "PARAMETERS",
    "Recording",
    "Registration",
    "baseline_tips",
    "build_module_spec",
    "error_stats",
    "fit_baseline",
    "fit_registration",
    "identify",
    "follower_loads",
    "loads_in_model",
    "module_from_vector",
    "plot_validation",
    "read_recording",
    "registered",
    "registered_baseline",
    "simulate_tips",
    "tip_errors",
    "validate",
    "write_csv",
]
