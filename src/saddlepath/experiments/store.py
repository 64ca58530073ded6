"""Incremental, resumable storage of closed-loop runs (``runs.jsonl.gz``).

Each finished batch of runs is appended as it completes: one JSON line per run, tagged
with its series, the batch compressed as one gzip member (concatenated members are one
valid gzip file, so appending needs no rewrite).  A member cut by an interruption is
dropped before the next append.  A plain ``runs.jsonl`` from before compression is read
too, and moved into the compressed file at the first write.  With ``resume=True`` the runs
already on disk are skipped; because a run's randomness depends only on
``(seed, run index)``, the completed experiment is identical to an uninterrupted one.
Final results are always computed from the stored records, so both paths give the same
numbers.
"""

from __future__ import annotations

import gzip
import json
import os
import zlib
from pathlib import Path

from .._closed_loop.run_options import RunOptions
from .._closed_loop.simulate import Rollouts, resolve_proposal, simulate
from .._engine import random as sprandom
from .._engine.options import EngineOptions
from ..game import Game
from ..policies import as_policy
from .ray_runner import RayOptions, simulate_on_ray

__all__ = ["RunStore", "run_series", "STORE_NAME", "LEGACY_NAME"]

STORE_NAME = "runs.jsonl.gz"
LEGACY_NAME = "runs.jsonl"


def _whole_members(data: bytes) -> tuple[bytes, int]:
    """The decompressed text of the complete gzip members at the start of ``data``, and their length."""
    try:
        return gzip.decompress(data), len(data)
    except (EOFError, OSError, zlib.error):
        pass
    # an interrupted append left a cut member at the end: keep the members before it
    view, pos, chunks = memoryview(data), 0, []
    while pos < len(data):
        member = zlib.decompressobj(wbits=31)
        try:
            text = member.decompress(view[pos:])
        except zlib.error:
            break
        if not member.eof:
            break
        chunks.append(text)
        pos = len(data) - len(member.unused_data)
    return b"".join(chunks), pos


def _whole_lines(text: str) -> str:
    """``text`` without a last line cut by an interruption."""
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    return text


class RunStore:
    """The runs of one experiment folder, by series and run index, with each series' settings."""

    def __init__(self, out_dir: Path, resume: bool, ray: RayOptions | None = None):
        out_dir = Path(out_dir)
        #: where this folder's series run: on Ray with these options, or in this process (``None``)
        self.ray = ray
        self.path = out_dir / STORE_NAME
        self.legacy_path = out_dir / LEGACY_NAME
        out_dir.mkdir(parents=True, exist_ok=True)
        if not resume:
            for path in (self.path, self.legacy_path):
                if path.exists():
                    path.unlink()
        self._records: dict[str, dict[int, dict]] = {}
        self._meta: dict[str, dict] = {}
        # bytes of whole members in the compressed file; anything after them is cut off before writing
        self._whole_bytes = 0
        if self.legacy_path.exists():
            self._read(_whole_lines(self.legacy_path.read_text()))
        if self.path.exists():
            data, self._whole_bytes = _whole_members(self.path.read_bytes())
            self._read(_whole_lines(data.decode()))

    @staticmethod
    def exists_in(out_dir: Path) -> bool:
        """Whether ``out_dir`` holds a run store (compressed or legacy plain)."""
        return any((Path(out_dir) / name).exists() for name in (STORE_NAME, LEGACY_NAME))

    def _read(self, text: str) -> None:
        for line in text.splitlines():
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if "meta" in rec:
                self._meta[rec["series"]] = rec["meta"]
            else:
                self._records.setdefault(rec["series"], {})[int(rec["run"])] = rec

    def _prepare_write(self) -> None:
        """Before the first write: drop a cut member, and move a legacy plain store into the compressed file."""
        if self.path.exists() and self.path.stat().st_size > self._whole_bytes:
            with self.path.open("r+b") as fh:
                fh.truncate(self._whole_bytes)
        if self.legacy_path.exists():
            legacy = _whole_lines(self.legacy_path.read_text()).encode()
            rest = self.path.read_bytes() if self.path.exists() else b""
            tmp = self.path.with_name(self.path.name + ".tmp")
            with tmp.open("wb") as fh:
                fh.write(gzip.compress(legacy, compresslevel=9, mtime=0) + rest)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
            self.legacy_path.unlink()
            self._whole_bytes = self.path.stat().st_size

    def _write(self, lines: list[str]) -> None:
        """Append ``lines`` as one gzip member, synced to disk."""
        self._prepare_write()
        member = gzip.compress("".join(line + "\n" for line in lines).encode(), compresslevel=9, mtime=0)
        with self.path.open("ab") as fh:
            fh.write(member)
            fh.flush()
            os.fsync(fh.fileno())
        self._whole_bytes += len(member)

    def done(self, series: str) -> dict[int, dict]:
        return self._records.get(series, {})

    def drop(self, names) -> list[str]:
        """Remove the given series (runs and settings) from the store, rewriting it as one member:
        for series superseded by new settings, whose runs stay in the repository's history."""
        names = set(names) & (set(self._records) | set(self._meta))
        if not names:
            return []
        self._prepare_write()
        text = _whole_lines(gzip.decompress(self.path.read_bytes()).decode()) if self.path.exists() else ""
        keep = [line for line in text.splitlines() if line.strip() and json.loads(line).get("series") not in names]
        tmp = self.path.with_name(self.path.name + ".tmp")
        data = gzip.compress("".join(line + "\n" for line in keep).encode(), compresslevel=9, mtime=0)
        tmp.write_bytes(data)
        os.replace(tmp, self.path)
        self._whole_bytes = len(data)
        for name in names:
            self._records.pop(name, None)
            self._meta.pop(name, None)
        return sorted(names)

    def check_meta(self, series: str, meta: dict, ignore: tuple[str, ...] = ()) -> None:
        """Record the settings of a series, or refuse to mix runs made with other settings (the keys
        in ``ignore`` excepted)."""
        old = self._meta.get(series)
        if old is None:
            self._meta[series] = meta
            self._write([json.dumps(dict(series=series, meta=meta))])
            return
        old, new = ({k: v for k, v in json.loads(json.dumps(m)).items() if k not in ignore} for m in (old, meta))
        if old != new:
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise ValueError(f"{self.path} holds runs of series {series!r} made with other settings (differing: "
                             f"{', '.join(diff)}); use another --out, or drop --resume to start afresh")

    def append(self, series: str, records: list[dict]) -> None:
        lines = []
        for rec in records:
            rec = dict(rec, series=series)
            lines.append(json.dumps(rec))
            self._records.setdefault(series, {})[int(rec["run"])] = rec
        self._write(lines)


def run_series(store: RunStore, series: str, game: Game, x0, *, runs: int, samples: int, seed: int,
               agent="saddle", adversary="saddle", bridge: bool = True, progress: bool = True,
               batch: int = 10, proposal=None, report_only: bool = False,
               ray: RayOptions | None = None, thin: bool = False) -> Rollouts:
    """Simulate (or resume) one series of runs and return it rebuilt from the store.

    With ``report_only`` nothing is simulated: the series is rebuilt from the runs already
    stored with index below ``runs`` (the progress of an unfinished experiment).  With ``ray``
    (default: the store's own, ``RunStore(..., ray=settings.ray_options)``) each missing batch of
    run indices is one Ray task, and the batches are stored as they finish (see
    :mod:`saddlepath.experiments.ray_runner`); the same batches are simulated either way, so the
    stored runs are the same.  ``thin=True`` stores the runs without their paths and with each
    decision's ESS rounded to an integer (for series no figure draws: the path is most of a record,
    and the ESS's decimals most of the rest)."""
    warm = resolve_proposal(proposal)
    # (the stored key is still "importance": the committed stores' runs must keep matching)
    meta = dict(game=game.describe(), x0=[float(v) for v in x0], samples=int(samples), seed=int(seed),
                agent=as_policy(agent, "agent").name, adversary=as_policy(adversary, "adversary").name,
                bridge=bool(bridge), importance=False if warm is None else warm.describe(),
                generator=sprandom.GENERATOR, scheme=EngineOptions().scheme)
    done = store.done(series)
    if report_only:
        if not any(r < runs for r in done):
            raise ValueError(f"no stored runs for series {series!r} in {store.path}")
    else:
        # the settings must match; a series stored whole, which gains no run, may come from an older
        # generator (its runs are rebuilt as they are: nothing is mixed)
        complete = all(r in done for r in range(runs))
        store.check_meta(series, meta, ignore=("generator", "scheme") if complete else ())

        def on_batch(part: Rollouts):
            recs = part.run_records()
            # wall time per run, compilation excluded
            per = (part.seconds - part.extra.get("compile_seconds", 0.0)) / max(part.runs, 1)
            for r in recs:
                r["seconds"] = per
                if thin:
                    r.pop("trajectory", None)
                    r["ess"] = [None if e is None else int(round(e)) for e in r["ess"]]
            store.append(series, recs)

        skip = [r for r in range(runs) if r in done]
        ray = ray if ray is not None else store.ray
        if len(skip) < runs and ray is not None:
            simulate_on_ray(ray, game, x0, runs=runs, samples=samples, seed=seed, agent=agent, adversary=adversary,
                            bridge=bridge, batch=batch, proposal=warm, skip=skip, on_batch=on_batch,
                            progress=progress)
        elif len(skip) < runs:
            simulate(game, x0, runs=runs, samples=samples, seed=seed, agent=agent, adversary=adversary,
                     engine=EngineOptions(bridge=bridge), proposal=warm,
                     run=RunOptions(batch=batch, progress=progress, on_batch=on_batch, skip=skip))
    stored = store.done(series)
    # a record may lack its trajectory: the committed stores keep none where no figure draws the paths;
    # the start state stands in for it (no result is computed from trajectories)
    records = [stored[r] if "trajectory" in stored[r] else dict(stored[r], trajectory=[meta["x0"]])
               for r in sorted(stored) if r < runs]
    ro = Rollouts.from_records(records, dict(meta, seconds=0.0), game.steps, game.n)
    ro.seconds = float(sum(r.get("seconds", 0.0) for r in records))
    return ro
