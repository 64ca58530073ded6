"""The paper's experiments as reproducible recipes."""

from __future__ import annotations

import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from .. import examples, plotting
from ..policies import Feedback, Scaled
from .auto_series import OWN_KEYS as AUTO_KEYS
from .auto_series import auto_figure, auto_rows, run_auto_series
from .common import Settings, provenance, save_figure, series_summary, write_results
from .pde_validation import saddle_failure_probability
from .predicted import cached_prediction, compare
from .store import RunStore, run_series

UNICYCLE_X0 = examples.get("unicycle").start
PE_X0 = examples.get("pursuit-evasion").start

#: the paper's reported failure probabilities
PAPER = {"exp1_gamma2_2": 0.90, "exp1_gamma2_7": 0.64, "exp2_aware": 0.23, "exp2_unaware": 0.65}


def _build(example: str, s: Settings, fixed: tuple[str, ...], **defaults):
    """The example with the experiment's own parameters and the user's ``--set`` overrides;
    overriding a parameter the experiment fixes or sweeps is refused (it would mislabel results)."""
    over = {k: v for k, v in (s.overrides or {}).items() if k not in ("rv", "pde", "predicted", *AUTO_KEYS)}
    clash = sorted(set(over) & set(fixed))
    if clash:
        raise ValueError(f"--set {', '.join(clash)}: this experiment fixes or sweeps that parameter")
    return examples.get(example).factory(**dict(defaults, **over))


def _predicted(s: Settings, game, x0, ro) -> dict:
    """The saddle point's own P*_fail from the start state beside the played one (``--set
    predicted=false`` skips the large solve)."""
    if not bool((s.overrides or {}).get("predicted", True)):
        return {}
    return compare(ro.failure_probability, ro.ci, ro.runs, cached_prediction(s.out, game, x0))


def unicycle_game(s: Settings, **defaults):
    """The unicycle with the experiment's γ² and η (``defaults``) and the user's other ``--set`` values."""
    return _build("unicycle", s, ("gamma2", "eta"), **defaults)


def _pe(s: Settings, fixed: tuple[str, ...] = (), **defaults):
    return _build("pursuit-evasion", s, fixed, **defaults)


def paper_exp1(s: Settings) -> dict:
    """Experiment 1: η = 0.67, γ² ∈ {2, 7}, runs under (u*, v*) (paper: P_fail 0.90 and 0.64)."""
    runs, samples = s.get("runs", 100), s.get("samples", 10_000)
    store = RunStore(s.out, s.resume or s.report_only, ray=s.ray_options)
    res = dict(experiment="paper-exp1", runs=runs, samples=samples, series={})
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    panels = {}
    for ax, g2 in zip(axes, (2.0, 7.0)):
        game = unicycle_game(s, gamma2=g2, eta=0.67)
        ro = run_series(store, f"gamma2={g2:g}", game, UNICYCLE_X0, runs=runs, samples=samples, seed=s.seed,
                        bridge=s.bridge, progress=s.progress, batch=s.batch, report_only=s.report_only)
        key = f"exp1_gamma2_{g2:g}"
        res["series"][key] = dict(series_summary(ro), paper_failure_probability=PAPER[key], lam=game.lam,
                                  **_predicted(s, game, UNICYCLE_X0, ro))
        plotting.plot_unicycle_runs(ax, ro, title=f"$\\gamma^2$ = {g2:g}, $\\eta$ = 0.67 (paper: {PAPER[key]:.2f})")
        auto = auto_rows(run_auto_series(s, store, f"gamma2={g2:g}", game, UNICYCLE_X0),
                         lambda r, game=game: _predicted(s, game, UNICYCLE_X0, r))
        res["series"].update({f"{key} {label}": row for label, row in auto.items()})
        panels[f"$\\gamma^2$ = {g2:g}"] = {f"plain S={samples}": res["series"][key], **auto}
    res["figures"] = [save_figure(fig, s, "paper_exp1.png")]
    if any(len(rows) > 1 for rows in panels.values()):
        res["figures"].append(auto_figure(s, panels, "paper_exp1_auto.png"))
    res["provenance"] = provenance(s)
    write_results(s.out, res)
    return res


def paper_exp2(s: Settings) -> dict:
    """Experiment 2: γ² = 3, η = 1: aware agent (u*, v*) vs unaware agent (ũ*, v*) (paper: 0.23 vs 0.65)."""
    runs, samples = s.get("runs", 100), s.get("samples", 10_000)
    store = RunStore(s.out, s.resume or s.report_only, ray=s.ray_options)
    game = unicycle_game(s, gamma2=3.0, eta=1.0)
    res = dict(experiment="paper-exp2", runs=runs, samples=samples, lam=game.lam,
               lam_unaware=game.without_adversary().lam, series={})
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    panels = {}
    for ax, (key, agent, title) in zip(axes, (("exp2_aware", "saddle", "(a) agent aware of the adversary"),
                                              ("exp2_unaware", "unaware", "(b) agent unaware of the adversary"))):
        ro = run_series(store, key, game, UNICYCLE_X0, runs=runs, samples=samples, seed=s.seed, agent=agent,
                        adversary="saddle", bridge=s.bridge, progress=s.progress, batch=s.batch, report_only=s.report_only)
        # the prediction is the saddle pair's: the unaware agent does not play it
        predict = (lambda r: _predicted(s, game, UNICYCLE_X0, r)) if agent == "saddle" else (lambda r: {})
        res["series"][key] = dict(series_summary(ro), paper_failure_probability=PAPER[key], **predict(ro))
        plotting.plot_unicycle_runs(ax, ro, title=f"{title} (paper: {PAPER[key]:.2f})")
        auto = auto_rows(run_auto_series(s, store, key, game, UNICYCLE_X0, agent=agent), predict)
        res["series"].update({f"{key} {label}": row for label, row in auto.items()})
        panels[title[4:]] = {f"plain S={samples}": res["series"][key], **auto}
    res["figures"] = [save_figure(fig, s, "paper_exp2.png")]
    if any(len(rows) > 1 for rows in panels.values()):
        res["figures"].append(auto_figure(s, panels, "paper_exp2_auto.png"))
    res["provenance"] = provenance(s)
    write_results(s.out, res)
    return res


def pe_trajectories(s: Settings) -> dict:
    """Pursuit–evasion: one escaping and one captured run under (u*, v*)."""
    runs, samples = s.get("runs", 20), s.get("samples", 10_000)
    store = RunStore(s.out, s.resume or s.report_only, ray=s.ray_options)
    game = _pe(s)
    ro = run_series(store, "pe", game, PE_X0, runs=runs, samples=samples, seed=s.seed, bridge=s.bridge,
                    progress=s.progress, batch=s.batch, report_only=s.report_only)
    esc = np.nonzero(~ro.failed)[0]
    cap = np.nonzero(ro.failed)[0]
    chosen, flags = [], []
    ends = ro.end_steps()
    for idx, f in ((esc, False), (cap, True)):
        if idx.size:
            i = int(idx[0])
            chosen.append(ro.trajectories[i, : ends[i] + 1])
            flags.append(f)
    fig, ax = plt.subplots(figsize=(5, 5))
    plotting.plot_pursuit_runs(ax, chosen, flags, rho=game.params["rho"], start=PE_X0,
                               title=f"pursuit–evasion, $r_v^2$={game.params['rv2']:g}: escaping (green), "
                                     f"captured (blue)\n$P_{{fail}}$ over {ro.runs} runs = {ro.failure_probability:.2f}")
    res = dict(experiment="pe-trajectories", runs=runs, samples=samples, lam=game.lam, series=dict(pe=series_summary(ro)),
               escaping_run=int(esc[0]) if esc.size else None, captured_run=int(cap[0]) if cap.size else None,
               figures=[save_figure(fig, s, "pe_trajectories.png")], provenance=provenance(s))
    write_results(s.out, res)
    return res


PE_RV = (1.1, 1.25, 1.5, 2.0, 3.0)


def pe_rv_sweep(s: Settings) -> dict:
    """Pursuit–evasion: P_fail of the evader against r_v (400 runs per point in the paper), with the PDE's.

    The PDE gives P_fail under the exact saddle point at each r_v (``--set pde=false`` skips it)."""
    runs, samples = s.get("runs", 400), s.get("samples", 10_000)
    store = RunStore(s.out, s.resume or s.report_only, ray=s.ray_options)
    rvs = tuple(float(v) for v in np.atleast_1d((s.overrides or {}).get("rv", PE_RV)))
    res = dict(experiment="pe-rv-sweep", runs=runs, samples=samples, r_v=list(rvs), series={})
    with_pde = bool((s.overrides or {}).get("pde", True))
    ps, cis, pde_p, pde_err = [], [], [], []
    for rv in rvs:
        game = _pe(s, fixed=("rv2",), rv2=rv * rv)
        ro = run_series(store, f"rv={rv:g}", game, PE_X0, runs=runs, samples=samples, seed=s.seed, bridge=s.bridge,
                        progress=s.progress, batch=s.batch, report_only=s.report_only)
        res["series"][f"rv={rv:g}"] = dict(series_summary(ro), lam=game.lam, **_predicted(s, game, PE_X0, ro))
        ps.append(ro.failure_probability)
        cis.append(ro.ci)
        if with_pde:  # the exact saddle point's P_fail, an independent reference
            p, err = saddle_failure_probability(game, PE_X0)
            pde_p.append(p)
            pde_err.append(err)
            lo, hi = ro.ci
            res["series"][f"rv={rv:g}"].update(pde_failure_probability=p, pde_error=err,
                                                pde_in_ci=bool(lo - err <= p <= hi + err))
    fig, ax = plt.subplots(figsize=(5.5, 4))
    plotting.plot_pfail_curve(ax, rvs, ps, cis, label=f"closed loop, {runs} runs/point, {samples} samples (95% Wilson)")
    if with_pde:
        ax.plot(rvs, pde_p, "k--", lw=1, label="PDE, exact saddle point")
    ax.legend(fontsize=8)
    ax.set_title("evader's failure probability against the pursuer's cost weight", fontsize=9)
    res["failure_probability"] = ps
    res["ci"] = [list(c) for c in cis]
    if with_pde:
        res["pde_failure_probability"] = pde_p
        res["pde_error"] = pde_err
    res["figures"] = [save_figure(fig, s, "pe_rv_sweep.png")]
    res["provenance"] = provenance(s)
    write_results(s.out, res)
    return res


def _theorem3_table(s: Settings, experiment: str, game, x0, gamma2: float, adversaries, fig_name: str) -> dict:
    """Run every adversary against u* and check the bound with paired (common-random-number) errors."""
    runs, samples = s.get("runs", 100), s.get("samples", 10_000)
    store = RunStore(s.out, s.resume or s.report_only, ray=s.ray_options)
    g2 = float(gamma2)
    rows = {}
    for name, adv in adversaries:
        ro = run_series(store, name, game, x0, runs=runs, samples=samples, seed=s.seed, adversary=adv,
                        bridge=s.bridge, progress=s.progress, batch=s.batch, report_only=s.report_only)
        rows[name] = ro
    star = rows["saddle"]
    perf_star = float(np.mean(star.agent_cost))
    delta_g = float(np.mean(star.adversary_energy))
    table = {}
    for name, ro in rows.items():
        perf = float(np.mean(ro.agent_cost))
        delta = float(np.mean(ro.adversary_energy))
        bound = perf_star + g2 / 2 * (delta - delta_g)
        # margin = bound − perf = mean over runs of d_r; run r of every series uses the same noise keys
        # (common random numbers), so the standard error is that of the paired differences
        d = (star.agent_cost - g2 / 2 * star.adversary_energy) - (ro.agent_cost - g2 / 2 * ro.adversary_energy)
        se = float(np.std(d, ddof=1) / np.sqrt(ro.runs)) if name != "saddle" else 0.0
        table[name] = dict(performance=perf, performance_stderr=float(np.std(ro.agent_cost, ddof=1) / np.sqrt(ro.runs)),
                           delta=delta, bound=bound, margin=bound - perf, margin_stderr=se,
                           holds=None if name == "saddle" else bool(bound - perf >= -2 * se),
                           failure_probability=ro.failure_probability, ci=list(ro.ci))
        if name == "saddle":
            table[name].update(_predicted(s, game, x0, ro))
        # The theorem is about the exact saddle policies; the played ones are Monte Carlo estimates
        # whose zero-mean noise adds Var[û], Var[v̂] to the measured energies.  Subtracting the
        # recorded noise energies (from each decision's standard errors) is the first-order correction.
        if np.all(np.isfinite(star.adversary_noise_energy)) and np.all(np.isfinite(ro.adversary_noise_energy)):
            c_star = (star.agent_cost - star.agent_noise_energy) - g2 / 2 * (star.adversary_energy
                                                                             - star.adversary_noise_energy)
            c_ro = (ro.agent_cost - ro.agent_noise_energy) - g2 / 2 * (ro.adversary_energy - ro.adversary_noise_energy)
            dc = c_star - c_ro
            sec = float(np.std(dc, ddof=1) / np.sqrt(ro.runs)) if name != "saddle" else 0.0
            table[name].update(
                agent_noise_energy=float(np.mean(ro.agent_noise_energy)),
                adversary_noise_energy=float(np.mean(ro.adversary_noise_energy)),
                margin_noise_corrected=float(np.mean(dc)), margin_noise_corrected_stderr=sec,
                holds_noise_corrected=None if name == "saddle" else bool(np.mean(dc) >= -2 * sec))
    fig, ax = plt.subplots(figsize=(6, 4))
    names = list(table)
    ax.errorbar(range(len(names)), [table[n]["performance"] for n in names],
                yerr=[2 * table[n]["performance_stderr"] for n in names], fmt="o", label="E[φ + ∫(½uᵀRu + V)] under (u*, v)")
    ax.plot(range(len(names)), [table[n]["bound"] for n in names], "r_", ms=25, mew=2, label="Theorem 3 bound")
    if all("margin_noise_corrected" in table[n] for n in names):
        # the same with the estimated controls' Monte Carlo noise energy removed (first order)
        perf_c = [table[n]["performance"] - table[n]["agent_noise_energy"] for n in names]
        bound_c = [perf_c[i] + table[n]["margin_noise_corrected"] for i, n in enumerate(names)]
        ax.plot(np.arange(len(names)) + 0.25, perf_c, "s", mfc="none", color="C2",
                label="same, noise energy of û removed")
        ax.plot(np.arange(len(names)) + 0.25, bound_c, "_", color="C2", ms=18, mew=2,
                label="bound, noise energies removed")
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=20, fontsize=8)
    ax.set_ylabel("agent's performance")
    ax.legend(fontsize=8)
    ax.set_title(f"Theorem 3, {game.name}, $\\gamma^2$={g2:g}, $\\eta$={game.eta:g}", fontsize=9)
    res = dict(experiment=experiment, game=game.describe(), runs=runs, samples=samples, gamma2=g2, perf_star=perf_star,
               delta_gamma=delta_g, table=table, figures=[save_figure(fig, s, fig_name)], provenance=provenance(s))
    write_results(s.out, res)
    return res


def _sine_adversary(seed: int, amplitude: float):
    rng = np.random.default_rng(seed + 17)
    phase = rng.uniform(0, 2 * np.pi, size=2)
    freq = rng.uniform(0.5, 2.0, size=2)

    def random_adv(x, t):
        return amplitude * jnp.sin(jnp.asarray(freq, x.dtype) * t + jnp.asarray(phase, x.dtype))

    return random_adv


def _constant_adversary(value):
    def constant_adv(x, t):
        return jnp.asarray(value, x.dtype)

    return constant_adv


def theorem3(s: Settings) -> dict:
    """Theorem 3 (disturbance attenuation) on the unicycle, γ² = 3, η = 1, against six adversaries.

    Against adversaries of bounded energy δ, E[φ + ∫(½uᵀu + V)] ≤ E*[…] + (γ²/2)(δ − δ_γ), checked
    with Monte Carlo errors (raw, and with the estimated controls' noise energy removed)."""
    game = unicycle_game(s, gamma2=3.0, eta=1.0)
    adversaries = [("saddle", "saddle"), ("saddle x0.5", Scaled(0.5)), ("saddle x1.5", Scaled(1.5)),
                   ("none", "none"), ("constant", Feedback(_constant_adversary([-0.1, 0.1]), name="constant")),
                   ("random", Feedback(_sine_adversary(s.seed, 0.15), name="random"))]
    return _theorem3_table(s, "theorem3", game, UNICYCLE_X0, game.params["gamma2"], adversaries, "theorem3.png")


def theorem3_pe(s: Settings) -> dict:
    """Theorem 3 on pursuit–evasion (γ² = r_v²), where the Monte Carlo policies are accurate.

    The same bound and the same adversary families as ``theorem3``."""
    game = _pe(s)
    adversaries = [("saddle", "saddle"), ("saddle x0.5", Scaled(0.5)), ("saddle x1.5", Scaled(1.5)),
                   ("none", "none"), ("constant", Feedback(_constant_adversary([-0.1, -0.1]), name="constant")),
                   ("random", Feedback(_sine_adversary(s.seed, 0.15), name="random"))]
    return _theorem3_table(s, "theorem3-pe", game, PE_X0, game.params["rv2"], adversaries, "theorem3_pe.png")
