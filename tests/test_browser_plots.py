"""The live plots in Debian's Chromium (Playwright): what a student reads on them.

With telemetry flowing, every plot draws its traces on its canvas, the time axis is
labelled, the legend sits above the data (never over it), hovering shows the time and
every trace's value in the axis's unit, a missing value breaks a line (no line to zero)
and a paused replay draws nothing more. Redraws are counted through plot.js's
``LinePlot.draws``; no timing thresholds here (``benchmarks/plot_redraw.py`` times them).
"""

from __future__ import annotations

import re
import shutil

import pytest

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)
ARGS = ["--no-sandbox", "--disable-background-networking"]
PLOTS = ("plot-d", "plot-theta", "plot-tau", "plot-alpha")
#: coloured pixels (a trace's, not the grey grid, frame and labels) in a canvas
COLOURED = """canvas => {
  const {data} = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height);
  let n = 0;
  for (let i = 0; i < data.length; i += 4) {
    const [r, g, b, a] = [data[i], data[i + 1], data[i + 2], data[i + 3]];
    if (a > 128 && Math.max(r, g, b) - Math.min(r, g, b) > 60) n++;
  }
  return n;
}"""
#: a plot of its own: y = 0, 10, -, -, 10, 0 at t = 0..5; coloured pixels in the column
#: at t = 2.5 (in the gap) and at t = 0.5
GAP = """async () => {
  const box = document.createElement("div");
  box.className = "plot";
  box.style.width = "400px";
  document.body.append(box);
  const plot = new LinePlot(box, {title: "gap", axis: "d", unit: "mm", names: ["d"],
                                  xLabel: "time since the run's start, s"});
  await new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)));
  plot.setData([0, 1, 2, 3, 4, 5], [[0, 10, null, NaN, 10, 0]], 0, 5, null);
  const dpr = plot.canvas.width / plot.width;
  const ctx = plot.ctx;
  const column = (t) => {
    const {left, right} = PLOT_MARGIN;
    const x = Math.round((left + t / 5 * (plot.width - left - right)) * dpr);
    const {data} = ctx.getImageData(x, 0, 1, plot.canvas.height);
    let n = 0;
    for (let i = 0; i < data.length; i += 4) {
      if (data[i + 3] > 128 && Math.max(data[i], data[i + 1], data[i + 2])
          - Math.min(data[i], data[i + 1], data[i + 2]) > 60) n++;
    }
    return n;
  };
  const out = {gap: column(2.5), line: column(0.5)};
  box.remove();
  return out;
}"""


@pytest.fixture(scope="module")
def page(lab_server):
    """The lab page at 1280x1100, twice the pixels per CSS px (a laptop's HiDPI screen)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        context = browser.new_context(viewport={"width": 1280, "height": 1100},
                                      device_scale_factor=2)  # fmt: skip
        context.route(f"**:{lab_server.viser_port}/**", lambda route: route.abort())  # no 3D
        page = context.new_page()
        page.goto(lab_server.url)
        page.wait_for_selector("#conn.on")
        page.wait_for_function("Number(document.querySelector('#plot-d').dataset.points) > 200")
        yield page
        browser.close()


def test_every_plot_draws_its_traces_under_a_legend_with_a_time_axis(page):
    page.wait_for_timeout(500)  # a few redraws with the state's run start
    for plot in PLOTS:
        canvas = page.locator(f"#{plot} canvas")
        size = canvas.evaluate("c => [c.width, c.height, c.clientWidth, c.clientHeight]")
        assert size[0] == 2 * size[2] and size[1] == 2 * size[3] and size[3] > 50, size
        assert canvas.evaluate(COLOURED) > 200, plot  # the traces, in their colours
        assert page.inner_text(f"#{plot} .plot-xlabel") == "time since the run's start, s"
        legend = page.locator(f"#{plot} .plot-legend").bounding_box()
        area = canvas.bounding_box()
        assert legend["height"] > 0 and legend["y"] + legend["height"] <= area["y"], plot
    assert page.inner_text("#plot-d .plot-legend").split("\n") == [
        "d camera", "d true (sim)", "d_ref", "d model"
    ]  # fmt: skip
    # the model beside the rig (server.twin) in the 3D view's ghost colour
    model = page.locator("#plot-theta .plot-legend .plot-key", has_text="θ model")
    colour = model.locator(".plot-swatch").evaluate("e => getComputedStyle(e).backgroundColor")
    assert colour == "rgb(245, 158, 11)"


def test_hovering_shows_the_time_and_every_value_in_mm(page):
    page.wait_for_function(  # the page's data reaches across the middle of its window
        "(p => p.t[0] < p.x0 + 0.4 * (p.x1 - p.x0) && p.t.at(-1) > p.x0 + 0.6 * (p.x1 - p.x0))"
        "(app.plots[0])",
        timeout=30000,
    )
    box = page.locator("#plot-d canvas").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.wait_for_selector("#plot-d .plot-readout:not([hidden])")
    page.wait_for_selector("#plot-d .plot-hover:not([hidden])")
    text = page.inner_text("#plot-d .plot-readout")
    assert re.match(r"\d+\.\d\d s", text), text
    values = re.findall(r"(d camera|d true \(sim\)|d_ref) (-?\d+\.\d+) mm", text)
    assert [name for name, _ in values] == ["d camera", "d true (sim)", "d_ref"], text
    for part in ("title", "legend"):  # the readout is in their place
        assert page.locator(f"#plot-d .plot-{part}").is_hidden()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] + 200)  # away
    page.wait_for_selector("#plot-d .plot-readout", state="hidden")
    assert page.locator("#plot-d .plot-legend").is_visible()


def test_a_missing_value_breaks_the_line(page):
    columns = page.evaluate(GAP)
    assert columns["line"] > 0 and columns["gap"] == 0, columns


def test_a_paused_replay_draws_nothing_more(page):
    page.evaluate("""() => {
      app.replay = { id: "paused", data: structuredClone(app.buf), cursor: 1 };
      app.plotDirty = true;
      window.drawsBefore = LinePlot.draws;
    }""")
    page.wait_for_function("LinePlot.draws >= window.drawsBefore + 4")  # its first frame
    drawn = page.evaluate("LinePlot.draws")
    page.wait_for_timeout(1000)  # live telemetry goes on arriving
    assert page.evaluate("LinePlot.draws") == drawn
    page.evaluate("() => { app.replay = null; app.plotDirty = true; }")  # back to live
    page.wait_for_function(f"LinePlot.draws > {drawn}")
