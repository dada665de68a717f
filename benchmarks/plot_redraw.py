"""The live plots' redraw cost per plot, in Chromium on this machine.

Starts ``flyingball serve`` on the sim, opens the page, lets the plots fill with the
15 s window of live telemetry (3000 samples at 200 Hz, injected into the page's buffer
so it does not take 15 s), then times the page's own redraw (``drawPlots``) of all four
plots 40 times and divides by four. Also counts the redraws in 2 s with nothing new
(a replay paused at its cursor): the page should do none. Target: under 3 ms per plot.
Prints each figure with its target and one summary line; exits 1 on a miss.
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

from playwright.sync_api import sync_playwright

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script, too
from benchmarks.serve_process import chromium, served

TARGET_MS = 3.0
FILL = """() => {
  const n = 3000, t1 = app.buf.t.length ? app.buf.t[app.buf.t.length - 1] : 0;
  const samples = [];
  for (let i = 0; i < n; i++) {
    const t = t1 - (n - i) * 0.005;
    samples.push({t, d: 0.03 * Math.sin(t), d_ref: 0.03, theta: 0.02 * Math.cos(3 * t),
                  theta_ref: 0.0, tau: 0.1 * Math.sin(5 * t), alpha: null});
  }
  for (const k in app.buf) app.buf[k].length = 0;
  onTelemetry(samples);
}"""
TIME = """(runs) => {
  const out = [];
  for (let i = 0; i < runs; i++) {
    onTelemetry([{t: app.buf.t[app.buf.t.length - 1] + 0.005, d: 0.01, d_ref: 0.03,
                  theta: 0.0, theta_ref: 0.0, tau: 0.0, alpha: null}]);
    const t0 = performance.now();
    drawPlots();
    out.push((performance.now() - t0) / 4);
  }
  return out;
}"""
COUNT_IDLE = """async () => {
  app.replay = { id: "idle", data: structuredClone(app.buf), cursor: 1 };
  app.plotDirty = true;
  drawPlots();  // the replay's first frame; then nothing changes
  const before = LinePlot.draws;  // plot.js counts every canvas redraw
  await new Promise((r) => setTimeout(r, 2000));
  return LinePlot.draws - before;
}"""


def main() -> int:
    with served() as base, sync_playwright() as p:
        if base is None:
            print("the server did not start")
            return 1
        browser = chromium(p)
        page = browser.new_page(viewport={"width": 1366, "height": 768})
        page.route("**/?hideViserLogo*", lambda r: r.abort())  # no 3D view
        page.goto(base)
        page.wait_for_selector("#conn.on")
        page.wait_for_function("app.buf.t.length > 10")
        page.evaluate("() => { app.ws.onmessage = null; }")  # no live batches now
        page.evaluate(FILL)
        page.evaluate(TIME, 5)  # warm-up
        times = page.evaluate(TIME, 40)
        idle = page.evaluate(COUNT_IDLE)
        browser.close()
    median, worst = statistics.median(times), max(times)
    ok = median < TARGET_MS and idle == 0
    print(f"live redraw per plot (3000 samples each): median {median:.2f} ms, max {worst:.2f} ms; "
          f"target < {TARGET_MS} ms: {'ok' if median < TARGET_MS else 'MISS'}")  # fmt: skip
    print(f"redraws in 2 s with no new data: {idle}; target 0: {'ok' if idle == 0 else 'MISS'}")
    print(f"plot redraw: {median:.2f} ms per plot, {idle} idle redraws: "
          f"{'all targets met' if ok else 'target missed'}")  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
