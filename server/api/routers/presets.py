"""The exercises: list, read, export and import presets; the teacher stores and activates
them; the active one's handout."""

from __future__ import annotations

import tomllib
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import JSONResponse, Response

from server.api.deps import LabDep, Teacher, Token
from server.api.errors import BODY, TEACHER, responses, too_large
from server.api.lab_state import Lab
from server.presets import CRITERIA, PresetError

_IMPORT_MAX_BYTES = 64 * 1024  # a preset file is a few kB

router = APIRouter()


@router.get("/api/presets")
async def list_presets(lab: LabDep) -> dict[str, Any]:
    return {
        "active": lab.preset.name,
        "presets": {n: p.to_dict() for n, p in sorted(lab.store.presets.items())},
        "errors": lab.store.errors,
        "criteria_kinds": {k: {"unit": u, "compare": how} for k, (u, how) in CRITERIA.items()},
    }


@router.get("/api/presets/{name}.toml", responses=responses(404, 422))
async def export_preset(name: str, lab: LabDep):
    """The preset as a TOML file (what ``POST /api/presets/import`` reads back)."""
    if name not in lab.store.presets:
        return JSONResponse({"detail": f"no preset named {name!r}"}, 404)
    disposition = {"Content-Disposition": f'attachment; filename="{name}.toml"'}
    text = lab.store.get(name).to_toml()
    return Response(text, media_type="application/toml", headers=disposition)


@router.post("/api/presets/import", responses=responses(*TEACHER, 413, 507))
async def import_preset(request: Request, lab: Teacher, name: str | None = None):
    """Store a preset from a TOML file's text (the body); ``name`` overrides its own."""
    raw = await request.body()
    if len(raw) > _IMPORT_MAX_BYTES:
        return too_large(_IMPORT_MAX_BYTES)
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise PresetError("toml", "the file is not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise PresetError("toml", f"not valid TOML: {exc}") from None
    except RecursionError:  # tomllib recurses per nesting level (~500 is too many)
        raise PresetError("toml", "not valid TOML: nested too deep") from None
    if name is not None:
        data["name"] = name
    if not isinstance(data.get("name"), str):
        raise PresetError("name", 'give the preset a name: name = "..." in the file or ?name=')
    return await _store_preset(lab, data["name"], data)


@router.get("/api/presets/{name}", responses=responses(404, 422))
async def get_preset(name: str, lab: LabDep) -> dict[str, Any]:
    if name not in lab.store.presets:
        return JSONResponse({"detail": f"no preset named {name!r}"}, 404)
    return lab.store.get(name).to_dict()


@router.put("/api/presets/{name}", responses=responses(*TEACHER, *BODY, 507))
async def put_preset(
    name: str, body: dict[str, Any], lab: LabDep, token: Token, restart: bool = False
):
    """Store a preset; the active one's edit applies to the running exercise at once
    (``restart=true``: the exercise starts afresh with it)."""
    lab.auth.require_teacher(token)
    return await _store_preset(lab, name, body, restart)


async def _store_preset(
    lab: Lab, name: str, data: dict[str, Any], restart: bool = True
) -> dict[str, Any]:
    """Validate and store a teacher's preset; it takes effect at once if it is active."""
    try:
        preset = lab.store.save(name, data)
    except OSError as exc:  # the data dir's disk is full or gone: the old file stays
        raise HTTPException(507, f"cannot save the preset: {exc}") from None
    if preset.name == lab.preset.name:
        await lab.activate(preset, restart)
    return {"ok": True, "preset": preset.to_dict()}


@router.post("/api/presets/{name}/activate", responses=responses(*TEACHER, 404))
async def activate_preset(name: str, lab: Teacher):
    if name not in lab.store.presets:
        return JSONResponse({"detail": f"no preset named {name!r}"}, 404)
    warning = await lab.activate(lab.store.get(name))
    return {"ok": True, "active": name, "warning": warning}


@router.get("/api/handout")
async def handout(lab: LabDep) -> dict[str, Any]:
    return {"preset": lab.preset.name, "title": lab.preset.title,
            "html": lab.store.handout_html(lab.preset)}  # fmt: skip
