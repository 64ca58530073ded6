"""Helpers shared by the benchmarks (imported as ``_common``: the benchmarks' folder is on ``sys.path``)."""

from __future__ import annotations

import json
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU model (``model name`` of /proc/cpuinfo), else the platform's processor string, else ``"unknown"``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def rss_mb() -> tuple[float, float]:
    """The process's resident memory and its peak (MB)."""
    fields = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        fields[key] = value
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


def report(data: dict, out: Path | None, name: str) -> None:
    """Print ``data`` as JSON and, with ``out``, write it to ``out/name``."""
    text = json.dumps(data, indent=1)
    print(text)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / name).write_text(text + "\n")
