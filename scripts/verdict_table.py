"""The reliability verdict's tables (issue 28, docs/results.md "Reliability verdict").

    nice .venv/bin/python scripts/verdict_table.py [--seeds 8] [--out docs/results/verdict] [--skip-auto-samples]

1. References at the Experiment 1 start (γ² = 2 and 7, x0 = START["unicycle"]): 10⁶ paths each, in
   10 batches of 10⁵, pooled (:func:`saddlepath._estimate.verdict.pool`), from a well-placed
   sampler: the refined minimum-action plan of the first automatic importance sampling
   (``AutoImportance(choice="ess")``, refinement seed 1000); two independent references beside it
   (refinement seed 2000, and the risk experiments' tracking proposal).
2. For seeds 0–7 at 10⁴ samples: the default ``solve`` (``proposal="auto"``), ``proposal=None`` and
   ``samples="auto"`` (default budget 10⁶ paths): the verdict, P*_fail and u* with their reported
   standard errors, z-scores against the reference in units of the estimate's own standard error,
   and whether the row is "flagged or within 4 standard errors" for P* and every component of u*.
3. Pursuit–evasion start (default solve) against the PDE; the Experiment 2 start (plain and auto);
   the chance-constraint γ² = 7 targets 0.05 and 0.1 (η = 0.6843, 0.6756) replayed: what the first
   automatic importance sampling chose there and what the verdict-based choice and the default
   solve say now, with 20 closed-loop runs at 300 samples per decision.

Writes ``results.json`` in ``--out`` (the references are cached in ``reference.json`` there) and
prints the Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
import warnings
from pathlib import Path

import numpy as np

import saddlepath as sp
from saddlepath import examples
from saddlepath._engine import random as sprandom
from saddlepath._engine.options import EngineOptions
from saddlepath._estimate.estimates import Estimates
from saddlepath._estimate.verdict import Batch, judge, pool
from saddlepath._planning.auto import AUTO_V1, AutoImportance, auto_proposal
from saddlepath.experiments.pde_validation import saddle_failure_pair
from saddlepath.experiments.predicted import tracking
from saddlepath.importance.solve import proposal_batch

X0 = np.asarray(examples.START["unicycle"], float)
Z_MAX = 4.0


def cpu() -> str:
    out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    return next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), "?")


def _summary(b: Batch) -> dict:
    r = b.res
    return dict(samples=b.samples, log_xi=float(r.log_xi[0]), log_xi_se=float(r.rel_se[0]), ess=float(r.ess[0]),
                p_fail=float(r.p_fail[0]), p_fail_se=float(r.p_fail_se[0]), u=np.asarray(r.u[0]).tolist(),
                u_se=np.asarray(r.u_se[0]).tolist(), pareto_k=float(r.pareto_k[0]))


def reference(game, prop, seed0: int, batches: int = 10, samples: int = 100_000) -> dict:
    """``batches`` batches of ``samples`` paths under ``prop`` (keys of seeds seed0, seed0+1, ...), pooled,
    with the replicate standard error of the pooled P* and u* (the batches' spread)."""
    t = time.perf_counter()
    opts = EngineOptions()
    parts = []
    for b in range(batches):
        res, est = proposal_batch(game, X0, 0, samples, opts, sprandom.seed_key(seed0 + b, sprandom.Stream.SOLVE), prop)
        parts.append(Batch.of("reference", res, samples, est.lam))
    pooled = pool(parts)
    lx = np.asarray([p.log_xi for p in parts])
    c = np.exp(lx - lx.max())
    c = (c / c.sum())[:, None]  # each batch's share of the pooled weight (equal batch sizes)
    rep = {}
    for name in ("p_fail", "u"):  # batch means of a ratio: √(K/(K−1) Σ c_j² (θ_j − θ)²)
        theta = np.stack([p.value(name) for p in parts])
        rep[name] = np.sqrt(batches / (batches - 1) * np.sum(c**2 * (theta - pooled.value(name)) ** 2, axis=0))
    rep = {"p_fail": float(rep["p_fail"][0]), "u": rep["u"].tolist()}
    return dict(_summary(pooled), replicate_p_fail_se=rep["p_fail"], replicate_u_se=rep["u"],
                batches=[_summary(p) for p in parts], seconds=time.perf_counter() - t)


def references(out: Path) -> dict:
    path = out / "reference.json"
    if path.exists():
        return json.loads(path.read_text())
    refs = {}
    for g2 in (2.0, 7.0):
        game = examples.unicycle(gamma2=g2)
        entry = {}
        for seed in (1000, 2000):
            plan = auto_proposal(game, X0, 0, seed=seed, settings=AutoImportance(choice="ess"))
            entry[f"plan{seed}"] = reference(game, plan.proposal, seed)
        entry["tracking100"] = reference(game, tracking(game, X0), 3000)
        refs[f"{g2:g}"] = entry
        print(f"reference γ²={g2:g}: " + "; ".join(f"{k}: P*={v['p_fail']:.4f}±{v['p_fail_se']:.4f} "
                                                   f"u={np.round(v['u'], 3)}±{np.round(v['u_se'], 3)}"
                                                   for k, v in entry.items()), flush=True)
    path.write_text(json.dumps(refs, indent=1))
    return refs


def reference_verdicts(refs: dict) -> dict:
    """Each reference judged against the other two (the verdict's rules on their pooled numbers)."""
    out = {}
    for g2, entry in refs.items():
        batches = {}
        for name, v in entry.items():
            a = lambda *z: np.asarray([z], float)  # noqa: E731
            res = Estimates(log_xi=np.asarray([v["log_xi"]]), rel_se=np.asarray([v["log_xi_se"]]),
                            ess=np.asarray([v["ess"]]), m=a(*v["u"]), u=a(*v["u"]), u_se=a(*v["u_se"]), v=a(*v["u"]),
                            v_se=a(*v["u_se"]), p_fail=np.asarray([v["p_fail"]]), p_fail_se=np.asarray([v["p_fail_se"]]),
                            exit_fraction=np.asarray([0.5]), nonfinite=np.asarray([0]),
                            pareto_k=np.asarray([v["pareto_k"]]))
            batches[name] = Batch(name, res, v["samples"], 0.0)
        out[g2] = {name: dict(reliable=(vd := judge(b, [c for c in batches.values() if c is not b])).reliable,
                              failed=vd.failed, outcomes=[(c["sampler"], c["outcome"], round(c["max_abs_z"], 2))
                                                          for c in vd.diagnostics["agreement"]["checks"]])
                   for name, b in batches.items()}
    return out


def _solve(game, x, **kw):
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sol = sp.solve(game, x, **kw)
    return sol, time.perf_counter() - t, [str(w.message) for w in caught if "unreliable estimate" in str(w.message)]


def row(sol, seconds: float, ref: dict) -> dict:
    """One table row: the verdict, the numbers, their z-scores against the reference (own errors)."""
    z_p = (sol.failure_probability - ref["p_fail"]) / sol.failure_probability_stderr
    z_u = ((sol.u - np.asarray(ref["u"])) / sol.u_stderr).tolist()
    covered = bool(max(abs(z_p), *map(abs, z_u)) <= Z_MAX)
    d = sol.diagnostics
    return dict(reliable=sol.reliable, failed=d.get("failed", []), method=(sol.importance or {}).get("method", "plain"),
                chosen=((sol.importance or {}).get("choice") or {}).get("chosen"), samples=sol.samples,
                p_fail=sol.failure_probability, p_fail_se=sol.failure_probability_stderr, u=sol.u.tolist(),
                u_se=sol.u_stderr.tolist(), z_p=float(z_p), z_u=z_u, covered=covered,
                ok=bool(covered or not sol.reliable), pareto_k=d.get("tail", {}).get("pareto_k"), ess=sol.ess,
                seconds=seconds, samples_auto=d.get("samples_auto"),
                batch_p_fail_se=d.get("batch_stderr", {}).get("p_fail_se"))


def exp1(refs: dict, seeds: int, auto_samples: bool) -> dict:
    out = {}
    for g2 in (2.0, 7.0):
        game = examples.unicycle(gamma2=g2)
        ref = refs[f"{g2:g}"]["plan1000"]
        modes = {"default": dict(samples=10_000), "plain": dict(samples=10_000, proposal=None)}
        if auto_samples:
            modes["samples_auto"] = dict(samples="auto")
        rows = {m: [] for m in modes}
        for seed in range(seeds):
            for mode, kw in modes.items():
                sol, sec, _ = _solve(game, X0, seed=seed, **kw)
                rows[mode].append(dict(row(sol, sec, ref), seed=seed))
                r = rows[mode][-1]
                print(f"γ²={g2:g} seed {seed} {mode:12s} reliable={r['reliable']!s:5s} P*={r['p_fail']:.3f}±"
                      f"{r['p_fail_se']:.3f} (z {r['z_p']:+.1f}) u={np.round(r['u'], 3)} z_u={np.round(r['z_u'], 1)} "
                      f"ok={r['ok']} {sec:.1f}s {r['failed']}", flush=True)
        out[f"{g2:g}"] = rows
    return out


def pursuit_evasion() -> dict:
    game = examples.pursuit_evasion()
    x = np.asarray(examples.START["pursuit-evasion"], float)
    sol, sec, _ = _solve(game, x, samples=10_000, seed=0)
    fine, coarse = saddle_failure_pair(game, x, h=0.02)
    ref, err = 2 * fine - coarse, abs(fine - coarse)
    z = (sol.failure_probability - ref) / np.hypot(sol.failure_probability_stderr, err)
    return dict(reliable=sol.reliable, pareto_k=sol.diagnostics["tail"]["pareto_k"], method=sol.importance["method"],
                p_fail=sol.failure_probability, p_fail_se=sol.failure_probability_stderr, pde=ref, pde_error=err,
                z=float(z), ess=sol.ess, seconds=sec, verdict=str(sol).splitlines()[-1])


def exp2() -> dict:
    game = examples.unicycle(gamma2=3.0, eta=1.0)
    out = {}
    for name, kw in (("plain", dict(proposal=None)), ("default", {})):
        sol, sec, caught = _solve(game, X0, samples=10_000, seed=0, **kw)
        out[name] = dict(reliable=sol.reliable, failed=sol.diagnostics["failed"],
                         pareto_k=sol.diagnostics["tail"]["pareto_k"], ess=sol.ess, p_fail=sol.failure_probability,
                         p_fail_se=sol.failure_probability_stderr, u=sol.u.tolist(), u_se=sol.u_stderr.tolist(),
                         chosen=((sol.importance or {}).get("choice") or {}).get("chosen"), seconds=sec,
                         warnings=caught)
        print(f"Exp2 {name}: reliable={sol.reliable} {sol.diagnostics['failed']} k̂={out[name]['pareto_k']} "
              f"ESS={sol.ess:.1f} P*={sol.failure_probability:.3f}±{sol.failure_probability_stderr:.3f}", flush=True)
    return out


def chance_constraint(runs: int) -> dict:
    game = examples.unicycle(gamma2=7.0)
    out = {}
    for target, eta in ((0.05, 0.6843), (0.1, 0.6756)):
        g = game.replace(eta=eta)
        old = auto_proposal(g, X0, 0, seed=0, settings=AUTO_V1)
        new = auto_proposal(g, X0, 0, seed=0)
        sol, sec, _ = _solve(g, X0, samples=10_000, seed=0)
        t = time.perf_counter()
        ro = sp.simulate(g, X0, runs=runs, samples=300, seed=0, run=sp.RunOptions(progress=False))
        lo, hi = ro.ci
        out[f"{target:g}"] = dict(
            eta=eta, v1_method=old.method, v1_pilot_ess_fraction=old.pilot_ess_fraction,
            v1_plan_ess_fraction=old.ess_fraction, method=new.method, chosen=new.choice.get("chosen"),
            reason=new.choice.get("reason"),
            verdicts={k: dict(reliable=v["reliable"], failed=v["failed"], pareto_k=v["tail"]["pareto_k"])
                      for k, v in new.choice.get("verdicts", {}).items()},
            solve=dict(reliable=sol.reliable, failed=sol.diagnostics["failed"], p_fail=sol.failure_probability,
                       p_fail_se=sol.failure_probability_stderr, pareto_k=sol.diagnostics["tail"]["pareto_k"],
                       seconds=sec),
            closed_loop=dict(runs=runs, samples=300, failure_probability=ro.failure_probability, ci=[lo, hi],
                             method=ro.extra.get("auto", {}).get("method"), heavy_tail_share=ro.heavy_tail_share,
                             seconds=time.perf_counter() - t))
        print(f"chance constraint target {target}: {json.dumps(out[f'{target:g}'], default=str)}", flush=True)
    return out


def predictions() -> dict:
    """The README's "exact saddle point" column, judged: one 10⁶-path solve per game with the risk
    experiments' tracking proposal (what ``experiments.predicted`` computes there), with its verdict."""
    out = {}
    for name, game in (("exp1-g2", examples.unicycle(gamma2=2.0)), ("exp1-g7", examples.unicycle(gamma2=7.0)),
                       ("exp2", examples.unicycle(gamma2=3.0, eta=1.0))):
        sol, sec, caught = _solve(game, X0, samples=1_000_000, seed=0, proposal=tracking(game, X0))
        out[name] = dict(reliable=sol.reliable, failed=sol.diagnostics["failed"], p_fail=sol.failure_probability,
                         p_fail_se=sol.failure_probability_stderr,
                         batch_p_fail_se=sol.diagnostics["batch_stderr"]["p_fail_se"],
                         pareto_k=sol.diagnostics["tail"]["pareto_k"], ess=sol.ess, seconds=sec, warnings=caught)
        print(f"prediction {name}: {json.dumps(out[name], default=str)}", flush=True)
    return out


def _cell(r: dict) -> str:
    verdict = "reliable" if r["reliable"] else "**flagged** (" + ", ".join(r["failed"]) + ")"
    return (f"{verdict}; P* {r['p_fail']:.3f} ± {r['p_fail_se']:.3f}; z ({r['z_p']:+.1f}, {r['z_u'][0]:+.1f}, "
            f"{r['z_u'][1]:+.1f}){'' if r['ok'] else ' **NOT COVERED**'}")


def markdown(res: dict) -> str:
    """Per γ²: one row per seed, one column per mode (the verdict; P*_fail ± its reported error; the
    z-scores of P*, u*_1, u*_2 against the reference in the estimate's own errors; seconds)."""
    lines = []
    for g2, modes in res["exp1"].items():
        ref = res["references"][g2]["plan1000"]
        lines.append(f"\nγ² = {g2}: reference P* = {ref['p_fail']:.4f} ± {ref['p_fail_se']:.4f}, u* = "
                     f"({ref['u'][0]:.3f} ± {ref['u_se'][0]:.3f}, {ref['u'][1]:.3f} ± {ref['u_se'][1]:.3f})\n")
        names = list(modes)
        lines.append("| seed | " + " | ".join(names) + " |")
        lines.append("|---|" + "---|" * len(names))
        for i in range(len(modes[names[0]])):
            cells = []
            for m in names:
                r = modes[m][i]
                extra = f"; {r['samples']} paths" if m == "samples_auto" else ""
                cells.append(_cell(r) + f"; {r['seconds']:.1f} s{extra}")
            lines.append(f"| {i} | " + " | ".join(cells) + " |")
        for m in names:
            rows = modes[m]
            lines.append(f"\n{m}: {sum(not r['reliable'] for r in rows)} of {len(rows)} flagged, "
                         f"{sum(r['ok'] for r in rows)} of {len(rows)} flagged or within {Z_MAX:g} SE; median "
                         f"{np.median([r['seconds'] for r in rows]):.1f} s")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--out", type=Path, default=Path("docs/results/verdict"))
    ap.add_argument("--skip-auto-samples", action="store_true")
    ap.add_argument("--runs", type=int, default=20, help="closed-loop runs per chance-constraint target")
    ap.add_argument("--sections", default="exp1,pe,exp2,chance,predictions",
                    help="comma-separated sections to (re)compute, the others kept from results.json ('none': "
                         "print the tables of results.json)")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    sections = set(a.sections.split(","))
    t = time.perf_counter()
    path = a.out / "results.json"
    res = json.loads(path.read_text()) if path.exists() else {}
    res.update(cpu=cpu(), command="nice .venv/bin/python scripts/verdict_table.py", references=references(a.out))
    res["reference_verdicts"] = reference_verdicts(res["references"])
    print("reference verdicts:", json.dumps(res["reference_verdicts"]), flush=True)
    if not isinstance(res.get("seconds"), dict):
        res["seconds"] = {}
    for name, key, fn in (("exp1", "exp1", lambda: exp1(res["references"], a.seeds, not a.skip_auto_samples)),
                          ("pe", "pursuit_evasion", pursuit_evasion), ("exp2", "exp2", exp2),
                          ("chance", "chance_constraint", lambda: chance_constraint(a.runs)),
                          ("predictions", "predictions", predictions)):
        if name in sections:
            res[key] = fn()
            res["seconds"][key] = time.perf_counter() - t
            path.write_text(json.dumps(res, indent=1, default=str))
    path.write_text(json.dumps(res, indent=1, default=str))
    if "exp1" in res:
        print(markdown(res))
    print(json.dumps({k: res[k] for k in ("pursuit_evasion", "exp2", "chance_constraint", "predictions") if k in res},
                     indent=1, default=str))


if __name__ == "__main__":
    main()
