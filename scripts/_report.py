"""Helpers shared by the scripts in this folder (imported as ``_report``: a script's folder is on ``sys.path``)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path


def timed_report(compute: Callable[[], dict], out: Path | None) -> dict:
    """Run ``compute()``, add its wall time as ``seconds`` (0.1 s), print the result as JSON and also
    write it to ``out`` (its folder made) when given; returns the result."""
    t = time.perf_counter()
    res = compute()
    res["seconds"] = round(time.perf_counter() - t, 1)
    text = json.dumps(res, indent=2)
    print(text)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    return res
