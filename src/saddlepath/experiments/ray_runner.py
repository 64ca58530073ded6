"""Experiments on a Ray cluster: each batch of run indices of a series is one Ray task.

``saddlepath experiment NAME --out DIR --ray ADDRESS`` (or ``Settings(ray=ADDRESS)``) runs
every series' missing batches as Ray tasks instead of one after the other in this process.
A task simulates exactly the batch the single-process command would (the same run indices,
the same padding, see :func:`saddlepath._closed_loop.simulate.simulate`), on a worker whose JAX
host-device count is the number of CPUs Ray gives the task; the driver appends each batch's
records to the run store as it finishes, so ``--resume``, ``--report-only`` and the results
are those of the single-process command, run for run.  A worker or node that dies loses only
the batch it was running: Ray reruns that task (``max_retries``).

Ray is an optional extra (``pip install "saddlepath[ray]"``) and is imported only here, and only
when an experiment is sent to it.
"""

from __future__ import annotations

import hashlib
import os
import re
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from tqdm.auto import tqdm

from .._cache import LRU
from .._closed_loop.run_options import RunOptions
from .._closed_loop.simulate import Rollouts, simulate
from .._engine.options import EngineOptions
from ..game import Game

__all__ = ["RayOptions", "require_ray", "connect", "simulate_on_ray", "KILL_MARKER_ENV"]

#: test hook: a task whose worker sees this variable naming an existing file removes the file and
#: kills its own process before simulating (as a dying node would); Ray then reruns the task
KILL_MARKER_ENV = "SADDLEPATH_RAY_KILL_MARKER"

_DEVICE_COUNT_FLAG = re.compile(r"--xla_force_host_platform_device_count=\S+")


@dataclass(frozen=True)
class RayOptions:
    """Where and how to run an experiment's batches on Ray.

    ``address``: ``"local"`` (start a Ray instance on this machine with all its cores) or
    anything :func:`ray.init` accepts as ``address`` (``"auto"``, ``"HEAD:6379"``,
    ``"ray://HEAD:10001"``).  ``cpus_per_task``: the CPUs Ray reserves for each batch, which
    are also the JAX host devices its worker shards the sample paths over.  ``max_retries``:
    how often Ray reruns a batch whose worker died."""

    address: str
    cpus_per_task: int = 1
    max_retries: int = 3

    def __post_init__(self):
        if not isinstance(self.address, str) or not self.address:
            raise ValueError(f"the Ray address must be a non-empty string, got {self.address!r}")
        if int(self.cpus_per_task) < 1:
            raise ValueError(f"cpus_per_task must be a positive integer, got {self.cpus_per_task}")
        if int(self.max_retries) < 0:
            raise ValueError(f"max_retries must be at least 0, got {self.max_retries}")


def require_ray():
    """The ``ray`` module, or an ``ImportError`` that says how to install it."""
    try:
        import ray
    except ImportError as e:
        raise ImportError('running experiments on Ray needs the optional extra: pip install "saddlepath[ray]"') from e
    return ray


def connect(options: RayOptions):
    """Connect to (or, for ``"local"``, start) the Ray instance; an instance this process is
    connected to already is used as it is.  Returns the ``ray`` module."""
    ray = require_ray()
    if not ray.is_initialized():
        with warnings.catch_warnings():
            # Ray starts its processes with fork + exec, which JAX's warning about fork does not mean
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
            if options.address == "local":
                ray.init(num_cpus=os.cpu_count() or 1, include_dashboard=False)
            else:
                ray.init(address=options.address)
    return ray


# -- the worker side ---------------------------------------------------------------------------------

#: the series a worker has unpickled, by the hash of their pickle: the same game and policy
#: objects serve every batch of a series, so the compiled estimator and step are reused
_SERIES = LRU("ray series", 8)


def _series(key: str, blob: bytes) -> dict:
    def load():
        require_ray()
        from ray import cloudpickle

        return cloudpickle.loads(blob)

    return _SERIES.get(key, load)


def _kill_if_marked() -> None:
    marker = os.environ.get(KILL_MARKER_ENV)
    if not marker:
        return
    try:
        os.unlink(marker)  # only the one task that removes the file dies
    except FileNotFoundError:
        return
    os._exit(1)


def _run_batch(key: str, blob: bytes, skip: list[int]) -> Rollouts:
    """One Ray task: the one batch of the series that ``skip`` leaves, as ``simulate`` runs it."""
    _kill_if_marked()
    spec = _series(key, blob)
    parts: list[Rollouts] = []
    simulate(spec["game"], spec["x0"], runs=spec["runs"], samples=spec["samples"], seed=spec["seed"],
             agent=spec["agent"], adversary=spec["adversary"], engine=EngineOptions(bridge=spec["bridge"]),
             proposal=spec["proposal"], run=RunOptions(batch=spec["batch"], progress=False, on_batch=parts.append,
                                                       skip=skip))
    if len(parts) != 1:
        raise RuntimeError(f"a Ray task simulated {len(parts)} batches instead of one")
    return parts[0]


# -- the driver side ---------------------------------------------------------------------------------


def _worker_env(cpus: int) -> dict[str, str]:
    """The environment of a worker with ``cpus`` CPUs: that many JAX host devices."""
    flags = _DEVICE_COUNT_FLAG.sub("", os.environ.get("XLA_FLAGS", "")).split()
    env = {"SADDLEPATH_HOST_DEVICES": str(int(cpus)), "XLA_FLAGS": " ".join(flags)}
    if os.environ.get(KILL_MARKER_ENV):
        env[KILL_MARKER_ENV] = os.environ[KILL_MARKER_ENV]
    return env


def _pickled(spec: dict) -> bytes:
    require_ray()
    from ray import cloudpickle

    try:
        return cloudpickle.dumps(spec)
    except Exception as e:  # noqa: BLE001 - any pickling failure means the same thing here
        raise TypeError(f"game {spec['game'].name!r} (or a policy of this series) cannot be sent to Ray workers: {e}; "
                        "define its functions in an importable module (or register it as an example with "
                        "saddlepath.examples.register), or run without --ray") from e


def simulate_on_ray(options: RayOptions, game: Game, x0, *, runs: int, samples: int, seed: int, agent, adversary,
                    bridge: bool, batch: int, proposal, skip: Sequence[int] = (), on_batch: Callable | None = None,
                    progress: bool = True) -> None:
    """Simulate the runs of one series not in ``skip`` as Ray tasks, one per batch of run indices
    (the batches of :func:`~saddlepath._closed_loop.simulate.simulate`), calling ``on_batch`` with each
    finished batch's :class:`~saddlepath.Rollouts` in the order they finish."""
    runs, batch = int(runs), int(batch)
    skip = set(int(r) for r in skip)
    # check the arguments here (simulating nothing) before sending them anywhere
    simulate(game, x0, runs=runs, samples=samples, seed=seed, agent=agent, adversary=adversary,
             engine=EngineOptions(bridge=bridge), proposal=proposal,
             run=RunOptions(batch=batch, progress=False, skip=range(runs)))
    blocks = [[r for r in range(start, min(start + batch, runs)) if r not in skip] for start in range(0, runs, batch)]
    blocks = [b for b in blocks if b]
    if not blocks:
        return
    ray = connect(options)
    spec = dict(game=game, x0=x0, runs=runs, samples=samples, seed=seed, agent=agent, adversary=adversary,
                bridge=bridge, batch=batch, proposal=proposal)
    blob = _pickled(spec)
    key = hashlib.sha256(blob).hexdigest()
    blob_ref = ray.put(blob)
    task = ray.remote(_run_batch).options(num_cpus=int(options.cpus_per_task), max_retries=int(options.max_retries),
                                          runtime_env={"env_vars": _worker_env(options.cpus_per_task)})
    pending = {}
    for block in blocks:
        todo = set(block)
        pending[task.remote(key, blob_ref, [r for r in range(runs) if r not in todo])] = len(block)
    bar = (tqdm(total=sum(pending.values()), desc=f"{game.name}: {len(blocks)} batches on Ray", unit="run",
                leave=False, dynamic_ncols=True, disable=None) if progress else None)
    t0 = time.perf_counter()
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                try:
                    part = ray.get(ref)
                except ray.exceptions.RayTaskError as e:  # the task's own error, as without Ray
                    cause = getattr(e, "cause", None)
                    if isinstance(cause, Exception):
                        raise cause from e
                    raise
                if bar is not None:
                    bar.update(pending[ref])
                    bar.set_postfix(s=f"{time.perf_counter() - t0:.0f}")
                del pending[ref]
                if on_batch is not None:
                    on_batch(part)
    finally:
        for ref in pending:  # an error: the other batches are not needed now (the stored ones stay)
            ray.cancel(ref)
        if bar is not None:
            bar.close()
