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
        if self.path.exists():
            with self.path.open() as fh:
                for line in fh:
                    line = line.strip()
                    if not line:
                        continue
                    try:
                        rec = json.loads(line)
                    except json.JSONDecodeError:  # a line cut by the interruption
                        continue
                    self._records.setdefault(rec["series"], {})[int(rec["run"])] = rec

    def done(self, series: str) -> dict[int, dict]:
        return self._records.get(series, {})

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
               batch: int = 10, importance: bool = False, report_only: bool = False) -> Rollouts:
    """Simulate (or resume) one series of runs and return it rebuilt from the store.

    With ``report_only`` nothing is simulated: the series is rebuilt from the runs already
    stored (the progress of an unfinished experiment; its ``runs`` says how many)."""
    done = store.done(series)
    if report_only:
        runs = len([r for r in done if r < runs])
        if runs == 0:
            raise ValueError(f"no stored runs for series {series!r} in {store.path}")
    meta_seconds = sum(r.get("seconds", 0.0) for r in done.values())
    todo = [r for r in range(runs) if r not in done]
    parts_seconds = []

    def on_batch(part: Rollouts):
        recs = part.run_records()
        # wall time per run, compilation excluded (reported once per series in results.json)
        per = (part.seconds - part.extra.get("compile_seconds", 0.0)) / max(part.runs, 1)
        for r in recs:
            r["seconds"] = per
        parts_seconds.append(part.seconds)
        store.append(series, recs)

    if todo and not report_only:
        simulate(game, x0, runs=runs, samples=samples, seed=seed, agent=agent, adversary=adversary, bridge=bridge,
                 progress=progress, batch=batch, on_batch=on_batch, skip=[r for r in range(runs) if r in done],
                 importance=importance)
    records = [store.done(series)[r] for r in sorted(store.done(series)) if r < runs][:runs]
    from ..policies import as_policy

    meta = dict(game=game.describe(), samples=samples, seed=seed, agent=as_policy(agent, "agent").name,
                adversary=as_policy(adversary, "adversary").name, bridge=bridge,
                seconds=meta_seconds + sum(parts_seconds))
    ro = Rollouts.from_records(records, meta, game.steps, game.n)
    ro.seconds = float(sum(r.get("seconds", 0.0) for r in records))
    return ro
