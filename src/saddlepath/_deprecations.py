"""Old spellings of the public calls: accepted with a ``DeprecationWarning`` (once per spelling and process)
that names the new one, and removed at the next minor version (docs: API reference, "Deprecation policy").

:func:`legacy` wraps a public function whose signature changed: ``inspect.signature`` shows the new
signature (the wrapper's ``__wrapped__``), and an old call is rewritten into a new one before it runs:

* arguments that used to be positional (``solve(game, x, t, 10_000, 3)``) become their keywords;
* renamed keywords (``options=`` → ``engine=``, ``x0=`` → ``x``, ``importance=`` → ``proposal=``);
* shortcuts of :class:`~saddlepath.EngineOptions` fields (``bridge=``, ``dtype=``, ``compaction=``) are
  folded into ``engine=`` (a shortcut that disagrees with a given ``engine`` is a ``ValueError``);
* run control (``batch=``, ``progress=``, ``on_batch=``, ``skip=``) is folded into ``run=RunOptions(...)``;
* ``method="exact"`` is ``method="path_integral"``.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import warnings
from collections.abc import Callable

__all__ = ["legacy", "warn_once"]

_WARNED: set[tuple[str, str]] = set()


def warn_once(where: str, old: str, new: str, stacklevel: int = 2) -> None:
    """One ``DeprecationWarning`` per ``(where, old)`` and process: ``where(old)`` is now ``where(new)``."""
    if (where, old) in _WARNED:
        return
    _WARNED.add((where, old))
    warnings.warn(f"{where}({old}) is deprecated: use {where}({new}); the old spelling goes at the next minor "
                  "version", DeprecationWarning, stacklevel=stacklevel + 1)


def legacy(*, positional: tuple[str, ...] = (), renamed: dict[str, str] | None = None,
           engine_fields: tuple[str, ...] = (), engine_options: Callable | None = None,
           run_fields: tuple[str, ...] = (), run_options: type | None = None, method: bool = False) -> Callable:
    """A decorator that accepts the old spellings of a call (module notes) and passes the new ones on:
    ``engine_options(engine, **shortcuts)`` folds the engine shortcuts, ``run_options`` is the
    :class:`~saddlepath.RunOptions` class (passed in: this module imports nothing of saddlepath's)."""
    renamed = dict(renamed or {})

    def wrap(fn: Callable) -> Callable:
        sig = inspect.signature(fn)
        leading = [p.name for p in sig.parameters.values()
                   if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
        name = fn.__name__

        @functools.wraps(fn)
        def call(*args, **kwargs):
            if len(args) > len(leading):
                extra, args = args[len(leading):], args[:len(leading)]
                if len(extra) > len(positional):
                    raise TypeError(f"{name}() takes at most {len(leading)} positional arguments "
                                    f"({len(leading) + len(extra)} given)")
                for key, value in zip(positional, extra):
                    if key in kwargs:
                        raise TypeError(f"{name}() got multiple values for argument {key!r}")
                    warn_once(name, f"..., {key} as a positional argument", f"..., {key}=...")
                    kwargs[key] = value
            for old, new in renamed.items():
                if old in kwargs:
                    if new in kwargs:
                        raise TypeError(f"{name}() got both {old!r} and its new name {new!r}")
                    warn_once(name, f"{old}=", f"{new}=")
                    kwargs[new] = kwargs.pop(old)
            shortcuts = {k: kwargs.pop(k) for k in engine_fields if k in kwargs}
            if any(v is not None for v in shortcuts.values()):
                given = {k: v for k, v in shortcuts.items() if v is not None}
                warn_once(name, ", ".join(f"{k}=" for k in given),
                          "engine=EngineOptions(" + ", ".join(f"{k}=..." for k in given) + ")")
                kwargs["engine"] = engine_options(kwargs.get("engine"), **given)
            control = {k: kwargs.pop(k) for k in run_fields if k in kwargs}
            if control:
                warn_once(name, ", ".join(f"{k}=" for k in control),
                          "run=RunOptions(" + ", ".join(f"{k}=..." for k in control) + ")")
                base = kwargs.get("run") or run_options()
                kwargs["run"] = dataclasses.replace(base, **control)
            if method and isinstance(kwargs.get("method"), str) and kwargs["method"] == "exact":
                warn_once(name, "method='exact'", "method='path_integral'")
                kwargs["method"] = "path_integral"
            return fn(*args, **kwargs)

        return call

    return wrap
