"""Handouts render their LaTeX to MathML on the server: no raw TeX reaches the page."""

from __future__ import annotations

import re

import pytest

from server.api.preset_store import PresetStore, render_markdown
from server.presets import load_presets, shipped_presets_dir

SHIPPED, _ = load_presets(shipped_presets_dir())
HANDOUTS = sorted({p.handout for p in SHIPPED.values() if p.handout})


def test_inline_display_and_code():
    html = render_markdown(
        "The gain $K_p = 0.0031$ and `kp_$x` in code.\n\n$$\\theta_{\\mathrm{ref}} = -S e$$\n"
    )
    assert html.count("<math") == 2
    assert 'display="block"' in html and 'display="inline"' in html
    assert "<code>kp_$x</code>" in html  # code keeps its dollars
    assert "$" not in html.replace("<code>kp_$x</code>", "")


@pytest.mark.parametrize("name", HANDOUTS)
def test_every_handout_has_no_raw_latex(tmp_path, name):
    preset = next(p for p in SHIPPED.values() if p.handout == name)
    html = PresetStore(tmp_path).handout_html(preset)
    source = (shipped_presets_dir() / name).read_text()
    assert html.count("<math") >= source.count("$$") // 2 > 0 or "$" not in source
    text = re.sub(r"<code>.*?</code>|<pre>.*?</pre>", "", html, flags=re.S)
    for raw in ("$$", "\\left", "\\frac", "\\mathrm", "\\theta"):
        assert raw not in text, (name, raw)
