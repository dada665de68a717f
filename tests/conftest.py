"""Shared fixtures: a real lab server (uvicorn on an ephemeral port) running the sim."""

from __future__ import annotations

import contextlib
import importlib.util
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import pytest
import uvicorn

from server.api.app import ServerConfig, create_app
from server.api.serve import uvicorn_config


def load_benchmark(name: str) -> ModuleType:
    """``benchmarks/<name>.py`` as a module (the small versions of benchmarks in tests)."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(spec.name, module)  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


TEACHER_PASSWORD = "correct horse battery"
TEST_PRESET = """
name = "test-balance"
title = "Test: balance without a program"
pipeline = "thesis"
modes = ["hold", "balance", "throw"]
initial_mode = "balance"
handout = "test-handout.md"

[reference]
min = -0.06
max = 0.06

[gains.kp]
value = 0.006
min = 0.0
max = 0.01

[gains.ki]
value = 0.0
locked = true

[gains.kd]
value = 0.0

[gains.angle_kp]
value = 24.0
"""


@dataclass
class LabServer:
    url: str
    data_dir: Path
    viser_port: int
    app: object

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=10.0)

    def state(self) -> dict:
        return httpx.get(f"{self.url}/api/state", timeout=10.0).json()

    def wait_for(self, predicate, timeout: float = 15.0) -> dict:
        """Poll /api/state until ``predicate(state)`` holds; the last state either way."""
        end = time.monotonic() + timeout
        state = self.state()
        while not predicate(state) and time.monotonic() < end:
            time.sleep(0.1)
            state = self.state()
        return state


def _presets(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "test-balance.toml").write_text(TEST_PRESET)
    (folder / "broken.toml").write_text("name = 'broken'\npipeline = 'nonsense'\n")
    (folder / "test-handout.md").write_text("# Balance\n\nMove the **reference** and watch.\n")
    return folder


@contextlib.contextmanager
def serve_lab(config: ServerConfig) -> Iterator[tuple[str, Any]]:
    """The lab server of ``config`` on a real 127.0.0.1 port, the teacher's password
    :data:`TEACHER_PASSWORD`: its URL and its app."""
    mp = pytest.MonkeyPatch()
    mp.setenv("FLYINGBALL_TEACHER_PASSWORD", TEACHER_PASSWORD)
    app = create_app(config)
    mp.undo()
    with serving(app) as port:
        yield f"http://127.0.0.1:{port}", app


@contextlib.contextmanager
def _lab(root: Path, **options) -> Iterator[LabServer]:
    """A lab server with the test presets and its own data dir under ``root``."""
    config = ServerConfig(
        data_dir=root / "data",
        presets_dir=_presets(root / "presets"),
        preset="test-balance",
        viser_host="127.0.0.1",
        **options,
    )
    with serve_lab(config) as (url, app):
        # what follows the printed address too: the 3D view, the sim rig's calibration page
        assert app.state.lab.start_finished.wait(60.0), "the lab's start did not finish"
        scene = app.state.lab.scene
        yield LabServer(url, config.data_dir, scene.port if scene else 0, app)


@pytest.fixture(scope="module")
def lab_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabServer]:
    """A running ``flyingball serve`` equivalent on 127.0.0.1 with its own data dir."""
    # no revoke cool-down: tests revoke a lease and take it again from the same address
    options = {"viser_port": 0, "lease_timeout": 30.0, "revoke_cooldown": 0.0}
    with _lab(tmp_path_factory.mktemp("lab"), **options) as lab:
        yield lab


@pytest.fixture(scope="module")
def emulated_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabServer]:
    """``flyingball serve --rig emulated`` (real moteus driver over the virtual bus,
    rendered camera, real detector), no 3D view."""
    with _lab(tmp_path_factory.mktemp("emulated"), rig="emulated", viser_port=None) as lab:
        yield lab


@contextlib.contextmanager
def serving(app) -> Iterator[int]:
    """Run ``app`` on a real uvicorn at an ephemeral 127.0.0.1 port (in a thread); the port."""
    server = uvicorn.Server(uvicorn_config(app, "127.0.0.1", 0))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    end = time.monotonic() + 30
    while not server.started and thread.is_alive() and time.monotonic() < end:
        time.sleep(0.05)
    if not server.started:
        raise RuntimeError("the lab server did not start")
    try:
        yield server.servers[0].sockets[0].getsockname()[1]
    finally:
        server.should_exit = True
        thread.join(15)


@pytest.fixture(scope="module")
def closer() -> Iterator[list]:
    """Close callables run at the end of the module, in parallel: closing a moteus
    python-can transport waits up to 1 s for its ``can.Notifier`` thread."""
    todo: list = []
    yield todo
    threads = [threading.Thread(target=close) for close in todo]
    for th in threads:
        th.start()
    for th in threads:
        th.join(10.0)
