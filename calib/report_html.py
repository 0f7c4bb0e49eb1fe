"""The report page as HTML: one self-contained file, figures inline.

Pure string assembly from data the caller gathered (:mod:`calib.report`):
no store, no matplotlib here. The page loads nothing: styles are inline,
figures are ``data:`` URIs, there is no script. Every string from a study or
a store is escaped.

The calibrated table is rendered from the document ``calib export --format
json`` prints (:func:`calib.export.render`), cell by cell: each ``<td>`` names
its export column(s) in ``data-columns`` and holds the exported value, as
JSON, in ``data-value``; the text shown is that value rounded for reading.
Columns the table does not know yet (intervals, out-of-sample errors) are
shown after the known ones under their export names, so the page shows
whatever the export holds.
"""

from __future__ import annotations

import html
import json
import math
import re
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

__all__ = [
    "Figure",
    "MoistureSection",
    "Page",
    "calibration_table",
    "diagnosis_missing",
    "format_value",
    "render_diagnosis",
    "render_page",
]

_LOAD_COLUMN = re.compile(r"^(tau_lab|tau_sim|rel_error)_(?P<load>[0-9.eE+-]+)kpa(_pct)?$")
_LOAD_LABELS = {"tau_lab": "τ lab", "tau_sim": "τ sim", "rel_error": "error [%]"}
_COUNT_COLUMNS = ("trials_used", "trials_failed", "best_trial", "runs_peak_at_end")


@dataclass(frozen=True)
class Figure:
    caption: str
    uri: str  # a data: URI
    alt: str


@dataclass
class MoistureSection:
    moisture_pct: float
    summary: str  # one line: best trial, its objective, trials done / failed / running
    figures: list[Figure]
    failed: list[tuple[int, str, str]]  # (trial number, parameters, reason)
    notes: list[str] = field(default_factory=list)


@dataclass
class Page:
    title: str
    facts: list[tuple[str, str]]  # (label, value) at the top
    state: str  # finished | running | stopped
    status: str  # the sentence about the state, with the time written
    export_doc: dict[str, Any]  # what `calib export --format json` prints
    fits_figure: Figure | None
    sections: list[MoistureSection]
    diagnosis_html: str
    refresh_s: int | None = None  # while watching a running study: reload every N s


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def format_value(value: Any, column: str = "") -> str:
    """A table value for reading: 4 significant digits, thousands whole, counts as integers, '–' for none."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "–"
        if column in _COUNT_COLUMNS and value.is_integer():
            return str(int(value))
        a = abs(value)
        if a == 0:
            return "0"
        if a >= 1e4:
            return f"{value:,.0f}"
        if a >= 1e-3:
            return f"{value:.4g}"
        return f"{value:.3e}"
    return str(value)


# --------------------------------------------------------------------------- the calibrated table


@dataclass(frozen=True)
class _Column:
    group: str
    label: str
    keys: tuple[str, ...]


def _same_everywhere(records: Sequence[dict[str, Any]], a: str, b: str) -> bool:
    return all(r.get(a) == r.get(b) for r in records)


def _columns(records: Sequence[dict[str, Any]]) -> list[_Column]:
    names: list[str] = []
    for r in records:
        names += [k for k in r if k not in names]
    left = list(names)
    cols: list[_Column] = []

    def take(group: str, label: str, *keys: str) -> None:
        present = tuple(k for k in keys if k in left)
        if present:
            cols.append(_Column(group, label, present))
            for k in present:
                left.remove(k)

    take("", "x [%]", "moisture_pct")
    for a, b, tied, la, lb in (("cohesion_normal_pa", "cohesion_shear_pa", "σcoh = τcoh [Pa]", "σcoh [Pa]", "τcoh [Pa]"),
                               ("eta_roll", "eta_twist", "ηr = ηtw [–]", "ηr [–]", "ηtw [–]")):
        if a in left and b in left and _same_everywhere(records, a, b):
            take("calibrated", tied, a, b)
        else:
            take("calibrated", la, a)
            take("calibrated", lb, b)
    take("envelope", "φ lab [°]", "friction_angle_lab_deg")
    take("envelope", "φ sim [°]", "friction_angle_sim_deg")
    take("envelope", "c lab [kPa]", "cohesion_lab_kpa")
    take("envelope", "c sim [kPa]", "cohesion_sim_kpa")
    loads = sorted({m.group("load") for k in left if (m := _LOAD_COLUMN.match(k))}, key=float)
    for load in loads:
        for kind, label in _LOAD_LABELS.items():
            key = f"{kind}_{load}kpa_pct" if kind == "rel_error" else f"{kind}_{load}kpa"
            take(f"σ = {load} kPa (τ in kPa)", label, key)
    take("error", "mean [%]", "mean_error_pct")
    take("error", "max [%]", "max_error_pct")
    take("error", "objective [%]", "objective")
    take("error", "± se [%]", "objective_se")
    take("error", "replicates", "replicates")
    take("out of sample", "error [%]", "oos_error_pct")
    take("out of sample", "± se [%]", "oos_error_se_pct")
    take("out of sample", "samples", "oos_samples")
    take("out of sample", "exact model [%]", "oos_floor_pct")
    for k in sorted(k for k in left if k.startswith("interval_low_")):
        name = k[len("interval_low_"):]
        take(f"interval of {name}", "low", k)
        take(f"interval of {name}", "high", f"interval_high_{name}")
    take("trials", "used", "trials_used")
    take("trials", "failed", "trials_failed")
    take("trials", "best #", "best_trial")
    take("trials", "runs peaking at the end", "runs_peak_at_end")
    for k in list(left):  # what the export gained since (intervals, out-of-sample error): under its own name
        take("more", k, k)
    return cols


def calibration_table(export_doc: dict[str, Any]) -> str:
    """The ``<table id="calibration">``: one row per moisture, every export column in a cell."""
    records = export_doc.get("table", [])
    cols = _columns(records)
    groups: list[tuple[str, int]] = []
    for c in cols:
        if groups and groups[-1][0] == c.group:
            groups[-1] = (c.group, groups[-1][1] + 1)
        else:
            groups.append((c.group, 1))
    out = ['<table id="calibration" class="calibration">', "<thead>", "<tr>"]
    out += [f'<th colspan="{n}" class="group">{_e(g)}</th>' for g, n in groups]
    out += ["</tr>", "<tr>"]
    out += [f'<th data-columns="{_e(" ".join(c.keys))}">{_e(c.label)}</th>' for c in cols]
    out += ["</tr>", "</thead>", "<tbody>"]
    for r in records:
        out.append("<tr>")
        for c in cols:
            value = r.get(c.keys[0])
            cls = ' class="num"' if isinstance(value, (int, float)) and not isinstance(value, bool) else ""
            out.append(f'<td{cls} data-columns="{_e(" ".join(c.keys))}" data-value="{_e(json.dumps(value))}">'
                       f"{_e(format_value(value, c.keys[0]))}</td>")
        out.append("</tr>")
    out += ["</tbody>", "</table>"]
    return "\n".join(out)


_FIT_LABELS = {"cohesion_normal_pa": "σcoh", "cohesion_shear_pa": "τcoh", "eta_roll": "ηr", "eta_twist": "ηtw"}


def _fits(export_doc: dict[str, Any]) -> str:
    fits = export_doc.get("fits", {})
    if not fits:
        return "<p>No fits against moisture: fewer than two moisture contents are calibrated.</p>"
    out = ["<ul class=\"fits\">"]
    for column, fit in fits.items():
        coeffs = fit.get("coefficients", [])
        degree = int(fit.get("degree", len(coeffs) - 1))
        terms = []
        for i, c in enumerate(coeffs):
            power = degree - i
            x = "" if power == 0 else ("·x" if power == 1 else f"·x<sup>{power}</sup>")
            sign = ("−" if c < 0 else "") if i == 0 else (" − " if c < 0 else " + ")
            terms.append(f"{sign}{_e(format_value(abs(c)))}{x}")
        r2 = fit.get("r2")
        out.append(f'<li data-fit="{_e(column)}" data-value="{_e(json.dumps(fit))}">'
                   f"{_e(_FIT_LABELS.get(column, column))}(x) = {''.join(terms)}"
                   f" &nbsp;(degree {degree}, r² {_e(format_value(r2))})</li>")
    out.append("</ul>")
    return "\n".join(out)


# --------------------------------------------------------------------------- diagnosis


def diagnosis_missing(study_file: str) -> str:
    """The one line shown while the study has no diagnosis (no diagnosis.json in its default folder)."""
    return (f'<p class="missing">No diagnosis yet; run '
            f"<code>calib diagnose {_e(study_file)}</code> to find where the gap to the lab lies and which effect "
            f"explains it (it writes diagnosis.json beside the study file, which this page reads).</p>")


def render_diagnosis(result: dict[str, Any]) -> str:
    """The diagnosis section's body from a diagnosis result.

    Expected keys (all but ``verdict`` optional):

    - ``verdict``: one sentence;
    - ``effects``: ranked list of ``{"name", "explained_pct", "p_value", "strength", "strength_interval",
      "detectable", "unit"}`` (``explained_pct``: the share of the gap the effect explains beyond re-tuning σcoh
      and η; ``detectable``: the smallest |strength| the screening finds with 80 % probability);
    - ``residuals``: list of ``{"moisture_pct", "normal_stress_kpa", "residual_kpa", "scatter_kpa"}``
      (τsim − τlab at the calibrated parameters, and the half-width of the simulation's scatter band);
    - ``envelopes``: list of ``{"moisture_pct", "effect", "before": {"friction_angle_deg", "cohesion_kpa"},
      "after": {...}}`` (the envelope without and with the effect).
    """
    out = [f'<p class="verdict"><strong>Verdict:</strong> {_e(result.get("verdict", "–"))}</p>']
    effects = result.get("effects") or []
    if effects:
        out += ['<table class="diagnosis effects"><thead><tr><th>rank</th><th>effect</th><th>gap explained [%]</th>'
                "<th>p</th><th>strength</th><th>interval</th><th>detectable from |strength|</th><th>unit</th>"
                "</tr></thead><tbody>"]
        for rank, eff in enumerate(effects, 1):
            interval = eff.get("strength_interval")
            shown = "–" if not interval else f"{format_value(interval[0])} – {format_value(interval[1])}"
            out.append(f"<tr><td>{rank}</td><td>{_e(eff.get('name', '?'))}</td>"
                       f"<td class=\"num\">{_e(format_value(eff.get('explained_pct')))}</td>"
                       f"<td class=\"num\">{_e(format_value(eff.get('p_value')))}</td>"
                       f"<td class=\"num\">{_e(format_value(eff.get('strength')))}</td><td>{_e(shown)}</td>"
                       f"<td class=\"num\">{_e(format_value(eff.get('detectable')))}</td><td>{_e(eff.get('unit') or '')}</td></tr>")
        out.append("</tbody></table>")
    residuals = result.get("residuals") or []
    if residuals:
        out += ['<table class="diagnosis residuals"><thead><tr><th>x [%]</th><th>σ [kPa]</th>'
                "<th>τsim − τlab [kPa]</th><th>scatter ± [kPa]</th><th>beyond the scatter</th></tr></thead><tbody>"]
        for r in residuals:
            res, band = r.get("residual_kpa"), r.get("scatter_kpa")
            beyond = "–" if res is None or band is None else ("yes" if abs(res) > band else "no (noise)")
            out.append(f"<tr><td class=\"num\">{_e(format_value(r.get('moisture_pct')))}</td>"
                       f"<td class=\"num\">{_e(format_value(r.get('normal_stress_kpa')))}</td>"
                       f"<td class=\"num\">{_e(format_value(res))}</td><td class=\"num\">{_e(format_value(band))}</td>"
                       f"<td>{_e(beyond)}</td></tr>")
        out.append("</tbody></table>")
    envelopes = result.get("envelopes") or []
    if envelopes:
        out += ['<table class="diagnosis envelopes"><thead><tr><th>x [%]</th><th>effect</th>'
                "<th>φ before [°]</th><th>φ after [°]</th><th>c before [kPa]</th><th>c after [kPa]</th></tr></thead><tbody>"]
        for env in envelopes:
            b, a = env.get("before") or {}, env.get("after") or {}
            out.append(f"<tr><td class=\"num\">{_e(format_value(env.get('moisture_pct')))}</td><td>{_e(env.get('effect', '–'))}</td>"
                       + "".join(f"<td class=\"num\">{_e(format_value(d.get(k)))}</td>"
                                 for k in ("friction_angle_deg",) for d in (b, a))
                       + "".join(f"<td class=\"num\">{_e(format_value(d.get(k)))}</td>"
                                 for k in ("cohesion_kpa",) for d in (b, a))
                       + "</tr>")
        out.append("</tbody></table>")
    return "\n".join(out)


# --------------------------------------------------------------------------- the page

_CSS = """
:root { color-scheme: light; }
body { font: 14px/1.4 system-ui, -apple-system, "Segoe UI", "DejaVu Sans", sans-serif; color: #1b1b1b;
       margin: 1.5em auto; max-width: 1500px; padding: 0 1.5em; }
h1 { font-size: 1.6em; margin: 0 0 .2em; }
h2 { font-size: 1.25em; margin: 1.6em 0 .5em; border-bottom: 1px solid #ccc; padding-bottom: .15em; }
h3 { font-size: 1.05em; margin: 1.2em 0 .4em; }
.description { color: #444; margin: 0 0 .8em; }
dl.facts { display: grid; grid-template-columns: max-content 1fr; gap: .1em 1.2em; margin: .5em 0 1em; }
dl.facts dt { color: #555; } dl.facts dd { margin: 0; }
#status { padding: .5em .8em; border-radius: 4px; margin: .8em 0; }
#status[data-state=finished] { background: #e8f4ea; border: 1px solid #9cc9a5; }
#status[data-state=running] { background: #fff6dc; border: 1px solid #e5c66a; }
#status[data-state=stopped] { background: #fbe9e7; border: 1px solid #e0a39a; }
table { border-collapse: collapse; margin: .4em 0 .8em; }
th, td { border: 1px solid #d4d4d4; padding: .15em .45em; }
th { background: #f3f3f3; font-weight: 600; }
th.group { text-align: center; background: #e9e9e9; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.table-wrap { overflow-x: auto; }
table.calibration { font-size: 12px; }
table.calibration td { white-space: nowrap; padding: .15em .35em; }
table.calibration th { padding: .15em .3em; font-size: 11.5px; }
nav.moistures a { margin-right: .8em; }
.figures { display: grid; grid-template-columns: repeat(auto-fill, minmax(420px, 1fr)); gap: .8em; }
figure { margin: 0; break-inside: avoid; page-break-inside: avoid; }
figure img { width: 100%; height: auto; display: block; }
.figures.wide { grid-template-columns: minmax(0, 900px); }
figcaption { font-size: .9em; color: #555; }
td.reason { white-space: pre-wrap; max-width: 70em; font-family: ui-monospace, "DejaVu Sans Mono", monospace;
            font-size: .9em; }
p.missing { color: #555; }
code { font-family: ui-monospace, "DejaVu Sans Mono", monospace; font-size: .95em; }
footer { margin-top: 2em; color: #777; font-size: .85em; }
@media print {
  @page { size: A4 landscape; margin: 10mm; }
  body { max-width: none; margin: 0; padding: 0; font-size: 10pt; }
  .table-wrap { overflow: visible; }
  table.calibration { font-size: 7.5pt; }
  nav.moistures { display: none; }
  section.moisture { break-before: page; page-break-before: always; }
  .figures { grid-template-columns: repeat(3, 1fr); }
  .figures.wide { grid-template-columns: auto; }
  .figures.wide img { width: auto; max-width: 100%; max-height: 50mm; }
  h2, h3 { break-after: avoid; page-break-after: avoid; }
  tr { break-inside: avoid; page-break-inside: avoid; }
}
"""


def _figures(figures: Iterable[Figure]) -> str:
    return "\n".join(
        f'<figure><img src="{f.uri}" alt="{_e(f.alt)}"><figcaption>{_e(f.caption)}</figcaption></figure>' for f in figures
    )


def _section(s: MoistureSection) -> str:
    key = format_value(s.moisture_pct)
    out = [f'<section class="moisture" id="x-{_e(key)}" data-moisture="{_e(json.dumps(s.moisture_pct))}">',
           f"<h2>Moisture content x = {_e(key)} %</h2>", f"<p>{_e(s.summary)}</p>"]
    out += [f"<p>{_e(n)}</p>" for n in s.notes]
    if s.figures:
        out += ['<div class="figures">', _figures(s.figures), "</div>"]
    out.append("<h3>Failed trials</h3>")
    if s.failed:
        out.append('<table class="failed"><thead><tr><th>trial</th><th>parameters</th><th>reason</th></tr></thead><tbody>')
        out += [f'<tr><td class="num">{n}</td><td>{_e(p)}</td><td class="reason">{_e(r)}</td></tr>' for n, p, r in s.failed]
        out.append("</tbody></table>")
    else:
        out.append("<p>None.</p>")
    out.append("</section>")
    return "\n".join(out)


def render_page(page: Page) -> str:
    """The whole page."""
    refresh = f'<meta http-equiv="refresh" content="{int(page.refresh_s)}">' if page.refresh_s else ""
    facts = "\n".join(f"<dt>{_e(k)}</dt><dd>{_e(v)}</dd>" for k, v in page.facts)
    nav = " ".join(f'<a href="#x-{_e(format_value(s.moisture_pct))}">{_e(format_value(s.moisture_pct))} %</a>'
                   for s in page.sections)
    objective = page.export_doc.get("objective", "")
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en">',
        "<head>",
        '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        refresh,
        f"<title>{_e(page.title)}</title>",
        f"<style>{_CSS}</style>",
        "</head>",
        "<body>",
        "<header>",
        f"<h1>{_e(page.title)}</h1>",
        f'<dl class="facts">{facts}</dl>',
        f'<p id="status" data-state="{_e(page.state)}">{_e(page.status)}</p>',
        "</header>",
        "<main>",
        '<section id="calibrated">',
        "<h2>Calibrated parameters</h2>",
        f"<p>Best complete trial per moisture content; errors are Eq. 25's relative errors (objective: their {_e(objective)}). "
        "The same numbers as <code>calib export</code>.</p>",
        f'<div class="table-wrap">{calibration_table(page.export_doc)}</div>',
        "<h3>Fits against moisture content (paper Fig. 7)</h3>",
        _fits(page.export_doc),
    ]
    if page.fits_figure is not None:
        parts += ['<div class="figures wide">', _figures([page.fits_figure]), "</div>"]
    parts += ["</section>", f'<nav class="moistures">Per moisture content: {nav}</nav>']
    parts += [_section(s) for s in page.sections]
    parts += ['<section id="diagnosis">', "<h2>Diagnosis</h2>", page.diagnosis_html, "</section>", "</main>",
              f"<footer>{_e(page.status)}</footer>", "</body>", "</html>"]
    return "\n".join(p for p in parts if p) + "\n"
