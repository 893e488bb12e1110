"""Shared by the benchmark scripts: a description of the machine they ran on."""

from __future__ import annotations


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "?"
