"""The Pi's systemd unit (deploy/flyingball.service) keeps the promises the docs make of it:
it starts the installed lab without pip or the network, and it may open enough files for
the connection limits the server sets itself (issues 15 and 17)."""

from __future__ import annotations

import configparser
from pathlib import Path

from server.api.guard import MAX_CONNECTIONS_PER_CLIENT
from server.api.serve import MAX_CONNECTIONS

UNIT = Path(__file__).resolve().parents[1] / "deploy" / "flyingball.service"


def _unit() -> configparser.ConfigParser:
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # systemd's keys are case-sensitive
    unit.read(UNIT)
    return unit


def test_the_unit_starts_the_installed_lab_offline() -> None:
    unit = _unit()
    service = unit["Service"]
    command = service["ExecStart"].split()
    assert command[0] == "/opt/flyingball/.venv/bin/flyingball" and command[1] == "serve"
    assert not any(word in service["ExecStart"] for word in ("pip", "ensure-venv", "scripts/"))
    waits = " ".join(unit["Unit"].get(k, "") for k in ("After", "Wants", "Requires"))
    assert "network-online.target" not in waits  # it does not wait for a network


def test_the_unit_may_open_more_files_than_the_server_allows_connections() -> None:
    """uvicorn answers 503 beyond MAX_CONNECTIONS; below the file limit, so that a flood
    meets the server's own limits (and STOP still gets a socket), never EMFILE."""
    limit = int(_unit()["Service"]["LimitNOFILE"])
    assert limit >= 2 * MAX_CONNECTIONS > MAX_CONNECTIONS_PER_CLIENT
