"""What machine a benchmark ran on, for the ``machine`` block of the scripts' JSON reports."""

from __future__ import annotations

import pathlib
import platform


def cpu_model(default: str | None = None) -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (Linux), else ``default`` (falling back to
    ``platform.processor()``, then ``"unknown"``)."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return default or platform.processor() or "unknown"
