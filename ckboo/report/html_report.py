"""``report.html``: the report to look at, beside report.md, offline.

Per patient: the anatomy and the beam nodes in 3-D with each method's robot path (click a
method in the legend to show or hide it), the DVHs with hover (each structure on its own dose
axis), and Tables 1 and 2 as HTML tables sorted by a click on a column. The page loads plotly
from ``plotly-<version>.min.js`` beside it, written by the run when missing and committed with
``results/`` (about 4.7 MB once per plotly version), so the page opens from a clone with no
network; nothing is ever fetched.
"""

from __future__ import annotations

import html
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.colors import to_hex

from ckboo.core.atomic import write_text_atomic
from ckboo.planning.dvh import dvh_curve
from ckboo.planning.plan_quality import DVH_STRUCTURES, PatientPlans
from ckboo.report.figures import method_color

TABLE1_COLUMNS = ("instance", "method", "objective", "distance_term", "dose_term", "spread_term",
                  "gap", "bound_source", "arm_distance_mm", "treatment_time_min",
                  "mu_per_fraction", "n_beams", "exec_time_s", "status", "stop")
MAX_POINTS_PER_STRUCTURE = 1500  # surface voxels drawn in 3-D (a deterministic stride)
DVH_BINS = 201
ANATOMY_3D = {"Target": "red", "Right Lung": "deepskyblue", "Left Lung": "dodgerblue",
              "Heart": "magenta", "Esophagus": "limegreen", "Spinal Cord": "gold",
              "Trachea": "cyan", "Ribs": "wheat"}


@dataclass(frozen=True)
class PatientView:
    """What the page draws of one patient: small enough to embed as JSON."""

    name: str
    structures: dict[str, list[list[float]]]  # name -> [[x...], [y...], [z...]] surface points
    nodes: list[list[float]]  # beam node coordinates (mm), home first
    isocenter: list[float]
    paths: dict[str, list[int]]  # method -> its sequence (node indices)
    dvh: dict[str, dict[str, list[float]]]  # structure -> {"dose": bins, method: volume %}


def _surface_points(mask: np.ndarray, origin: np.ndarray, spacing: float) -> list[list[float]]:
    inner = mask.copy()
    for axis in range(3):
        for shift in (1, -1):
            inner &= np.roll(mask, shift, axis=axis)
    idx = np.argwhere(mask & ~inner)
    if len(idx) > MAX_POINTS_PER_STRUCTURE:
        idx = idx[np.linspace(0, len(idx) - 1, MAX_POINTS_PER_STRUCTURE).astype(int)]
    pts = origin + idx * spacing
    return [[round(float(v), 1) for v in pts[:, k]] for k in range(3)]


def patient_view(pp: PatientPlans) -> PatientView:
    patient = pp.optimizer.patient
    ph = patient.phantom
    scan = ph.in_scan()
    structures = {n: _surface_points(ph.masks[n] & scan, ph.origin, ph.spacing)
                  for n in ANATOMY_3D if n in ph.masks and ph.masks[n].any()}
    rows = pp.optimizer.rows_full
    dvh: dict[str, dict[str, list[float]]] = {}
    for s in DVH_STRUCTURES:
        if s not in rows or rows[s].size == 0:
            continue
        top = max(float(p.dose_gy[rows[s].rows].max()) for p in pp.plans.values())
        bins = np.linspace(0.0, max(top, 1e-3) * 1.02, DVH_BINS)
        entry = {"dose": [round(float(v), 4) for v in bins]}
        for m, plan in pp.plans.items():
            entry[m] = [round(float(v), 3)
                        for v in dvh_curve(plan.dose_gy[rows[s].rows], bins, rows[s].volume)]
        dvh[s] = entry
    return PatientView(pp.instance, structures,
                       [[round(float(v), 2) for v in c] for c in patient.nodes.coords],
                       [round(float(v), 2) for v in patient.isocenter],
                       {m: [int(b) for b in p.beams] for m, p in pp.plans.items()}, dvh)


def plotly_asset(out_dir: Path) -> str:
    """Write plotly's JavaScript beside the page once (per version); its file name."""
    import plotly
    from plotly.offline import get_plotlyjs

    name = f"plotly-{plotly.__version__}.min.js"
    path = Path(out_dir) / name
    js = get_plotlyjs()
    if not path.is_file() or path.read_text(encoding="utf-8") != js:
        write_text_atomic(path, js)
    return name


def _cell(v: object) -> str:
    if isinstance(v, float):
        return "" if np.isnan(v) else f"{v:.6g}"
    return html.escape(str(v))


def _table(df: pd.DataFrame, table_id: str) -> str:
    head = "".join(f"<th onclick=\"sortTable('{table_id}', {k})\">{html.escape(str(c))}</th>"
                   for k, c in enumerate(df.columns))
    body = []
    for row in df.itertuples(index=False):
        body.append("<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in row) + "</tr>")
    return (f'<table id="{table_id}" class="sortable"><thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(body)}</tbody></table>")


_SCRIPT = """
function sortTable(id, col) {
  const t = document.getElementById(id), body = t.tBodies[0];
  const rows = Array.from(body.rows);
  const asc = t.dataset.col == col ? t.dataset.asc != "1" : true;
  rows.sort((a, b) => {
    const x = a.cells[col].textContent, y = b.cells[col].textContent;
    const nx = parseFloat(x), ny = parseFloat(y);
    const c = (!isNaN(nx) && !isNaN(ny)) ? nx - ny : x.localeCompare(y);
    return asc ? c : -c;
  });
  rows.forEach(r => body.appendChild(r));
  t.dataset.col = col; t.dataset.asc = asc ? "1" : "0";
}
function drawPatient(p, colors, headline) {
  const traces = [];
  for (const [name, pts] of Object.entries(p.structures)) {
    traces.push({type: "scatter3d", mode: "markers", name: name, x: pts[0], y: pts[1], z: pts[2],
      marker: {size: 1.6, color: p.anatomyColors[name], opacity: 0.35}, hoverinfo: "name",
      legendgroup: "anatomy"});
  }
  const nodes = p.nodes.slice(1);
  traces.push({type: "scatter3d", mode: "markers", name: "beam nodes",
    x: nodes.map(c => c[0]), y: nodes.map(c => c[1]), z: nodes.map(c => c[2]),
    text: nodes.map((c, k) => "node " + (k + 1)), hoverinfo: "text",
    marker: {size: 2.5, color: "grey"}});
  for (const [m, seq] of Object.entries(p.paths)) {
    const order = [0, ...seq, 0];
    traces.push({type: "scatter3d", mode: "lines+markers", name: m + " path",
      legendgroup: m, visible: m == headline ? true : "legendonly",
      x: order.map(i => p.nodes[i][0]), y: order.map(i => p.nodes[i][1]),
      z: order.map(i => p.nodes[i][2]), text: order.map(i => m + ": node " + i),
      hoverinfo: "text", line: {color: colors[m], width: 4}, marker: {size: 3, color: colors[m]}});
  }
  Plotly.newPlot("anatomy-" + p.name, traces,
    {title: {text: p.name + ": anatomy, beam nodes and each method's robot path (home first)"},
    height: 640, margin: {l: 0, r: 0, t: 40, b: 0},
    scene: {aspectmode: "data", xaxis: {title: {text: "x left (mm)"}},
            yaxis: {title: {text: "y superior (mm)"}}, zaxis: {title: {text: "z anterior (mm)"}}}},
    {responsive: true});
  const names = Object.keys(p.dvh), cols = 4, rows = Math.ceil(names.length / cols);
  const dtraces = [], layout = {
    title: {text: p.name + ": cumulative DVH (each panel on its structure's own dose range)"},
    height: 300 * rows, grid: {rows: rows, columns: cols, pattern: "independent", ygap: 0.35},
    showlegend: true, margin: {t: 60}};
  names.forEach((s, k) => {
    const ax = k == 0 ? "" : String(k + 1);
    for (const [m, v] of Object.entries(p.dvh[s])) {
      if (m == "dose") continue;
      dtraces.push({type: "scatter", mode: "lines", name: m, legendgroup: m, showlegend: k == 0,
        x: p.dvh[s].dose, y: v, xaxis: "x" + ax, yaxis: "y" + ax, line: {color: colors[m]},
        hovertemplate: s + " " + m + ": %{y:.1f} % at %{x:.2f} Gy<extra></extra>"});
    }
    layout["xaxis" + ax] = {title: {text: s + " dose (Gy)"}};
    layout["yaxis" + ax] = {title: {text: "volume (%)"}, range: [0, 102]};
  });
  Plotly.newPlot("dvh-" + p.name, dtraces, layout, {responsive: true});
}
"""


def write_html_report(out_dir: Path, table1: pd.DataFrame, table2: pd.DataFrame | None,
                      views: Sequence[PatientView], headline: str | None,
                      info: Mapping | None = None) -> Path:
    out_dir = Path(out_dir)
    js = plotly_asset(out_dir)
    methods = sorted({m for v in views for m in v.paths} | set(table1.get("method", [])))
    colors = {m: to_hex(method_color(m)) for m in methods}
    t1 = table1[[c for c in TABLE1_COLUMNS if c in table1.columns]]
    parts = [f"<h2>Table 1: objective, its parts and time</h2>{_table(t1, 'table1')}"]
    if table2 is not None and len(table2):
        piv = table2[table2["structure"] != "Plan"].pivot_table(
            index=["instance", "structure", "metric"], columns="method", values="value",
            sort=False).reset_index()
        parts.append(f"<h2>Table 2: dose-volume parameters (Gy; V in %)</h2>"
                     f"{_table(piv, 'table2')}")
    for v in views:
        parts.append(f'<h2 id="{html.escape(v.name)}">{html.escape(v.name)}</h2>'
                     f'<div id="anatomy-{html.escape(v.name)}" class="plot3d"></div>'
                     f'<div id="dvh-{html.escape(v.name)}" class="plot"></div>')
    payload = [{**v.__dict__, "anatomyColors": ANATOMY_3D} for v in views]
    when = html.escape(str((info or {}).get("command", "")))
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>ckboo report</title>
<script src="{js}"></script>
<style>
body {{ font-family: sans-serif; margin: 1.5em; }}
table.sortable {{ border-collapse: collapse; font-size: 12px; margin-bottom: 2em; }}
table.sortable th {{ cursor: pointer; background: #eee; position: sticky; top: 0; }}
table.sortable td, table.sortable th {{ border: 1px solid #ccc; padding: 2px 6px; }}
</style></head><body>
<h1>CyberKnife beam orientation and trajectory: the comparison</h1>
<p>Made by <code>{when}</code>. Click a column to sort; click a method in a legend to show or
hide its path or curves. The same numbers as report.md and the CSV files beside this page.</p>
{''.join(parts)}
<script>{_SCRIPT}
const colors = {json.dumps(colors)};
const patients = {json.dumps(payload, separators=(",", ":"))};
patients.forEach(p => drawPatient(p, colors, {json.dumps(headline)} in p.paths ? {json.dumps(headline)}
  : Object.keys(p.paths)[0]));
</script></body></html>
"""
    return write_text_atomic(out_dir / "report.html", page)
