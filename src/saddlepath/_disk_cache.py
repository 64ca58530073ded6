"""The persistent compilation cache: XLA executables kept on disk, so that a new process does not
compile what an earlier one compiled.

``import saddlepath`` points JAX's own persistent cache (``jax_compilation_cache_dir``) at a
directory of the user's cache folder, one subdirectory per host CPU (an executable compiled for
one CPU's instruction set must not run on another)::

    $SADDLEPATH_CACHE_DIR  or  $XDG_CACHE_HOME/saddlepath/jax  or  ~/.cache/saddlepath/jax
        └── cpu-<model>-<hash of its feature flags>/

* ``SADDLEPATH_CACHE=off`` leaves JAX's cache alone (off, unless you turned it on yourself);
* a cache you set yourself (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config.update(
  "jax_compilation_cache_dir", ...)`` before ``import saddlepath``) is kept;
* a directory that cannot be created or written to gives one warning, and saddlepath runs
  without the cache; a write that fails later (a full disk) is a warning of JAX's, and the
  program carries on with the executable it compiled.

The cache is bounded (:data:`MAX_BYTES`, least recently used entries evicted) and locked with a
file lock, so processes that share it (Ray workers, pytest-xdist) read whole entries only.
What invalidates an entry: a new jax or jaxlib (their versions are part of JAX's key), a change in
saddlepath or in your game that changes a compiled program (the program is part of the key), new
``XLA_FLAGS`` (such as another host-device count), another CPU (another subdirectory).
"""

from __future__ import annotations

import hashlib
import os
import platform
import re
import shutil
import tempfile
import warnings
from pathlib import Path

__all__ = ["MAX_BYTES", "MIN_COMPILE_SECONDS", "configure", "clear", "info", "location"]

#: the cache's bound in bytes; past it JAX evicts the least recently used entries
MAX_BYTES = 4 * 1024**3
#: programs that compile faster than this are not written (reading an entry costs a few ms)
MIN_COMPILE_SECONDS = 0.1

_state: dict = dict(enabled=False, owner=None, path=None, reason="not configured")


def cpu_tag() -> str:
    """``cpu-<model>-<8 hex digits>``: the host CPU's model and a hash of its feature flags."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                fields.setdefault(key.strip(), value.strip())  # the first processor's values
    except OSError:
        pass
    model = fields.get("model name") or fields.get("Model") or platform.processor() or platform.machine()
    flags = " ".join(sorted((fields.get("flags") or fields.get("Features") or "").split()))
    slug = re.sub(r"[^A-Za-z0-9]+", "-", model).strip("-").lower()[:40] or "unknown"
    digest = hashlib.sha256(f"{platform.machine()} {flags}".encode()).hexdigest()[:8]
    return f"cpu-{slug}-{digest}"


def root() -> Path:
    """The cache's root folder (before the per-CPU subdirectory), from the environment."""
    explicit = os.environ.get("SADDLEPATH_CACHE_DIR")
    if explicit:
        return Path(explicit).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "saddlepath" / "jax"


def location() -> Path | None:
    """The directory JAX's persistent cache uses now (saddlepath's or yours), or ``None`` when off."""
    return Path(_state["path"]) if _state["path"] else None


def _writable(path: Path) -> str | None:
    """``None`` if ``path`` can be created and written to, else why not."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
            pass
    except OSError as e:
        return f"{type(e).__name__}: {e}"
    return None


def configure() -> None:
    """Turn JAX's persistent compilation cache on in saddlepath's directory (module notes); called
    once by ``import saddlepath``, before anything compiles."""
    import jax

    user_dir = jax.config.jax_compilation_cache_dir
    if user_dir:
        _state.update(enabled=True, owner="user", path=str(user_dir), reason="set by the user")
        return
    if os.environ.get("SADDLEPATH_CACHE", "on").strip().lower() in ("off", "0", "false", "no"):
        _state.update(enabled=False, owner=None, path=None, reason="SADDLEPATH_CACHE=off")
        return
    path = root() / cpu_tag()
    problem = _writable(path)
    if problem is not None:
        warnings.warn(f"saddlepath: the compilation cache directory {path} cannot be used ({problem}); "
                      "running without a persistent compilation cache (set SADDLEPATH_CACHE_DIR to a writable "
                      "directory, or SADDLEPATH_CACHE=off to silence this)", RuntimeWarning, stacklevel=3)
        _state.update(enabled=False, owner=None, path=None, reason=f"not writable: {problem}")
        return
    try:
        import filelock  # noqa: F401  (JAX's bounded cache locks its directory with it)
        max_size = MAX_BYTES
    except ImportError:  # pragma: no cover - a declared dependency
        max_size = -1
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    if "JAX_COMPILATION_CACHE_MAX_SIZE" not in os.environ:
        jax.config.update("jax_compilation_cache_max_size", max_size)
    jax.config.update("jax_compilation_cache_dir", str(path))
    _state.update(enabled=True, owner="saddlepath", path=str(path), reason="on")


def _entries(path: Path) -> list[Path]:
    return [p for p in path.glob("*-cache") if p.is_file()] if path.is_dir() else []


def info() -> dict:
    """The persistent cache: whether it is on, whose it is, its directory, entries and bytes."""
    path = location()
    files = _entries(path) if path else []
    size = 0
    for p in files:
        try:
            size += p.stat().st_size
        except OSError:  # evicted meanwhile by another process
            pass
    return dict(enabled=bool(_state["enabled"]), owner=_state["owner"], path=None if path is None else str(path),
                reason=_state["reason"], entries=len(files), bytes=size, max_bytes=MAX_BYTES)


def clear(everything: bool = False) -> dict:
    """Delete the cache's entries (this CPU's subdirectory; ``everything``: every CPU's, the whole root).

    Only saddlepath's own directory is cleared, never one you set for JAX yourself.  Returns the
    entries and bytes removed."""
    target = root() if everything else root() / cpu_tag()
    before = [p for p in target.rglob("*") if p.is_file()] if target.is_dir() else []
    size = sum(p.stat().st_size for p in before if p.exists())
    if target.is_dir():
        shutil.rmtree(target, ignore_errors=True)
    if not everything and _state["owner"] == "saddlepath":
        target.mkdir(parents=True, exist_ok=True)  # the running process keeps writing here
    return dict(path=str(target), files=len([p for p in before if p.name.endswith("-cache")]), bytes=size)
