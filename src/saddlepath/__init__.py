"""saddlepath: risk-minimizing zero-sum stochastic differential games by path integral control.

Import this package before JAX (or set ``XLA_FLAGS`` yourself) to let the engine
use every CPU core: XLA runs one fused loop on one core, so on the CPU the
package asks for one host device per core and shards the sample paths across
them, and it has XLA compile a rollout's loop into one function (see
``_HOIST_OPTION``).  Set ``SADDLEPATH_HOST_DEVICES=off`` to leave ``XLA_FLAGS``
alone, or to a number to choose the device count.
"""

from __future__ import annotations

import importlib as _importlib
import os as _os
import sys as _sys
import warnings as _warnings

#: XLA's CPU backend runs a ``while_loop`` whose body moves more than ~1 KB per iteration as a
#: sequence of separately dispatched kernels, and splits each kernel over the thread pool above a
#: few hundred paths: the rollout then pays a thread-pool round trip per kernel per step.  Raising
#: this backend option compiles such a loop into one function (XLA's "small while loop"
#: hoisting), which runs on one core: the engine spreads the paths over one host device per
#: core instead.
_HOIST_OPTION = "xla_cpu_small_while_loop_byte_threshold=1000000000"
_HOIST_KEY = _HOIST_OPTION.split("=")[0]


def _with_hoisting(flags: str) -> str:
    """``flags`` with :data:`_HOIST_OPTION` added to the backend options (a value the user set wins)."""
    if _HOIST_KEY in flags:
        return flags
    words = flags.split()
    for i, w in enumerate(words):
        if w.startswith("--xla_backend_extra_options="):
            words[i] = f"{w},{_HOIST_OPTION}" if w.split("=", 1)[1] else f"{w}{_HOIST_OPTION}"
            return " ".join(words)
    return f"{flags} --xla_backend_extra_options={_HOIST_OPTION}".strip()


def _configure_host_devices() -> None:
    setting = _os.environ.get("SADDLEPATH_HOST_DEVICES", "auto")
    flags = _os.environ.get("XLA_FLAGS", "")
    if setting == "off":
        return
    if "jax" in _sys.modules:
        missing = []
        if (_os.cpu_count() or 1) > 1 and "xla_force_host_platform_device_count" not in flags:
            missing.append("has one CPU device (the engine uses one core)")
        if _HOIST_KEY not in flags:
            missing.append("runs the rollout loop kernel by kernel (about 1.5x slower)")
        if missing:
            _warnings.warn(f"jax was imported before saddlepath, so XLA {' and '.join(missing)}; import saddlepath "
                          f"first, or set XLA_FLAGS='--xla_force_host_platform_device_count=N "
                          f"--xla_backend_extra_options={_HOIST_OPTION}'", RuntimeWarning, stacklevel=3)
        return
    flags = _with_hoisting(flags)
    count = _os.cpu_count() or 1 if setting == "auto" else int(setting)
    if count > 1 and "xla_force_host_platform_device_count" not in flags:
        flags = f"{flags} --xla_force_host_platform_device_count={count}"
        if "xla_cpu_collective_call_terminate_timeout_seconds" not in flags:
            # The host devices meet in an all-reduce at the end of every estimate.  XLA aborts
            # the process when one device waits for the other longer than 40 s, which a niced
            # job on a busy machine can reach; 15 minutes still ends a real deadlock.
            flags += (" --xla_cpu_collective_call_terminate_timeout_seconds=900"
                      " --xla_cpu_collective_call_warn_stuck_timeout_seconds=120")
    _os.environ["XLA_FLAGS"] = flags.strip()


_configure_host_devices()

from . import _disk_cache  # noqa: E402

_disk_cache.configure()  # JAX's persistent compilation cache, before anything compiles

# the public surface: what is named here (and the public subpackages) is the API
from . import examples as examples  # noqa: E402
from . import fastmath as fastmath  # noqa: E402
from . import importance as importance  # noqa: E402
from . import policies as policies  # noqa: E402
from . import sets as sets  # noqa: E402
from . import weights as weights  # noqa: E402
from ._api import solve as solve  # noqa: E402
from ._cache import cache_info as cache_info  # noqa: E402
from ._cache import clear_caches as clear_caches  # noqa: E402
from ._closed_loop.controller import AdaptiveDecisions as AdaptiveDecisions  # noqa: E402
from ._closed_loop.controller import Controller as Controller  # noqa: E402
from ._closed_loop.controller import Decision as Decision  # noqa: E402
from ._closed_loop.rollouts import Rollouts as Rollouts  # noqa: E402
from ._closed_loop.run_options import RunOptions as RunOptions  # noqa: E402
from ._closed_loop.samplers import Sampler as Sampler  # noqa: E402
from ._closed_loop.samplers import SamplerState as SamplerState  # noqa: E402
from ._closed_loop.simulate import simulate as simulate  # noqa: E402
from ._engine.options import EngineOptions as EngineOptions  # noqa: E402
from ._estimate.estimates import Estimates as Estimates  # noqa: E402
from ._estimate.plain import DEFAULT_OPTIONS as DEFAULT_OPTIONS  # noqa: E402
from ._estimate.plain import PAPER_OPTIONS as PAPER_OPTIONS  # noqa: E402
from ._estimate.solution import Solution as Solution  # noqa: E402
from ._iterative import sampler as _iterative_sampler  # noqa: E402, F401  (registers simulate(method="iterative"))
from ._iterative.iteration import Iterative as Iterative  # noqa: E402
from ._iterative.solve import IterativeSolution as IterativeSolution  # noqa: E402
from ._planning.action import MinimumAction as MinimumAction  # noqa: E402
from ._planning.action import minimum_action as minimum_action  # noqa: E402
from ._planning.action import tracking_proposal as tracking_proposal  # noqa: E402
from ._planning.auto import AutoImportance as AutoImportance  # noqa: E402
from ._version import __version__ as __version__  # noqa: E402
from .game import Game as Game  # noqa: E402
from .game import GameParameters as GameParameters  # noqa: E402
from .game import GameStructure as GameStructure  # noqa: E402
from .game import LinearizationError as LinearizationError  # noqa: E402
from .risk import Calibration as Calibration  # noqa: E402
from .risk import EtaCurve as EtaCurve  # noqa: E402
from .risk import calibrate_eta as calibrate_eta  # noqa: E402
from .risk import failure_curve as failure_curve  # noqa: E402

#: public subpackages that ``import saddlepath`` does not load itself; ``saddlepath.<name>`` imports
#: them on first use (the grid solvers, the experiments, the command line, the demo, the figures)
_LAZY_SUBMODULES = frozenset({"cli", "demo", "experiments", "pde", "plotting"})


def __getattr__(name: str):
    if name in _LAZY_SUBMODULES:
        return _importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | _LAZY_SUBMODULES)
