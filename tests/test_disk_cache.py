"""The persistent compilation cache (issue 33): on by default in the user's cache folder, one folder per
CPU, off on request, the user's own JAX cache kept, an unusable, read-only or full folder warned about
and the numbers unchanged, two processes sharing one folder, and ``saddlepath cache clear``.

Each case runs in a fresh Python process (the cache is configured at ``import saddlepath``)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import saddlepath as sp
from saddlepath import _disk_cache

#: a small solve in a fresh process: prints the cache's state and the estimate's log ξ (its bits)
PROGRAM = """
import json, warnings
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import saddlepath as sp  # the cache is configured here
    game = sp.Game(f=lambda x, t: -x, G_u=[[1.0]], G_v=[[1.0]], Sigma=[[0.3]], R_u=1.0, R_v=4.0,
                   safe_set=sp.sets.Box([-1.0], [1.0]), eta=1.0, T=0.1, dt=0.02)
    sol = sp.solve(game, [0.5], samples=256, seed=1, proposal=None, time_step=False)
info = sp.cache_info()["persistent"]
print(json.dumps(dict(info=info, log_xi=float(sol.log_xi).hex(),
                      warnings=[str(w.message) for w in caught if not issubclass(w.category, DeprecationWarning)])))
"""


def _run(env: dict, program: str = PROGRAM) -> dict:
    full = {k: v for k, v in os.environ.items() if not k.startswith(("SADDLEPATH_CACHE", "JAX_COMPILATION"))}
    full.update(env)
    out = subprocess.run([sys.executable, "-c", program], env=full, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def reference():
    """The numbers without a persistent cache (every case below must give them)."""
    res = _run({"SADDLEPATH_CACHE": "off"})
    assert not res["info"]["enabled"] and res["info"]["path"] is None
    return res


def test_on_by_default_in_one_folder_per_cpu(tmp_path, reference):
    first = _run({"XDG_CACHE_HOME": str(tmp_path)})  # the default location, under $XDG_CACHE_HOME
    info = first["info"]
    assert info["enabled"] and info["owner"] == "saddlepath"
    assert Path(info["path"]) == tmp_path / "saddlepath" / "jax" / _disk_cache.cpu_tag()
    assert info["entries"] > 0 and info["bytes"] > 0 and not first["warnings"]
    second = _run({"XDG_CACHE_HOME": str(tmp_path)})  # read back: the same numbers
    assert second["log_xi"] == first["log_xi"] == reference["log_xi"]


def test_a_cache_set_for_jax_is_kept(tmp_path):
    own = tmp_path / "mine"
    res = _run({"JAX_COMPILATION_CACHE_DIR": str(own), "SADDLEPATH_CACHE_DIR": str(tmp_path / "ours")})
    assert res["info"]["owner"] == "user" and Path(res["info"]["path"]) == own
    assert not (tmp_path / "ours").exists()


def test_an_unusable_folder_warns_and_carries_on(tmp_path, reference):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    res = _run({"SADDLEPATH_CACHE_DIR": str(blocker / "cache")})
    assert not res["info"]["enabled"] and res["info"]["reason"].startswith("not writable")
    assert any("compilation cache directory" in w and "cannot be used" in w for w in res["warnings"]), res["warnings"]
    assert res["log_xi"] == reference["log_xi"]


def _chattr(path: Path, flag: str) -> bool:
    return shutil.which("chattr") is not None and subprocess.run(["chattr", flag, str(path)],
                                                                 capture_output=True).returncode == 0


def test_a_read_only_folder_warns_and_carries_on(tmp_path, reference):
    """An immutable folder (``chattr +i``: not even root writes there) stands for a read-only one."""
    folder = tmp_path / "ro"
    folder.mkdir()
    if not _chattr(folder, "+i"):
        pytest.skip("chattr +i is not available here")
    try:
        res = _run({"SADDLEPATH_CACHE_DIR": str(folder)})
    finally:
        _chattr(folder, "-i")
    assert not res["info"]["enabled"] and any("cannot be used" in w for w in res["warnings"])
    assert res["log_xi"] == reference["log_xi"]


def test_a_full_disk_warns_and_carries_on(tmp_path, reference):
    """A 64 KiB file system (too small for one compiled program): each write fails with a warning of
    JAX's, and the numbers are those the program compiled."""
    mount = tmp_path / "full"
    mount.mkdir()
    if shutil.which("mount") is None or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)],
                                                       capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here")
    try:
        res = _run({"SADDLEPATH_CACHE_DIR": str(mount)})
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)
    assert res["info"]["enabled"] and res["log_xi"] == reference["log_xi"]
    assert any("Error writing persistent compilation cache" in w for w in res["warnings"]), res["warnings"]


def test_two_processes_share_one_folder(tmp_path, reference):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SADDLEPATH_CACHE", "JAX_COMPILATION"))}
    env["SADDLEPATH_CACHE_DIR"] = str(tmp_path)
    procs = [subprocess.Popen([sys.executable, "-c", PROGRAM], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    results = [json.loads(o[0].strip().splitlines()[-1]) for o in outs]
    assert all(r["log_xi"] == reference["log_xi"] and not r["warnings"] for r in results)
    program = "from saddlepath.cli import main; raise SystemExit(main(['cache', 'clear']))"
    out = subprocess.run([sys.executable, "-c", program], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "removed" in out.stdout, out.stderr[-2000:]  # saddlepath cache clear
    assert not list((tmp_path / _disk_cache.cpu_tag()).glob("*-cache"))


def test_cache_info_reports_the_persistent_cache():
    info = sp.cache_info()["persistent"]
    assert set(info) >= {"enabled", "owner", "path", "entries", "bytes", "max_bytes", "reason"}
