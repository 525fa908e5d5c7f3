"""report.html in a real browser: headless Chromium opens the page from disk (no network), the
plots render (a canvas in the 3-D view, a non-blank screenshot) and the console shows no error."""

import re
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest

from ckboo.planning.fmo import FluenceOptimizer
from ckboo.planning.plan_quality import PatientPlans
from ckboo.report.html_report import patient_view, write_html_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
         "--use-angle=swiftshader", "--virtual-time-budget=15000", "--window-size=1400,2400"]


def _browse(page, *extra):
    done = subprocess.run([CHROMIUM, *FLAGS, "--enable-logging=stderr", "--v=0", *extra,
                           page.as_uri()], capture_output=True, text=True, timeout=180)
    console = [ln for ln in done.stderr.splitlines() if ":CONSOLE" in ln]
    errors = [ln for ln in console if re.search(r"Uncaught|Error|Failed to load", ln)
              and "GL Driver Message" not in ln]
    return done.stdout, errors


@pytest.fixture(scope="module")
def page(mini_patient, tmp_path_factory):
    opt = FluenceOptimizer(mini_patient)
    plans = {"ils": opt.solve([5, 1, 3]), "clinical": opt.solve([1, 2, 3, 4, 5, 6, 7, 8])}
    view = patient_view(PatientPlans("mini", plans, opt))
    t1 = pd.DataFrame({"instance": ["mini", "mini"], "method": ["ils", "clinical"],
                       "objective": [2.25, np.nan], "status": ["feasible", "reference"]})
    t2 = pd.DataFrame([{"instance": "mini", "method": m, "structure": "Target", "metric": "D95",
                        "value": 60.0, "unit": "Gy"} for m in plans])
    out = tmp_path_factory.mktemp("html")
    return write_html_report(out, t1, t2, [view], "ils", {"command": "test"}), view


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium not installed (Debian: apt-get install "
                    "chromium); the browser test of report.html is skipped")
def test_report_renders_in_chromium(page):
    path, view = page
    dom, errors = _browse(path, "--dump-dom")
    assert errors == []
    three_d = dom[dom.index('id="anatomy-mini"'):dom.index('id="dvh-mini"')]
    assert "<canvas" in three_d  # the WebGL scene was drawn
    assert dom.count('class="scatterlayer') >= 1  # the DVH panels were drawn
    assert 'src="plotly-' in dom and "cdn" not in dom.split("<body")[0].lower()
    shot = path.parent / "shot.png"
    _browse(path, f"--screenshot={shot}")
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)
    assert img.shape[0] >= 2000 and img[..., :3].std() > 0.05  # not a blank page
    assert set(view.dvh) >= {"Target", "Right Lung", "Spinal Cord"}
    # each structure on its own dose axis: the cord's axis ends far below the target's
    assert view.dvh["Spinal Cord"]["dose"][-1] < 0.5 * view.dvh["Target"]["dose"][-1]


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium not installed")
def test_the_console_check_catches_an_error(page, tmp_path):
    path, _ = page
    broken = path.parent / "broken.html"
    broken.write_text(path.read_text().replace("</body>", "<script>noSuchFunction()</script></body>"))
    _, errors = _browse(broken, "--dump-dom")
    assert errors and "noSuchFunction" in errors[0]
