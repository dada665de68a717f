"""``./scripts/lab`` once installed starts offline, quietly, with the address first (issue 17).

The real start runs the real script as a subprocess on a free loopback port, in the
virtual environment running the tests (``VENV=sys.prefix``): a first ``./scripts/lab
--help`` installs into it only if ``scripts/ensure-venv`` finds that needed (for a venv
the scripts did not make; then it needs the package index once), and the second start
has pip's index, links and proxies on a closed loopback port. The install decisions are
checked on a scratch venv whose ``python`` runs the real interpreter but records pip's
calls instead of running pip.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import httpx
import pytest

from tests.conftest import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
ENSURE_VENV = ROOT / "scripts" / "ensure-venv"


@pytest.fixture
def lab_start(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # it imports serve_process
    return load_benchmark("lab_start")


def test_second_start_offline_prints_the_address_first_and_answers(lab_start, tmp_path):
    assert sys.prefix != sys.base_prefix, "run the tests in the lab's virtual environment"
    venv = sys.prefix
    lab_start.first_start(venv)
    start = lab_start.start_lab(lab_start.offline_env(venv), str(tmp_path), timeout=120.0)
    try:
        assert start.seconds is not None, f"no address printed; the lab printed {start.lines}"
        # the first and only line so far: no pip, no install line, no banner of viser's
        assert len(start.lines) == 1, start.lines
        assert start.lines[0].startswith(f"Flying Ball and Beam lab ready: open {start.url}/")
        # the socket listens before the line is printed, so no retry is needed
        health = httpx.get(f"{start.url}/healthz", timeout=10.0).json()
        assert health["ok"] is True
    finally:
        code = lab_start.stop(start)
    assert code == 0


@pytest.fixture
def scratch_venv(tmp_path: Path) -> Path:
    """A venv whose ``python`` counts its runs in ``runs.log``; ``python -m pip ...``
    appends its arguments to ``pip.log`` and exits with the code in ``pip.exit`` (0 if
    absent); anything else runs the real Python."""
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    python = venv / "bin" / "python"
    python.write_text(
        "#!/bin/sh\n"
        f'echo run >>"{venv}/runs.log"\n'
        'if [ "$1" = -m ] && [ "$2" = pip ]; then\n'
        f'    echo "$*" >>"{venv}/pip.log"\n'
        f'    exit "$(cat "{venv}/pip.exit" 2>/dev/null || echo 0)"\n'
        "fi\n"
        f'exec "{sys.executable}" "$@"\n'
    )
    python.chmod(0o755)
    return venv


def _ensure(venv: Path, *extra: str) -> subprocess.CompletedProcess:
    env = {"VENV": str(venv), "PATH": "/usr/bin:/bin"}
    return subprocess.run(
        [str(ENSURE_VENV), *extra], env=env, capture_output=True, text=True, timeout=60
    )


def _pip_calls(venv: Path) -> list[str]:
    log = venv / "pip.log"
    return log.read_text().splitlines() if log.exists() else []


def test_ensure_venv_installs_once_then_runs_no_pip(scratch_venv):
    first = _ensure(scratch_venv)
    assert first.returncode == 0, first.stderr
    assert first.stdout == f"Installing the lab into {scratch_venv} (first install)...\n"
    # the build backend first, then the project built with it (offline-capable, no pip upgrade)
    with (ROOT / "pyproject.toml").open("rb") as f:
        build_requires = " ".join(tomllib.load(f)["build-system"]["requires"])
    assert _pip_calls(scratch_venv) == [
        f"-m pip install -qq {build_requires}",
        "-m pip install -qq --no-build-isolation -e .",
    ]
    runs = (scratch_venv / "runs.log").read_text().count("run")
    again = _ensure(scratch_venv)
    assert (again.returncode, again.stdout, again.stderr) == (0, "", "")
    assert len(_pip_calls(scratch_venv)) == 2  # no pip the second time
    # nor any Python: nothing it would check changed since the install (0.1 s of CPU)
    assert (scratch_venv / "runs.log").read_text().count("run") == runs


def test_ensure_venv_reinstalls_for_a_missing_extra_or_changed_dependencies(scratch_venv):
    assert _ensure(scratch_venv).returncode == 0
    dev = _ensure(scratch_venv, "dev")
    assert dev.stdout == (
        f"Installing the lab into {scratch_venv} (the dev extras are not installed yet)...\n"
    )
    assert _pip_calls(scratch_venv)[-1] == "-m pip install -qq --no-build-isolation -e .[dev]"
    # the dev install serves the plain lab too
    assert _ensure(scratch_venv).stdout == ""
    stamp = scratch_venv / "flyingball-install.stamp"
    stamp.write_text("an older pyproject.toml\ndev\n")
    changed = _ensure(scratch_venv)
    assert "pyproject.toml or the checkout's place changed" in changed.stdout
    assert len(_pip_calls(scratch_venv)) == 6


def test_a_failed_install_says_so_and_is_not_recorded(scratch_venv):
    (scratch_venv / "pip.exit").write_text("1")
    failed = _ensure(scratch_venv)
    assert failed.returncode == 1
    assert "installing the lab into" in failed.stderr
    assert "the first install needs the package index" in failed.stderr
    assert not (scratch_venv / "flyingball-install.stamp").exists()
    (scratch_venv / "pip.exit").write_text("0")
    assert _ensure(scratch_venv).stdout.startswith("Installing the lab into")  # tried again


def _compiled(source: Path) -> bool:
    """Whether ``source`` has bytecode Python would use (recorded for its current mtime)."""
    pyc = Path(importlib.util.cache_from_source(str(source)))
    if not pyc.exists():
        return False
    recorded = int.from_bytes(pyc.read_bytes()[8:12], "little")
    return recorded == int(source.stat().st_mtime) & 0xFFFFFFFF


def test_ensure_venv_leaves_every_module_of_the_lab_compiled(scratch_venv):
    """A start that may not write bytecode (the Pi's service under ProtectSystem=strict, a
    shell with PYTHONDONTWRITEBYTECODE) finds the lab's modules compiled, after an install
    and after a source changed since."""
    sources = sorted([*(ROOT / "server").rglob("*.py"), *(ROOT / "sim").rglob("*.py")])
    probe = ROOT / "sim" / "params.py"
    Path(importlib.util.cache_from_source(str(probe))).unlink(missing_ok=True)
    assert _ensure(scratch_venv).returncode == 0  # the first install
    assert [s for s in sources if not _compiled(s)] == []
    Path(importlib.util.cache_from_source(str(probe))).unlink()
    stamp = scratch_venv / "flyingball-install.stamp"
    os.utime(stamp, (0, 0))  # every source is newer than the last compile
    again = _ensure(scratch_venv)
    assert (again.returncode, again.stdout, again.stderr) == (0, "", "")
    assert _compiled(probe)
    assert len(_pip_calls(scratch_venv)) == 2  # compiled, not reinstalled
