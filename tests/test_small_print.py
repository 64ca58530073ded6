"""The small print of the entry points (issue 19): seeds use all their bits, counts are not
truncated, and the weights' spread survives nearly uniform weights."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import saddlepath as sp
from conftest import PURSUIT_X0
from saddlepath._checks import check_count
from saddlepath._engine import random as sprandom
from saddlepath.cli import main
from saddlepath.experiments import Settings
from saddlepath.risk import calibrate_eta
from saddlepath.weights import weighted_stats

SAMPLES = 256


@pytest.fixture(scope="module")
def short_pe():
    """A short pursuit-evasion game (one compiled estimator for the whole module)."""
    return sp.examples.pursuit_evasion(T=0.3, rho=0.25)


# ----------------------------------------------------------------------------------------- seeds
def test_seed_keys_of_today_are_kept():
    """Seeds in [0, 2**32) give today's keys bit for bit (published results depend on them)."""
    assert int(sprandom.derive_key(5, 0x501)) == 0x7C5D8607  # the keys of generator 3 before issue 19
    assert int(sprandom.derive_key(2**32 - 1, 0xE57, 7)) == 0x9E559276
    for seed in (0, 5, 123456789, 2**32 - 1, np.uint32(7), np.int64(9)):
        for stream in sprandom.Stream:
            assert sprandom.seed_key(seed, stream) == sprandom.derive_key(int(seed), stream)
            assert sprandom.seed_key(seed, stream, 3) == sprandom.derive_key(int(seed), stream, 3)


def test_large_seeds_use_all_their_bits():
    keys = {sprandom.seed_key(s, sprandom.Stream.SOLVE) for s in (5, 5 + 2**32, 5 + 2**64, 5 + 2**32 + 2**64, 2**64 - 1)}
    assert len(keys) == 5
    assert sprandom.seed_words(5) == (5,)
    assert sprandom.seed_words(5 + 2**64) == (5, 0, 1)
    assert sprandom.seed_words(2**64 - 1) == (2**32 - 1, 2**32 - 1)
    with pytest.raises(ValueError, match=r"\[0, 2\*\*32\)"):
        sprandom.derive_key(2**32)  # a word never wraps


@pytest.mark.parametrize("seed", [-1, -(2**32), True, 1.0, "3", None])
def test_bad_seeds_are_refused(seed):
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        sprandom.check_seed(seed)


def test_solve_seeds_2_32_apart_differ(short_pe):
    sols = [sp.solve(short_pe, PURSUIT_X0, samples=SAMPLES, seed=s, proposal=None, time_step=False)
            for s in (5, 5 + 2**32, 5 + 2**64)]
    xis = [s.xi for s in sols]
    assert len(set(xis)) == 3, xis  # before issue 19 the three were bit-identical
    assert sp.solve(short_pe, PURSUIT_X0, samples=SAMPLES, seed=np.int64(5), proposal=None, time_step=False).xi == xis[0]
    for seed in (-1, True):
        with pytest.raises(ValueError, match="seed"):
            sp.solve(short_pe, PURSUIT_X0, samples=SAMPLES, seed=seed, proposal=None, time_step=False)


def test_simulate_seeds_2_32_apart_differ(short_pe):
    kw = dict(runs=2, samples=SAMPLES, run=sp.RunOptions(progress=False))
    a = sp.simulate(short_pe, PURSUIT_X0, seed=5, **kw)
    b = sp.simulate(short_pe, PURSUIT_X0, seed=5 + 2**32, **kw)
    assert not np.array_equal(a.trajectories, b.trajectories)  # identical before issue 19
    assert b.seed == 5 + 2**32
    with pytest.raises(ValueError, match="seed"):
        sp.simulate(short_pe, PURSUIT_X0, seed=-1, **kw)


def test_calibrate_settings_and_cli_refuse_negative_seeds(short_pe, tmp_path, capsys):
    with pytest.raises(ValueError, match="seed"):
        calibrate_eta(short_pe, PURSUIT_X0, 0.1, samples=SAMPLES, seed=-1)
    with pytest.raises(ValueError, match="seed"):
        Settings(out=tmp_path, seed=-1)
    for seed in ("-1", "2.5"):
        with pytest.raises(SystemExit):
            main(["solve", "pursuit-evasion", "--samples", "64", "--seed", seed])
        assert "seed must be a non-negative integer" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------- counts
def test_check_count():
    assert check_count("n", 3) == 3 and type(check_count("n", np.int64(3))) is int
    assert check_count("n", 3.0) == 3 and check_count("n", 1e5) == 100_000  # integral floats are accepted
    for bad in (2.5, True, np.bool_(True), float("nan"), float("inf"), "3", None):
        with pytest.raises(ValueError, match="n must be an integer"):
            check_count("n", bad)
    with pytest.raises(ValueError, match="n must be at least 2"):
        check_count("n", 1, minimum=2)


def test_solve_refuses_non_integral_samples(short_pe):
    for bad in (2.5, 256.5, True):
        with pytest.raises(ValueError, match="samples must be an integer"):
            sp.solve(short_pe, PURSUIT_X0, samples=bad, proposal=None, time_step=False)
    assert sp.solve(short_pe, PURSUIT_X0, samples=np.int32(SAMPLES), proposal=None, time_step=False).samples == SAMPLES


def test_simulate_refuses_non_integral_counts(short_pe):
    for kw in (dict(runs=1.5), dict(runs=True), dict(samples=64.5), dict(samples=False),
               dict(run=sp.RunOptions(batch=1.5, progress=False)), dict(run=sp.RunOptions(batch=True, progress=False))):
        args = dict(runs=2, samples=SAMPLES, run=sp.RunOptions(progress=False)) | kw
        name = next(iter(kw)) if "run" not in kw else "batch"
        with pytest.raises(ValueError, match=f"{name} must be an integer"):
            sp.simulate(short_pe, PURSUIT_X0, **args)


def test_calibrate_and_settings_refuse_non_integral_counts(short_pe, tmp_path):
    for kw in (dict(samples=2.5), dict(confirm_samples=2.5), dict(samples=True)):
        args = dict(samples=SAMPLES) | kw
        with pytest.raises(ValueError, match=f"{next(iter(kw))} must be an integer"):
            calibrate_eta(short_pe, PURSUIT_X0, 0.1, **args)
    for kw in (dict(runs=2.5), dict(samples=True), dict(batch=0.5), dict(ray_cpus_per_task=1.5)):
        with pytest.raises(ValueError, match=f"{next(iter(kw))} must be an integer"):
            Settings(out=tmp_path, **kw)
    s = Settings(out=tmp_path, runs=np.int64(3), samples=100.0)
    assert (s.runs, s.samples) == (3, 100) and type(s.samples) is int


# --------------------------------------------------------------------------------- the weights
def test_nearly_uniform_weights_keep_their_spread():
    """Weights differing by 1e-4 (float32): the stderr is the float64 one, the ESS at most N.

    ``N Σp² − 1`` of the earlier formula cancels to (about) zero in float32 here."""
    n = 100_000
    rng = np.random.default_rng(0)
    e = (rng.random(n) < 0.1).astype(np.float64)
    for scale in (1e-4, 1e-3, 1e-2, 1.0, 5.0):
        logw = -scale * e
        w = np.exp(logw - logw.max())
        rel_ref = np.std(w, ddof=1) / np.mean(w) / np.sqrt(n)
        ess_ref = w.sum() ** 2 / (w * w).sum()
        valid = jnp.ones(n, bool)
        eps0 = jnp.zeros((n, 1), jnp.float32)
        _, rel, ess, _, _ = weighted_stats(jnp.asarray(logw, jnp.float32), eps0, valid)
        assert float(rel) == pytest.approx(rel_ref, rel=1e-3), scale
        assert float(ess) <= n and float(ess) == pytest.approx(ess_ref, rel=1e-5), scale
    # equal weights: no spread at all, ESS exactly N; invalid paths do not count
    valid = jnp.arange(10) < 7
    _, rel, ess, _, _ = weighted_stats(jnp.zeros(10, jnp.float32), jnp.zeros((10, 1), jnp.float32), valid)
    assert float(rel) == 0.0 and float(ess) == 7.0

