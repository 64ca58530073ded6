"""Command line and resumable experiments (issue 3)."""

from __future__ import annotations

import copy
import gzip
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import saddlepath as sp
from saddlepath import examples
from saddlepath.cli import main
from saddlepath.experiments.store import STORE_NAME, RunStore

SMALL = ["--samples", "256", "--set", "T=0.3", "--set", "rho=0.25", "--no-progress"]


def test_list_and_help(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "paper-exp1" in out and "pe-rv-sweep" in out and "unicycle" in out
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--help"])
    assert e.value.code == 0
    assert "--runs" in capsys.readouterr().out


def test_solve_json(capsys):
    assert main(["solve", "pursuit-evasion", "--samples", "512", "--set", "T=0.5", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["lam"] == pytest.approx(0.2 / (1 - 1 / 2))
    assert len(d["u"]) == 2 and d["v"][0] == pytest.approx(d["u"][0] / 2, rel=1e-5)


def test_solve_bad_input_is_a_clear_error(capsys):
    assert main(["solve", "pursuit-evasion", "--x", "0.0", "0.0", "--samples", "64"]) == 2
    assert "outside the safe set" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="bad --set"):
        main(["solve", "unicycle", "--set", "nonsense=1"])


def test_simulate_json_and_figure(tmp_path, capsys):
    fig = tmp_path / "runs.png"
    assert main(["simulate", "pursuit-evasion", "--runs", "3", *SMALL, "--json", "--figure", str(fig)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["runs"] == 3 and 0 <= d["failure_probability"] <= 1 and len(d["ci"]) == 2
    assert fig.stat().st_size > 1000


def test_simulate_importance_options(capsys):
    assert main(["simulate", "pursuit-evasion", "--runs", "2", *SMALL, "--json", "--importance", "--defensive", "0.2",
                 "--warmup", "1"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["importance"] is True and d["runs"] == 2
    with pytest.raises(SystemExit, match="not --proposal plain"):
        main(["simulate", "pursuit-evasion", "--runs", "2", *SMALL, "--importance", "plain", "--defensive", "0.2"])
    # the default is automatic importance sampling (plain sampling on pursuit–evasion, whose weights are fine)
    assert main(["simulate", "pursuit-evasion", "--runs", "2", *SMALL, "--json", "--no-progress"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["auto"]["method"] == "plain" and d["importance"] is False
    assert main(["simulate", "pursuit-evasion", "--runs", "2", *SMALL, "--importance", "--defensive", "1.5"]) == 2
    assert "defensive must be in [0, 1)" in capsys.readouterr().err
    # one fixed state-feedback proposal (minimum action + tracking)
    assert main(["simulate", "pursuit-evasion", "--runs", "2", *SMALL, "--json", "--tracking", "50"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["importance"] is True and d["runs"] == 2
    with pytest.raises(SystemExit, match="stiffness"):
        main(["simulate", "pursuit-evasion", "--runs", "2", *SMALL, "--tracking", "-1"])
    with pytest.raises(SystemExit, match="give one"):
        main(["simulate", "pursuit-evasion", "--runs", "2", *SMALL, "--tracking", "10", "--importance"])


def _toy_game(T: float = 0.2) -> sp.Game:
    """dx = u dt + dw on x < 1."""
    return sp.Game(safe_set=sp.sets.HalfSpace([1.0], 1.0), G_u=[[1.0]], Sigma=[[1.0]], R_u=1.0, eta=1.0, T=T,
                   dt=0.05)


def test_registered_example_is_found_by_the_cli(tmp_path, capsys):
    """A new game is one registry line: the CLI's solve, simulate (with the default figure) and list find it,
    under either spelling of its name."""
    toy = examples.register(examples.Example("toy_game", _toy_game, start=(0.0,)))
    try:
        assert examples.get("toy-game") is toy and examples.START["toy_game"] == (0.0,)
        assert main(["solve", "toy_game", "--samples", "64", "--set", "T=0.1", "--json"]) == 0
        d = json.loads(capsys.readouterr().out)
        assert d["x"] == [0.0] and d["samples"] == 64
        fig = tmp_path / "toy.png"
        assert main(["simulate", "toy-game", "--runs", "2", "--samples", "64", "--no-progress", "--json",
                     "--figure", str(fig)]) == 0
        assert json.loads(capsys.readouterr().out)["runs"] == 2 and fig.stat().st_size > 1000
        assert main(["list"]) == 0
        assert "toy-game" in capsys.readouterr().out
    finally:
        examples.unregister("toy-game")
    with pytest.raises(SystemExit, match="unknown example 'toy-game'; choose one of: unicycle, pursuit-evasion"):
        main(["solve", "toy-game"])


def _experiment(out: Path, *extra: str):
    return main(["experiment", "pe-trajectories", "--out", str(out), "--runs", "4", "--batch", "1", *SMALL, *extra])


def _strip(res: dict) -> dict:
    """Everything but timings and provenance."""
    res = copy.deepcopy(res)
    res.pop("provenance")
    for s in res["series"].values():
        s.pop("seconds")
        s.pop("seconds_per_run")
    return res


def _stored_lines(folder: Path) -> list[str]:
    """The JSON lines of a finished experiment's run store."""
    return gzip.decompress((folder / STORE_NAME).read_bytes()).decode().splitlines()


def test_resume_after_interruption_equals_uninterrupted(tmp_path):
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert _experiment(full) == 0
    ref = json.loads((full / "results.json").read_text())
    lines = _stored_lines(full)
    meta = [ln for ln in lines if '"meta"' in ln]
    runs = [ln for ln in lines if '"meta"' not in ln]
    assert len(meta) == 1 and len(runs) == 4
    # an interruption: two runs written, the third cut in the middle of its gzip member
    cut.mkdir()
    third = gzip.compress((runs[2] + "\n").encode())
    (cut / STORE_NAME).write_bytes(gzip.compress(("\n".join(meta + runs[:2]) + "\n").encode()) + third[: len(third) // 2])
    assert _experiment(cut, "--resume") == 0
    got = json.loads((cut / "results.json").read_text())
    assert _strip(got) == _strip(ref)
    # the store on disk is whole again: a report from it alone gives the same results
    assert _experiment(cut, "--report-only") == 0
    assert _strip(json.loads((cut / "results.json").read_text())) == _strip(ref)
    # resuming with other settings is refused rather than mixing runs
    assert main(["experiment", "pe-trajectories", "--out", str(cut), "--runs", "4", "--batch", "1", "--resume",
                 "--samples", "128", "--set", "T=0.3", "--set", "rho=0.25", "--no-progress"]) == 2
    # without --resume the folder starts afresh (and gives the same result again)
    assert _experiment(cut) == 0
    assert _strip(json.loads((cut / "results.json").read_text())) == _strip(ref)


def test_resume_after_a_killed_process(tmp_path):
    """A real SIGKILL while the experiment runs, then --resume: same results as uninterrupted."""
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "saddlepath.cli", "experiment", "pe-trajectories", "--out", str(out), "--runs", "6",
           "--batch", "1", "--samples", "2048", "--set", "T=0.5", "--set", "rho=0.25", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=os.environ.copy())
    runs = out / STORE_NAME
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if runs.exists() and runs.stat().st_size > 0:  # the settings line is written
            break
        time.sleep(0.05)
    killed = proc.poll() is None
    if killed:
        proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_before = len(RunStore(out, resume=True).done("pe"))
    assert subprocess.run([*cmd, "--resume"], capture_output=True).returncode == 0
    ref = tmp_path / "ref"
    cmd_ref = [c if c != str(out) else str(ref) for c in cmd]
    assert subprocess.run(cmd_ref, capture_output=True).returncode == 0
    a = json.loads((out / "results.json").read_text())
    b = json.loads((ref / "results.json").read_text())
    assert _strip(a) == _strip(b)
    if killed:
        assert n_before < 6


def test_report_only_rebuilds_from_stored_runs(tmp_path):
    out = tmp_path / "exp"
    assert _experiment(out) == 0
    ref = json.loads((out / "results.json").read_text())
    lines = _stored_lines(out)
    (out / STORE_NAME).write_bytes(gzip.compress(("\n".join(lines[:4]) + "\n").encode()))  # the settings line and 3 runs
    (out / "results.json").unlink()
    assert _experiment(out, "--report-only") == 0
    got = json.loads((out / "results.json").read_text())
    assert got["series"]["pe"]["runs"] == 3
    assert got["series"]["pe"]["failed"] == ref["series"]["pe"]["failed"][:3]
    assert len(_stored_lines(out)) == 4  # nothing simulated, nothing deleted


def test_rv_sweep_has_pde_reference(tmp_path):
    out = tmp_path / "sweep"
    assert main(["experiment", "pe-rv-sweep", "--out", str(out), "--runs", "2", "--set", "rv=2", *SMALL]) == 0
    r = json.loads((out / "results.json").read_text())
    p, err = r["pde_failure_probability"][0], r["pde_error"][0]
    assert 0 < p < 1 and 0 <= err < 0.05
    assert r["series"]["rv=2"]["runs"] == 2 and (out / "pe_rv_sweep.png").exists()


def test_is_exp2_smoke(tmp_path):
    """The importance-sampling experiment on reduced settings: every series, the tracking proposal, figures."""
    out = tmp_path / "isx"
    args = ["experiment", "is-exp2", "--out", str(out), "--runs", "2", "--batch", "2", "--no-progress",
            "--set", "T=0.3", "--set", "is_samples=64", "--set", "plain_samples=64", "--set", "tracking_samples=64",
            "--set", "warmup=0", "--set", "reference=none", "--set", "auto=32", "--set", "auto_runs=2",
            "--set", "predicted=false"]
    assert main(args) == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res["series"]) == {"plain S=64", "importance S=64", "tracking S=64", "auto S=32"}
    assert res["tracking"]["proposal"] == "Feedback" and res["tracking"]["fallback"] is False
    assert res["tracking"]["action"] == pytest.approx(res["tracking"]["action_cost"] + res["tracking"]["action_kl"])
    for name in ("ess_along_runs.png", "pfail.png", "trajectories.png"):
        assert (out / name).stat().st_size > 1000
    # resuming with the same settings is accepted (the proposal's label holds its inputs only)
    assert main(args + ["--resume"]) == 0
