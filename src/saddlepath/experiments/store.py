"""Incremental, resumable storage of closed-loop runs (``runs.jsonl``).

Each finished batch of runs is appended as it completes (one JSON line per run,
tagged with its series).  With ``resume=True`` the runs already on disk are
skipped; because a run's randomness depends only on ``(seed, run index)``, the
completed experiment is identical to an uninterrupted one.  Final results are
always computed from the stored records, so both paths give the same numbers.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .. import random as sprandom
from ..closed_loop import Rollouts, simulate
from ..game import Game

__all__ = ["RunStore", "run_series"]


class RunStore:
    def __init__(self, out_dir: Path, resume: bool):
        self.path = Path(out_dir) / "runs.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not resume and self.path.exists():
            self.path.unlink()
        self._records: dict[str, dict[int, dict]] = {}
        self._meta: dict[str, dict] = {}
        if self.path.exists():
            text = self.path.read_text()
            if text and not text.endswith("\n"):
                # a line cut by the interruption: drop it, so the next append starts a fresh line
                text = text[: text.rfind("\n") + 1]
                self.path.write_text(text)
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

    def done(self, series: str) -> dict[int, dict]:
        return self._records.get(series, {})

    def check_meta(self, series: str, meta: dict) -> None:
        """Record the settings of a series, or refuse to mix runs made with other settings."""
        old = self._meta.get(series)
        if old is None:
            self._meta[series] = meta
            with self.path.open("a") as fh:
                fh.write(json.dumps(dict(series=series, meta=meta)) + "\n")
        elif json.loads(json.dumps(old)) != json.loads(json.dumps(meta)):
            diff = sorted(k for k in set(old) | set(meta) if old.get(k) != meta.get(k))
            raise ValueError(f"{self.path} holds runs of series {series!r} made with other settings (differing: "
                             f"{', '.join(diff)}); use another --out, or drop --resume to start afresh")

    def append(self, series: str, records: list[dict]) -> None:
        with self.path.open("a") as fh:
            for rec in records:
                rec = dict(rec, series=series)
                fh.write(json.dumps(rec) + "\n")
                self._records.setdefault(series, {})[int(rec["run"])] = rec
            fh.flush()
            os.fsync(fh.fileno())


def run_series(store: RunStore, series: str, game: Game, x0, *, runs: int, samples: int, seed: int,
               agent="saddle", adversary="saddle", bridge: bool = True, progress: bool = True,
               batch: int = 10, importance=False, report_only: bool = False) -> Rollouts:
    """Simulate (or resume) one series of runs and return it rebuilt from the store.

    With ``report_only`` nothing is simulated: the series is rebuilt from the runs already
    stored with index below ``runs`` (the progress of an unfinished experiment)."""
    from ..closed_loop import warm_start_of
    from ..policies import as_policy

    warm = warm_start_of(importance)
    meta = dict(game=game.describe(), x0=[float(v) for v in x0], samples=int(samples), seed=int(seed),
                agent=as_policy(agent, "agent").name, adversary=as_policy(adversary, "adversary").name,
                bridge=bool(bridge), importance=False if warm is None else warm.describe(),
                generator=sprandom.GENERATOR)
    done = store.done(series)
    if report_only:
        if not any(r < runs for r in done):
            raise ValueError(f"no stored runs for series {series!r} in {store.path}")
    else:
        store.check_meta(series, meta)

        def on_batch(part: Rollouts):
            recs = part.run_records()
            # wall time per run, compilation excluded
            per = (part.seconds - part.extra.get("compile_seconds", 0.0)) / max(part.runs, 1)
            for r in recs:
                r["seconds"] = per
            store.append(series, recs)

        if any(r not in done for r in range(runs)):
            simulate(game, x0, runs=runs, samples=samples, seed=seed, agent=agent, adversary=adversary,
                     bridge=bridge, progress=progress, batch=batch, on_batch=on_batch,
                     skip=[r for r in range(runs) if r in done], importance=warm)
    stored = store.done(series)
    records = [stored[r] for r in sorted(stored) if r < runs]
    ro = Rollouts.from_records(records, dict(meta, seconds=0.0), game.steps, game.n)
    ro.seconds = float(sum(r.get("seconds", 0.0) for r in records))
    return ro
