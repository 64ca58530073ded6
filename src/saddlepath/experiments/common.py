"""What every experiment shares: parameters, provenance and the results file."""

from __future__ import annotations

import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from .. import plotting
from .._checks import check_count
from .._engine import random as sprandom
from .._version import __version__
from .ray_runner import RayOptions, require_ray


@dataclass
class Settings:
    """Command-line settings of an experiment (``None``: the experiment's paper default)."""

    out: Path
    runs: int | None = None
    samples: int | None = None
    seed: int = 0
    resume: bool = False
    progress: bool = True
    bridge: bool = True
    overrides: dict | None = None
    batch: int = 10
    report_only: bool = False  #: rebuild results and figures from the stored runs, simulate nothing
    #: run each batch of runs as a Ray task: ``"local"`` or a :func:`ray.init` address (``None``: in this
    #: process); see :mod:`saddlepath.experiments.ray_runner`
    ray: str | None = None
    ray_cpus_per_task: int = 1  #: CPUs (and JAX host devices) of each Ray task

    def __post_init__(self):
        # counts and the seed are checked here, before any work (not truncated or wrapped later)
        if self.runs is not None:
            self.runs = check_count("runs", self.runs)
        if self.samples is not None:
            self.samples = check_count("samples", self.samples, minimum=2)
        self.batch = check_count("batch", self.batch)
        self.ray_cpus_per_task = check_count("ray_cpus_per_task", self.ray_cpus_per_task)
        self.seed = sprandom.check_seed(self.seed)
        if self.ray is not None:
            require_ray()  # fail now, not after the first series' other work

    @property
    def ray_options(self) -> RayOptions | None:
        """The :class:`~saddlepath.experiments.ray_runner.RayOptions` of ``ray`` (``None``: in this process)."""
        return None if self.ray is None else RayOptions(self.ray, cpus_per_task=int(self.ray_cpus_per_task))

    def get(self, name: str, default):
        v = getattr(self, name)
        return default if v is None else v


def provenance(settings: Settings, extra: dict | None = None) -> dict:
    return dict(saddlepath=__version__, jax=jax.__version__, numpy=np.__version__, python=platform.python_version(),
                platform=platform.platform(), backend=jax.default_backend(), devices=len(jax.devices()),
                seed=settings.seed, bridge=settings.bridge, date=time.strftime("%Y-%m-%d %H:%M:%S"), **(extra or {}))


def jsonable(o):
    """``o`` with numpy arrays and scalars as Python lists and numbers, and non-finite floats as ``None``."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


def write_results(out: Path, results: dict) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    path.write_text(json.dumps(jsonable(results), indent=2))
    return path


def save_figure(fig, s: Settings, name: str) -> str:
    """Save a figure into the output folder; results.json records the file name."""
    plotting.save(fig, s.out / name)
    return name


def series_summary(ro) -> dict:
    """The figures of one series of runs, for results.json (no trajectories)."""
    s = ro.summary()
    s["exit_times"] = [None if not np.isfinite(t) else float(t) for t in ro.exit_time]
    s["failed"] = [bool(f) for f in ro.failed]
    return s
