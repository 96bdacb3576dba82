"""What the benchmarks record about the machine they ran on (one helper for every JSON)."""

from __future__ import annotations

import os
import platform

import torch


def machine_info() -> dict:
    """Python, torch, CPU count and processor, and the 1-minute load average at the start (the
    machine may be shared: timings under load are upper bounds)."""
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "load_average_1min_start": os.getloadavg()[0],
    }
