"""relloc: where another vehicle is, and which way it points, from ranges and shared odometry."""

from .log import Log, LogError, Truth, read_log, read_truth, write_log, write_truth
from .mhekf import BankResult, run_bank, run_mhekf
from .settings import Settings
from .sim import SimConfig, simulate

__all__ = [
    "BankResult", "Log", "LogError", "Settings", "SimConfig", "Truth",
    "read_log", "read_truth", "run_bank", "run_mhekf", "simulate", "write_log", "write_truth",
]
__version__ = "0.1.0"
