"""The engine's static options and where its work runs (devices, dtype, compiler flags)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["SCHEMES", "EngineOptions", "batch_limit", "check_scheme", "compiler_options", "device_count", "dtype_of",
           "padded_paths", "placement"]


@dataclass(frozen=True)
class EngineOptions:
    """Static choices of the engine (each distinct value compiles once)."""

    bridge: bool = True  #: Brownian-bridge exit correction (False: plain grid check, as in the paper)
    #: the time step for the game's drift: ``"heun"`` (the stochastic Heun predictor–corrector, the drift
    #: averaged over the step's two ends: weak order 2 for a constant Σ, which removes the first-order
    #: bias of a state-dependent drift) or ``"euler"`` (Euler–Maruyama, the drift at the step's start,
    #: as in the paper).  The same for a drift that does not depend on the state (docs: "The time step")
    scheme: str = "heun"
    dtype: str = "float32"  #: "float32" or "float64" (the latter enables JAX's x64 mode)
    compaction: bool = True  #: drop exited paths from the working set
    #: smallest working set per device before compaction stops: each compaction level is one more copy of the
    #: loop to compile (512 against 128: 22 % less compile time for an estimator of 10⁴ unicycle paths, 9 %
    #: more time per call; docs: Benchmarks)
    min_width: int = 512
    shrink: float = 0.5  #: each compaction level keeps this fraction of the previous width
    devices: int | None = None  #: number of local devices to shard over (None: all)
    unroll: int = 1  #: Euler steps per loop iteration (steps past T are masked)
    #: loop iterations between two counts of the alive paths (the test for the next compaction
    #: level and for the end); the steps in between run regardless, masked past T.  Results do not
    #: depend on it (tested)
    count_every: int = 8
    #: most paths per device in one compiled estimator call: an estimator over many runs (a
    #: closed-loop batch) calls it on sub-batches of whole runs.  "auto": 10240 on CPU, where a
    #: bigger working set falls out of the core's cache, no limit on GPU; None: no limit
    batch_limit: int | str | None = "auto"
    #: SIMD width (bits) XLA's CPU code generator should prefer for the compiled estimator; XLA's
    #: own default is 256, and the wider vectors pay off on a CPU with AVX-512 (a preference
    #: only: a CPU without AVX-512 keeps 256).  None: XLA's default.  Ignored on GPU.
    cpu_vector_width: int | None = 512
    #: a proposal's per-group tables read by broadcasting each group's row over its block of paths,
    #: where the batch lies in equal blocks of one group (:func:`group_block`), and compaction that
    #: keeps the blocks; False: a per-path gather and one flat working set.  Results do not depend
    #: on it (tested)
    grouped: bool = True
    #: the steps' normals pair up into the Brownian path of a grid of twice the step (Lévy's midpoint
    #: construction, :func:`saddlepath._engine.random.refined_normal_rows`): a game at ``Δ/2`` so refined
    #: draws the paths of the game at ``Δ`` on a finer grid.  The time-step check sets it; leave it off
    refined: bool = False


SCHEMES = ("heun", "euler")


def check_scheme(name: str) -> str:
    if name not in SCHEMES:
        raise ValueError(f"EngineOptions.scheme must be one of {SCHEMES}, got {name!r}")
    return name


def dtype_of(name: str):
    """The engine's JAX dtype of ``name``.  ``"float64"`` needs JAX's x64 mode, a process-wide setting:
    it is switched on when float64 is first asked for (with a warning), never at import."""
    if name == "float32":
        return jnp.float32
    if name == "float64":
        if not jax.config.jax_enable_x64:
            warnings.warn("dtype='float64' switches on JAX's x64 mode for this process "
                          "(jax.config.update('jax_enable_x64', True))", RuntimeWarning, stacklevel=3)
            jax.config.update("jax_enable_x64", True)
        return jnp.float64
    raise ValueError(f"dtype must be 'float32' or 'float64', got {name!r}")


def batch_limit(opts: EngineOptions, backend: str | None = None) -> int | None:
    """The per-device path limit of one compiled estimator call that ``opts.batch_limit`` means."""
    b = opts.batch_limit
    if b == "auto":
        return 10240 if (backend or jax.default_backend()) == "cpu" else None
    if b is None:
        return None
    if isinstance(b, str) or isinstance(b, bool) or int(b) < 1:
        raise ValueError(f"EngineOptions.batch_limit must be a positive int, 'auto' or None, got {b!r}")
    return int(b)


def compiler_options(opts: EngineOptions) -> dict | None:
    """XLA compile options that ``opts`` asks for (pass to ``jax.jit(..., compiler_options=...)``)."""
    width = opts.cpu_vector_width
    if width is None:
        return None
    if isinstance(width, bool) or not isinstance(width, int) or width not in (128, 256, 512):
        raise ValueError(f"EngineOptions.cpu_vector_width must be 128, 256, 512 or None, got {width!r}")
    return {"xla_cpu_prefer_vector_width": width}


def device_count(opts: EngineOptions) -> int:
    n = len(jax.devices())
    return n if opts.devices is None else max(1, min(n, int(opts.devices)))


def placement(opts: EngineOptions) -> jax.sharding.Sharding:
    """Where an estimator's inputs live: replicated over the engine's devices (one device: that one)."""
    devs = jax.devices()[:device_count(opts)]
    if len(devs) == 1:
        return jax.sharding.SingleDeviceSharding(devs[0])
    return NamedSharding(Mesh(np.asarray(devs), ("paths",)), PartitionSpec())


def padded_paths(paths: int, opts: EngineOptions) -> int:
    """``paths`` rounded up to a multiple of the device count (the engine's batch size)."""
    ndev = device_count(opts)
    return -(-int(paths) // ndev) * ndev
