"""Every command and code sample in the docs runs (so the docs stay true).

The fenced blocks of ``docs/*.md``, ``README.md`` and ``lab_exercises/*.md``:

- shell blocks (```sh, ```console, or an untagged block of commands): each
  ``flyingball ...`` command runs in-process in a scratch directory (``cp`` and
  ``python -c`` lines too); ``flyingball run`` gets ``--duration 1`` unless the line
  says otherwise with a trailing ``# test: ARGS`` comment. A block marked
  ``# needs the rig`` (hardware: the rig config, picamera2, the fdcanusb) is skipped with
  that reason, and so is a block with no ``flyingball`` or ``python -c`` command
  (system set-up: sudo, apt, systemd; the test and benchmark scripts). A hardware
  command without the mark fails. The run's plot is not drawn here
  (tests/test_lab_run.py checks it; drawing is most of a short run).
- a block that talks to ``localhost:8000`` (curl, Python with websockets) runs against
  the real server fixture, curl failing on any HTTP error;
- ```python blocks run in a fresh interpreter with a timeout;
- ```toml blocks that are presets (they set ``pipeline``) load as presets;
- the 422 body shown in docs/api.md is what the server answers.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import textwrap
import tomllib
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from server.cli import main as flyingball
from server.presets import Preset
from tests.conftest import TEACHER_PASSWORD

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([*ROOT.glob("docs/*.md"), ROOT / "README.md", *ROOT.glob("lab_exercises/*.md")])
FENCE = re.compile(r"^([ \t]*)```([\w-]*)[^\n]*\n(.*?)^\1```\s*$", re.M | re.S)  # may be indented
SHELL = {"sh", "console", "shell", "bash", ""}
NEEDS_RIG = "# needs the rig"
HARDWARE = re.compile(r"/etc/flyingball|--rig /|\bcalibrate\b|\bcheck-rig\b|picamera2|fdcanusb")
PREFIX = re.compile(r"^(\$ )?((/opt/flyingball/)?\.venv/bin/)?")
TIMEOUT = 60.0  # s, for one Python sample or one shell block
#: Samples that are wrong today, with why; strict: the test says so once they are fixed.
#: Samples known to fail, with the reason (none now); each is a strict expected failure.
KNOWN_BROKEN: dict[str, str] = {}


@dataclass(frozen=True)
class Block:
    path: Path
    line: int
    lang: str
    text: str

    @property
    def id(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"

    def commands(self) -> list[str]:
        """Logical command lines: continuations joined, ``$ `` prompts and output removed."""
        joined = self.text.replace("\\\n", " ").splitlines()
        prompted = any(line.startswith("$ ") for line in joined)
        out = []
        for line in joined:
            if prompted and not line.startswith("$ "):
                continue  # output in a console transcript
            line = PREFIX.sub("", line.strip(), count=1)
            if line and not line.startswith("#"):
                out.append(line)
        return out


def _blocks() -> list[Block]:
    found = []
    for path in DOCS:
        text = path.read_text()
        for m in FENCE.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            found.append(Block(path, line, m.group(2), textwrap.dedent(m.group(3))))
    return found


def _is_commands(block: Block) -> bool:
    """Tagged shell blocks, or untagged ones whose every line is a command we know."""
    if block.lang not in SHELL:
        return False
    if block.lang:
        return True
    cmds = block.commands()
    known = ("flyingball", "cp", "mkdir", "python", "python3")
    return bool(cmds) and all(c.split()[0] in known for c in cmds)


BLOCKS = _blocks()
SHELL_BLOCKS = [b for b in BLOCKS if _is_commands(b) and "localhost:8000" not in b.text]
SERVER_BLOCKS = [b for b in BLOCKS if "localhost:8000" in b.text and b.lang in SHELL | {"python"}]
PYTHON_BLOCKS = [b for b in BLOCKS if b.lang == "python" and "localhost:8000" not in b.text]
PRESET_BLOCKS = [
    b for b in BLOCKS if b.lang == "toml" and re.search(r"^pipeline\s*=", b.text, re.M)
]


def _ids(blocks: list[Block]) -> list[str]:
    return [b.id for b in blocks]


def test_the_docs_have_samples_of_every_kind():
    """The collection itself: a broken fence pattern would silently test nothing."""
    flyingball_lines = [c for b in SHELL_BLOCKS for c in b.commands() if c.startswith("flyingball")]
    assert len(flyingball_lines) >= 30
    assert len(PYTHON_BLOCKS) >= 3 and len(SERVER_BLOCKS) >= 2 and len(PRESET_BLOCKS) >= 1


def _split_test_args(command: str) -> tuple[list[str], list[str]]:
    """A command's argv and the extra arguments of its ``# test: ARGS`` comment."""
    command, _, comment = command.partition("#")
    extra = comment.strip().removeprefix("test:").split() if "test:" in comment else []
    return shlex.split(command), extra


def _run_flyingball(argv: list[str], extra: list[str]) -> None:
    if argv[0] == "run":
        if "--duration" not in argv + extra:
            extra = ["--duration", "1", *extra]
        rc = flyingball([*argv, *extra, "--quiet"])
        assert rc in (0, 1), f"flyingball {shlex.join(argv)} exited {rc}"  # 1: a criterion failed
        duration = float(extra[extra.index("--duration") + 1]) if "--duration" in extra else None
        if "--out" in argv and duration is not None:
            summary = json.loads((Path(argv[argv.index("--out") + 1]) / "summary.json").read_text())
            assert abs(summary["duration"] - duration) <= 0.0051  # one tick
            assert all(isinstance(c["pass"], bool) for c in summary["criteria"])
    else:
        rc = flyingball([*argv, *extra])
        assert rc == 0, f"flyingball {shlex.join(argv)} exited {rc}"


def _marked(blocks: list[Block]) -> list:
    return [
        pytest.param(b, id=b.id, marks=pytest.mark.xfail(reason=KNOWN_BROKEN[b.id], strict=True))
        if b.id in KNOWN_BROKEN
        else pytest.param(b, id=b.id)
        for b in blocks
    ]


@pytest.mark.parametrize("block", _marked(SHELL_BLOCKS))
def test_shell_sample_runs(block: Block, tmp_path, monkeypatch, capsys):
    cmds = block.commands()
    if NEEDS_RIG in block.text:
        pytest.skip("needs the rig (marked in the doc)")
    unmarked = [c for c in cmds if HARDWARE.search(c)]
    assert not unmarked, f"{block.id}: mark hardware commands '{NEEDS_RIG}': {unmarked}"
    if not any(c.startswith(("flyingball ", "python -c ", "python3 -c ")) for c in cmds):
        pytest.skip(f"not a flyingball sample (system set-up or a script): {cmds[0].split()[0]}")
    (tmp_path / "lab_exercises").symlink_to(ROOT / "lab_exercises")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("server.headless.plot_run", lambda cols, path, title="": path.touch())
    monkeypatch.setattr("getpass.getpass", lambda prompt="": TEACHER_PASSWORD)  # set-password
    for command in cmds:
        argv, extra = _split_test_args(command)
        if argv[0] == "flyingball":
            _run_flyingball(argv[1:], extra)
        elif argv[0] == "cp" and len(argv) == 3:
            shutil.copy(argv[1], argv[2])
        elif argv[:2] == ["mkdir", "-p"]:
            for folder in argv[2:]:
                Path(folder).mkdir(parents=True, exist_ok=True)
        elif argv[0] in ("python", "python3") and argv[1] == "-c":
            done = subprocess.run([sys.executable, *argv[1:]], timeout=TIMEOUT, env=_env())
            assert done.returncode == 0, command
        else:
            pytest.fail(f"{block.id}: no rule to run {command!r} (mark it or extend the test)")
    capsys.readouterr()  # the commands' own output is not under test here


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "NO_PROXY": "127.0.0.1,localhost"}


@pytest.mark.parametrize("block", PYTHON_BLOCKS, ids=_ids(PYTHON_BLOCKS))
def test_python_sample_runs(block: Block):
    done = subprocess.run(
        [sys.executable, "-c", block.text],
        cwd=ROOT,
        env=_env(),
        timeout=TIMEOUT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip(), "a sample that prints nothing shows the reader nothing"


@pytest.mark.parametrize("block", PRESET_BLOCKS, ids=_ids(PRESET_BLOCKS))
def test_preset_sample_is_a_valid_preset(block: Block):
    preset = Preset.from_dict(tomllib.loads(block.text))
    assert preset.name and preset.length > 0


@pytest.mark.parametrize("block", SERVER_BLOCKS, ids=_ids(SERVER_BLOCKS))
def test_api_sample_runs_against_the_server(block: Block, lab_server, tmp_path):
    address = lab_server.url.removeprefix("http://")
    text = block.text.replace("localhost:8000", address)
    with httpx.Client(base_url=lab_server.url) as http:  # free lease, rig armed, as if fresh
        teacher = {"Authorization": f"Bearer {_teacher_token(http)}"}
        http.delete("/api/driver", headers=teacher)
        assert http.post("/api/mode", json={"mode": "hold"}, headers=teacher).status_code == 200
    if block.lang == "python":
        cmd = [sys.executable, "-c", text]
    else:
        curl = 'curl() { command curl -sS --fail-with-body "$@"; echo; }\n'
        cmd = ["bash", "-euo", "pipefail", "-c", curl + text]
    env = {**_env(), "FLYINGBALL_TEACHER_PASSWORD": TEACHER_PASSWORD}  # as set at install
    done = subprocess.run(
        cmd, cwd=tmp_path, env=env, timeout=TIMEOUT, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stdout[-1500:] + done.stderr[-1500:]


def _teacher_token(http: httpx.Client) -> str:
    return http.post("/api/login", json={"password": TEACHER_PASSWORD}).json()["token"]


def test_the_documented_422_is_what_the_server_answers(lab_server):
    api = (ROOT / "docs" / "api.md").read_text()
    documented = json.loads(next(m.group(3) for m in FENCE.finditer(api) if m.group(2) == "json"))
    with httpx.Client(base_url=lab_server.url) as http:
        teacher = {"Authorization": f"Bearer {_teacher_token(http)}"}
        http.delete("/api/driver", headers=teacher)  # an API sample may have left it taken
        token = http.post("/api/driver").json()["token"]
        auth = {"Authorization": f"Bearer {token}"}
        r = http.put("/api/reference", json={"d": 0.2}, headers=auth)
        http.delete("/api/driver", headers=auth)
    assert r.status_code == 422
    assert r.json() == documented
