"""The time step's order on the drifted games of issue 35: Monte Carlo bias at five dt, before and after.

    python scripts/time_step_order.py [--samples 1000000] [--out docs/results/time-step/order.json]

The 1-D game ``dx = (0.5 − x) dt + u dt + v dt + 0.6 dw`` on (−1, 1) (R_u = 1, R_v = 3, λ = 0.54, η = 2,
T = 1, x0 = −0.2) and the same game with the constant drift 0.5: the plain estimate of J (``proposal=None``,
no time-step check) with Euler's step (``EngineOptions(scheme="euler")``, the engine before issue 35) and
Heun's (the default) at dt = 0.02 … 0.00125, against the exact values (Chebyshev collocation,
``tests/chebyshev.py``); then the grid reference ``pde.solve`` at 801, 1601 and 3201 nodes with upwinded
and with central drift differences.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import saddlepath as sp  # noqa: I001  (before jax: one host device per core)

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _report import timed_report  # noqa: E402

from chebyshev import xi_box  # noqa: E402

LAM = 0.54
DTS = (0.02, 0.01, 0.005, 0.0025, 0.00125)


def linear(x, t):
    return 0.5 - x


def constant(x, t):
    return 0.5 + 0.0 * x


def game(f, dt):
    return sp.Game(f=f, G_u=[[1.0]], G_v=[[1.0]], Sigma=[[0.6]], R_u=1.0, R_v=3.0,
                   safe_set=sp.sets.Box([-1.0], [1.0]), eta=2.0, T=1.0, dt=dt)


def order(dts, errors) -> float:
    """The least-squares slope of log |error| against log dt."""
    e = np.abs(np.asarray(errors, float))
    return float(np.polyfit(np.log(dts), np.log(np.maximum(e, 1e-300)), 1)[0])


def compute(samples: int) -> dict:
    from saddlepath import pde

    out: dict = dict(samples=samples, x0=-0.2, cpu=_cpu())
    for name, f in (("linear", linear), ("constant", constant)):
        xi, _ = xi_box(lambda X: np.asarray(f(X, 0.0)), [[0.6]], LAM, 2.0, 1.0, [-0.2], [-1.0], [1.0], N=40)
        exact = float(-LAM * np.log(xi))
        case: dict = dict(exact=exact)
        for scheme in ("euler", "heun"):
            rows = []
            for dt in DTS:
                s = sp.solve(game(f, dt), [-0.2], samples=samples, seed=1, proposal=None, time_step=False,
                             engine=sp.EngineOptions(scheme=scheme))
                rows.append(dict(dt=dt, J=s.value, stderr=s.value_stderr, bias=s.value - exact,
                                 z=(s.value - exact) / s.value_stderr))
                print(name, scheme, rows[-1], flush=True)
            case[scheme] = dict(rows=rows, order=order(DTS, [r["bias"] for r in rows]))
        for drift_scheme in ("upwind", "hybrid"):
            rows = []
            for nodes in (801, 1601, 3201):
                J = float(pde.solve(game(f, 0.01), [(-1.0, 1.0)], (nodes,), drift_scheme=drift_scheme,
                                    time_steps=2000).value(np.array([-0.2]), 0.0))
                rows.append(dict(nodes=nodes, J=J, error=J - exact))
            case[f"pde_{drift_scheme}"] = rows
        out[name] = case
    out["extrapolate"] = extrapolated(samples, out["linear"]["exact"])
    out["examples"] = examples(samples // 10)
    return out


def extrapolated(samples: int, exact: float) -> list[dict]:
    """``solve(..., extrapolate=True)`` on the drift-only game: the answer at dt, the extrapolated one, z."""
    rows = []
    for scheme in ("euler", "heun"):
        for dt in (0.02, 0.01):
            s = sp.solve(game(linear, dt), [-0.2], samples=samples, seed=2, proposal=None, extrapolate=True,
                         engine=sp.EngineOptions(scheme=scheme))
            step = s.diagnostics["time_step"]
            coarse = s.value - 2 * step["J"]["change"]  # the extrapolated answer is coarse + 2 × change
            rows.append(dict(scheme=scheme, dt=dt, J_coarse=coarse,
                             J=s.value, stderr=s.value_stderr, z=(s.value - exact) / s.value_stderr,
                             flagged=bool(step["flagged"])))
            print("extrapolate", rows[-1], flush=True)
    return rows


def examples(samples: int) -> list[dict]:
    """Every example at its start, default settings: the time-step check's change of J and of u*'s largest
    component, against the Monte Carlo standard errors."""
    rows = []
    for name in ("pursuit-evasion", "unicycle", "double-integrator", "interval"):
        ex = sp.examples.get(name)
        s = sp.solve(ex.factory(), ex.start, samples=samples, seed=0)
        step = s.diagnostics["time_step"]
        i = int(np.argmax(np.abs(np.asarray(step["u"]["change"]) / np.asarray(step["u"]["stderr"]))))
        rows.append(dict(example=name, dt=float(ex.factory().dt), samples=samples, J=s.value, J_stderr=s.value_stderr,
                         J_change=float(step["J"]["change"]), J_change_stderr=float(step["J"]["stderr"]),
                         u_change=float(np.ravel(step["u"]["change"])[i]),
                         u_change_stderr=float(np.ravel(step["u"]["stderr"])[i]),
                         u_stderr=float(np.ravel(s.u_stderr)[i]), flagged=bool(step["flagged"]), reliable=s.reliable))
        print("example", rows[-1], flush=True)
    return rows


def _cpu() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    timed_report(lambda: compute(a.samples), a.out)


if __name__ == "__main__":
    main()
