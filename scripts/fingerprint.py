"""Bit-level fingerprint of saddlepath's numbers, to check that a refactoring changes none of them.

    python scripts/fingerprint.py OUT.json          # compute and write
    python scripts/fingerprint.py OUT.json euler    # the same with the engine's Euler step (issue 35's default
                                                    # is Heun's; Euler's numbers must be the old ones)
    python scripts/fingerprint.py A.json B.json     # compare two fingerprints (exit 1 on any difference)

The cases: ``solve`` on both examples (plain and with a fixed proposal), an importance-sampled
closed loop, a 20-run pursuit–evasion sweep over two r_v, and the PDE value map.  Arrays are
compared by the SHA-256 of their bytes, scalars by ``repr``: equal means bit-identical.

``solve`` defaults to ``proposal="auto"`` since issue 28, so the plain cases pass ``proposal=None``.
A solution's reliability verdict (``reliable``, ``diagnostics``, its warnings, and the error bars it
widens where it fails) is new with issue 28 and not part of the fingerprint: the standard errors
compared are the batch's own (``diagnostics["batch_stderr"]``), so a fingerprint of the code before
the verdict compares equal.
"""

from __future__ import annotations

import hashlib
import json
import sys

import numpy as np


def _digest(value) -> str:
    a = np.ascontiguousarray(np.asarray(value))
    return f"{a.dtype}{a.shape}:" + hashlib.sha256(a.tobytes()).hexdigest()[:24]


def _solution(sol) -> dict:
    d = sol.to_dict()
    own = (d.get("diagnostics") or {}).get("batch_stderr")
    if own:  # the estimator's own standard errors (the verdict widens them where it fails)
        rel = own["rel_se"]
        d.update(xi_stderr=d["xi"] * rel, value_stderr=d["lam"] * rel, u_stderr=own["u_se"], v_stderr=own["v_se"],
                 failure_probability_stderr=own["p_fail_se"])
    d["warnings"] = [w for w in d["warnings"] if not w.startswith(("unreliable estimate", "time step"))]
    return {k: (_digest(v) if isinstance(v, np.ndarray) else repr(v)) for k, v in d.items()
            if k not in ("seconds", "reliable", "diagnostics")}


def _rollouts(ro) -> dict:
    names = ("failed", "exit_time", "trajectories", "agent_cost", "adversary_energy", "game_cost", "ess",
             "agent_noise_energy", "adversary_noise_energy")
    return {n: _digest(getattr(ro, n)) for n in names}


def compute(scheme: str | None = None) -> dict:
    import saddlepath as sp
    from saddlepath import examples
    from saddlepath.importance import OpenLoop

    step = {} if scheme is None else dict(scheme=scheme)
    eng = sp.EngineOptions(**step)
    out: dict = {}
    uni, pe = examples.unicycle(), examples.pursuit_evasion()
    out["solve_unicycle"] = _solution(sp.solve(uni, examples.START["unicycle"], samples=10_000, seed=3,
                                                       proposal=None, engine=eng))
    out["solve_pe"] = _solution(sp.solve(pe, examples.START["pursuit-evasion"], samples=10_000, seed=3,
                                                  proposal=None, engine=eng))
    out["solve_pe_t1"] = _solution(sp.solve(pe, [0.2, -0.1], t=1.0, samples=4_000, seed=1,
                                                     proposal=None, engine=sp.EngineOptions(bridge=False, **step)))
    alpha = np.full((pe.steps, pe.k), 0.3)
    out["solve_pe_openloop"] = _solution(sp.solve(pe, examples.START["pursuit-evasion"], samples=4_000, seed=2,
                                                  proposal=OpenLoop(alpha), engine=eng))
    ro = sp.simulate(pe, examples.START["pursuit-evasion"], runs=4, samples=1_000, seed=5, proposal="warm",
                     engine=eng, run=sp.RunOptions(progress=False))
    out["closed_loop_importance_pe"] = _rollouts(ro)
    for rv in (1.5, 3.0):
        g = examples.pursuit_evasion(rv2=rv * rv)
        ro = sp.simulate(g, examples.START["pursuit-evasion"], runs=20, samples=1_000, seed=0, engine=eng,
                         run=sp.RunOptions(progress=False))
        out[f"pe_sweep_rv={rv}"] = _rollouts(ro)
    from saddlepath import pde

    hw = 1.2
    sol = pde.solve(pe, [(-hw, hw)] * 2, (61, 61))
    out["pde_value_map"] = dict(values=_digest(sol.values), grad=_digest(sol.grad),
                                at_x0=repr(float(sol.value(np.array([0.3, 0.3]), 0.0))))
    return out


def compare(a: dict, b: dict) -> int:
    bad = 0
    for case in sorted(set(a) | set(b)):
        if a.get(case) != b.get(case):
            bad += 1
            for k in sorted(set(a.get(case, {})) | set(b.get(case, {}))):
                if a.get(case, {}).get(k) != b.get(case, {}).get(k):
                    print(f"DIFF {case}.{k}: {a.get(case, {}).get(k)} != {b.get(case, {}).get(k)}")
    print("identical" if not bad else f"{bad} case(s) differ")
    return 1 if bad else 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[2].endswith(".json"):
        sys.exit(compare(*(json.load(open(p)) for p in sys.argv[1:])))
    json.dump(compute(sys.argv[2] if len(sys.argv) == 3 else None), open(sys.argv[1], "w"), indent=1)
