"""The presets a server offers: the shipped ones plus the teacher's, saved atomically.

Shipped presets come from ``lab_exercises/*.toml``; the teacher's live in
``DATA_DIR/presets/<name>.toml`` and override a shipped one of the same name. A broken
file is reported in :attr:`PresetStore.errors` and skipped; the server still starts.
"""

from __future__ import annotations

import html
import os
import re
from pathlib import Path
from typing import Any

from server.presets import Preset, PresetError, load_presets, shipped_presets_dir


class PresetStore:
    def __init__(self, data_dir: Path, shipped: Path | None = None) -> None:
        self.shipped = shipped or shipped_presets_dir()
        self.folder = data_dir / "presets"
        self.folder.mkdir(parents=True, exist_ok=True)
        self.presets: dict[str, Preset] = {}
        self.errors: list[str] = []
        self.reload()

    def reload(self) -> None:
        shipped, errors = load_presets(self.shipped) if self.shipped.is_dir() else ({}, [])
        teacher, teacher_errors = load_presets(self.folder)
        self.presets = {**shipped, **teacher}
        self.errors = errors + [f"data dir: {e}" for e in teacher_errors]

    def get(self, name: str) -> Preset:
        try:
            return self.presets[name]
        except KeyError:
            raise KeyError(f"no preset named {name!r}") from None

    def save(self, name: str, data: dict[str, Any]) -> Preset:
        """Validate and store a teacher preset (write to a temp file, then rename)."""
        data = {**data, "name": data.get("name", name)}
        if data["name"] != name:
            raise PresetError("name", f"must match the URL's name {name!r}")
        preset = Preset.from_dict(data, source=str(self.folder / f"{name}.toml"))
        path = self.folder / f"{preset.name}.toml"
        tmp = path.with_name(path.name + ".tmp")
        with tmp.open("w") as f:
            f.write(preset.to_toml())
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(path)
        self.presets[preset.name] = preset
        return preset

    def handout_html(self, preset: Preset) -> str:
        """The preset's handout rendered from Markdown ('' when it has none)."""
        if not preset.handout:
            return ""
        for folder in (self.folder, self.shipped):
            path = folder / preset.handout
            if path.is_file():
                return render_markdown(path.read_text())
        return f"<p>The handout {preset.handout} is missing.</p>"


#: code (left as it is), display math $$...$$, inline math $...$
_MATH = re.compile(
    r"(```.*?```|`[^`\n]*`)|\$\$(.+?)\$\$"
    r"|(?<![\\$])\$([^\s$](?:(?:(?!\n\n)[^$])*?[^\s$])?)\$",  # inline: within a paragraph
    re.S,
)


def render_markdown(text: str) -> str:
    """A handout as HTML, its LaTeX math as MathML (rendered here: no script, no CDN)."""
    import markdown  # here: the server starts without them (0.15 s)
    from latex2mathml.converter import convert as latex_to_mathml

    maths: dict[str, str] = {}

    def stash(m: re.Match) -> str:
        if m.group(1) is not None:
            return m.group(1)
        display = m.group(2) is not None
        tex = (m.group(2) if display else m.group(3)).strip()
        key = f"MATH{len(maths)}PLACEHOLDER"
        try:
            maths[key] = latex_to_mathml(tex, display="block" if display else "inline")
        except Exception:  # the converter raises many kinds: show the source instead
            maths[key] = f"<code>{html.escape(m.group(0))}</code>"
        return key

    out = markdown.markdown(_MATH.sub(stash, text), extensions=["tables", "fenced_code"])
    return re.sub(r"MATH\d+PLACEHOLDER", lambda m: maths[m.group(0)], out)
