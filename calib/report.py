"""A report directory: one self-contained page, the calibrated table and PNG plots.

- ``index.html``: the whole study on one page (:mod:`calib.report_html`):
  the study, the calibrated table (the numbers of ``calib export``), the fits
  against moisture (paper Fig. 7); per moisture the envelopes, the convergence
  of the search, the shear curves of the best trial and the failed trials;
  the diagnosis. Figures are inline SVG images: the file opens from disk,
  loads nothing and prints on landscape pages. While the study runs it says
  so (trials done / budget per moisture, the time written);
- ``table.csv``, ``table.fits.csv``: as ``calib export -o table.csv``;
- ``convergence.png``, ``envelopes.png``, ``fits.png``: every moisture on one plot;
- ``curves_<x>.png``: the shear curves of the best trial of each moisture;
- ``index.md``: the table and links to the plots.

:func:`watch_report` rewrites the directory every N seconds until the study
has used its budget at every moisture content.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import math
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

import calib
from calib.errors import CalibError, StoreError, StudyConflict
from calib.export import Calibration, calibration, fits_table, render
from calib.optimizer import objective_trace
from calib.results import observations, open_results
from calib.report_html import Figure, MoistureSection, Page, diagnosis_missing, format_value, render_diagnosis, render_page
from calib.store import TrialState
from calib.store.engine import safe_url
from calib.study import Study

log = logging.getLogger(__name__)

#: a coordinator's lease counts as alive while its heartbeat is younger than this
LIVE_LOCK_S = 60.0
#: passes of --watch in a row that may fail to read the store before it gives up
WATCH_RETRIES = 3


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams["svg.fonttype"] = "none"  # text stays text: small files, the browser's fonts
    return plt


def _grid(n: int):
    cols = min(3, max(n, 1))
    rows = (n + cols - 1) // cols
    return rows, cols


# --------------------------------------------------------------------------- checks before anything is written


def default_output(study: Study) -> Path:
    base = study.path.parent if study.path is not None else Path.cwd()
    stem = study.path.stem if study.path is not None else study.name
    return base / f"{stem}_report"


def check_output_dir(out: Path) -> None:
    """Refuse an output directory that cannot be created or written, before anything is written.

    Raises:
        CalibError: ``out`` is a file, lies under a file, or is not writable.
    """
    if out.exists():
        if not out.is_dir():
            raise CalibError(f"report output {out} is a file, not a directory; give another directory with -o")
        if not os.access(out, os.W_OK | os.X_OK):
            raise CalibError(f"report directory {out} is not writable; give another directory with -o")
        return
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise CalibError(f"cannot create report directory {out}: {parent} is a file, not a directory; "
                         f"give another directory with -o")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CalibError(f"cannot create report directory {out}: {parent} is not writable; give another directory with -o")


# --------------------------------------------------------------------------- what the page says about progress


@dataclass(frozen=True)
class Progress:
    """Trials done / running / budget per moisture, and the study's state."""

    done: dict[float, int]
    running: dict[float, int]
    budget: int
    state: str  # finished | running | stopped
    written_at: datetime

    @property
    def total(self) -> int:
        return sum(self.done.values()) + sum(self.running.values())

    def sentence(self, study: Study, every_s: float | None = None) -> str:
        when = f"Written {self.written_at:%Y-%m-%d %H:%M:%S} UTC."
        counts = ", ".join(f"{format_value(m)} %: {self.done[m]}/{self.budget}"
                           + (f" ({self.running[m]} running)" if self.running[m] else "") for m in self.done)
        if self.state == "finished":
            return f"Finished: every moisture content has used its budget of {self.budget} trials. {when}"
        if self.state == "running":
            again = (f" This page is rewritten every {every_s:g} s until the study finishes and reloads itself as often."
                     if every_s else " Run `calib report --watch` to keep this page up to date.")
            return f"Running — trials done / budget: {counts}. {when}{again}"
        return (f"Stopped before its budget — trials done / budget: {counts}; continue with "
                f"`calib resume {study.path.name if study.path else 'STUDY.yaml'}`. {when}")


def progress(study: Study, store, study_id: int, now: datetime | None = None) -> Progress:
    now = now or datetime.now(timezone.utc)
    done, running = {}, {}
    for case in study.moistures:
        trials = store.trials(study_id, case.moisture_pct)
        done[case.moisture_pct] = sum(t.state.is_finished() for t in trials)
        running[case.moisture_pct] = sum(t.state is TrialState.RUNNING for t in trials)
    budget = int(study.optimizer.budget)
    if all(done[m] >= budget and running[m] == 0 for m in done):
        state = "finished"
    elif any(now - lock.heartbeat_at < timedelta(seconds=LIVE_LOCK_S) for lock in store.locks(study_id)):
        state = "running"
    else:
        state = "stopped"
    return Progress(done, running, budget, state, now)


def calib_version() -> str:
    """calib's version, with ``git describe`` when the package runs from a git work tree."""
    pkg = Path(calib.__file__).resolve().parent
    try:
        top = subprocess.run(["git", "-C", str(pkg), "rev-parse", "--show-toplevel"], capture_output=True, text=True,
                             timeout=5)
        if top.returncode == 0 and (Path(top.stdout.strip()) / "calib" / "__init__.py").resolve() == pkg / "__init__.py":
            desc = subprocess.run(["git", "-C", str(pkg), "describe", "--tags", "--always", "--dirty"],
                                  capture_output=True, text=True, timeout=5)
            if desc.returncode == 0 and desc.stdout.strip():
                return f"{calib.__version__} (git {desc.stdout.strip()})"
    except (OSError, subprocess.SubprocessError):
        pass
    return calib.__version__


def load_diagnosis(study) -> dict[str, Any] | None:
    """The study's diagnosis (``calib diagnose``'s diagnosis.json in its default folder), in the form
    :func:`calib.report_html.render_diagnosis` takes; None when there is none (or it cannot be read)."""
    import json

    from calib.diagnose import default_out_dir

    path = default_out_dir(study) / "diagnosis.json"
    try:
        result = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return diagnosis_view(result)


def diagnosis_view(result: dict[str, Any]) -> dict[str, Any]:
    """diagnosis.json -> the report's diagnosis section (verdict, ranked effects, residuals, envelopes)."""
    answer = result.get("answer", {})
    gap = result.get("gap", {})
    verdict = ("a gap beyond noise" if answer.get("gap_beyond_noise") else "no gap beyond noise overall") + "; " + (
        f"effect {answer['effect']}: " if answer.get("effect") else "no effect named: ") + str(answer.get("why", ""))
    effects = [{"name": r["effect"], "explained_pct": None if r.get("explained_share") is None else 100 * r["explained_share"],
                "p_value": r.get("p"), "strength": r.get("strength"), "strength_interval": r.get("interval"),
                "detectable": r.get("detectable_strength"), "unit": r.get("unit")}
               for r in result.get("ranking", [])]
    residuals = [{"moisture_pct": p["moisture_pct"], "normal_stress_kpa": p["normal_stress_kpa"],
                  "residual_kpa": p.get("residual"), "scatter_kpa": None if p.get("se") is None else 1.96 * p["se"]}
                 for p in gap.get("points", []) if p.get("feature") == "tau_kpa"]
    envelopes = []
    top = answer.get("effect")
    fit = next((f for f in result.get("refits", []) if f.get("model") == top), None)
    if fit and fit.get("in_sample"):
        taus = fit["in_sample"]["tau_kpa"]
        pts = gap.get("points", [])
        from calib.envelope import fit_envelope
        import numpy as np

        for e in gap.get("envelope", []):
            rows = [i for i, p in enumerate(pts) if p["feature"] == "tau_kpa" and p["moisture_pct"] == e["moisture_pct"]]
            if len(rows) >= 2 and all(taus[i] is not None for i in rows):
                after = fit_envelope(np.array([pts[i]["normal_stress_kpa"] for i in rows]), np.array([taus[i] for i in rows]))
                envelopes.append({"moisture_pct": e["moisture_pct"], "effect": top,
                                  "before": {"friction_angle_deg": e.get("phi_sim_deg"), "cohesion_kpa": e.get("c_sim_kpa")},
                                  "after": {"friction_angle_deg": after.friction_angle_deg,
                                            "cohesion_kpa": after.cohesion_kpa}})
    return {"verdict": verdict, "effects": effects, "residuals": residuals, "envelopes": envelopes}


# --------------------------------------------------------------------------- figures


def _svg_uri(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="svg", metadata={"Date": None})
    return "data:image/svg+xml;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _keep(plt, fig, out: Path, name: str | None, caption: str, alt: str) -> Figure:
    """Return ``fig`` as an inline SVG figure, saved as ``out/name`` (PNG) too unless ``name`` is None."""
    fig.tight_layout()
    if name is not None:
        fig.savefig(out / name, dpi=110)
    uri = _svg_uri(fig)
    plt.close(fig)
    return Figure(caption, uri, alt)


def _replicate_scatter(details: dict[str, Any]) -> list[float] | None:
    """Standard error of the simulated τ per load over replicate samples, when the trial has one."""
    se = details.get("tau_sim_se_kpa")
    if se is None or len(se) != len(details.get("normal_stress_kpa", [])):
        return None
    return [math.nan if v is None else float(v) for v in se]


def _lab_curves(case) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Measured (load, displacement_mm, shear_stress_kpa) curves of ``case`` (each repeat of a test), when the study
    has them."""
    return [(float(c.normal_stress_kpa), np.asarray(c.displacement_mm, float), np.asarray(c.shear_stress_kpa, float))
            for p in case.points for c in p.curves]


def _envelope_axes(ax, case, row: dict[str, Any], details: dict[str, Any]) -> None:
    sigma = np.array([p.normal_stress_kpa for p in case.points])
    lab = np.array([p.tau_kpa for p in case.points])
    s = np.linspace(0, sigma.max() * 1.1, 20)
    ax.plot(sigma, lab, "ko", label="lab")
    if row.get("friction_angle_lab_deg") is not None:
        ax.plot(s, row["cohesion_lab_kpa"] + s * np.tan(np.radians(row["friction_angle_lab_deg"])), "k-", lw=0.8)
    sim = np.array(details.get("tau_sim_kpa", []), float)
    loads = np.array(details.get("normal_stress_kpa", []), float)
    if len(sim) and np.all(np.isfinite(sim)):
        se = _replicate_scatter(details)
        if se is not None:
            band = 2.0 * np.asarray(se)
            ax.fill_between(loads, sim - band, sim + band, color="tab:red", alpha=0.15, label="±2 SE (replicates)")
            ax.errorbar(loads, sim, yerr=band, fmt="none", ecolor="tab:red", lw=0.8)
        ax.plot(loads, sim, "s", color="tab:red", label="DEM, best trial")
        if row.get("friction_angle_sim_deg") is not None:
            ax.plot(s, row["cohesion_sim_kpa"] + s * np.tan(np.radians(row["friction_angle_sim_deg"])), "--",
                    color="tab:red", lw=0.8)
    ax.set_xlim(0, None)
    ax.set_xlabel("normal stress [kPa]")
    ax.set_ylabel("peak shear stress [kPa]")
    ax.legend(fontsize=8, loc="upper left")


def _convergence_axes(ax, study: Study, trials) -> None:
    numbers = np.array([t.number for t in trials if t.state is TrialState.COMPLETE and t.objective is not None])
    values = np.array([t.objective for t in trials if t.state is TrialState.COMPLETE and t.objective is not None])
    hist = observations(trials)
    if len(values):
        ax.plot(numbers, values, "o", ms=4, color="tab:blue", alpha=0.6, label="every trial")
        trace = np.asarray(objective_trace(hist), float)
        finite = np.isfinite(trace)
        ax.step(np.arange(len(trace))[finite], trace[finite], where="post", color="tab:blue", label="best so far")
        if values.max() > 20 * max(values.min(), 1e-9):  # decades apart: a log axis, labelled in plain numbers
            from matplotlib.ticker import FormatStrFormatter

            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    failed = [t.number for t in trials if t.state is TrialState.FAILED]
    if failed:
        top = values.max() if len(values) else 1.0
        ax.plot(failed, [top] * len(failed), "x", color="tab:red", ms=7, label="failed")
    if not len(values):  # no objective to show: the axis has no scale
        ax.set_yticks([])
        ax.text(0.5, 0.5, "no complete trial yet", ha="center", va="center", transform=ax.transAxes)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("trial")
    ax.set_ylabel(f"{study.objective} relative error [%]")
    if len(values) or failed:
        ax.legend(fontsize=8)


def _curve_axes(ax, case, runs, lab_curves) -> None:
    lab_tau = {round(p.normal_stress_kpa, 6): p.tau_kpa for p in case.points}
    colours = dict(zip(sorted(lab_tau), ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink")))
    for run in sorted(runs, key=lambda r: r.normal_stress_kpa):
        if run.status != "COMPLETE":
            continue
        res = run.result()
        key = round(run.normal_stress_kpa, 6)
        colour = colours.get(key, "tab:gray")
        ax.plot(res.displacement_mm, res.shear_stress_kpa, color=colour, label=f"DEM {run.normal_stress_kpa:g} kPa")
        ax.plot([res.displacement_at_peak_mm], [res.tau_max_kpa], "k.")
        if key in lab_tau:
            ax.axhline(lab_tau[key], color=colour, ls=":", lw=1)
    labelled = set()
    for load, x, tau in lab_curves:  # a test's repeats: one legend entry
        ax.plot(x, tau, "--", color=colours.get(round(load, 6), "tab:gray"), lw=1,
                label=None if round(load, 6) in labelled else f"lab {load:g} kPa")
        labelled.add(round(load, 6))
    ax.set_xlabel("shear displacement [mm]")
    ax.set_ylabel("shear stress [kPa]")
    ax.legend(fontsize=8, loc="lower right")


def _fits_figure(plt, cal: Calibration):
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    done = cal.table.dropna(subset=["cohesion_normal_pa"])
    for ax, column, label in ((axes[0], "cohesion_normal_pa", "σcoh = τcoh [Pa]"), (axes[1], "eta_roll", "ηr = ηtw [-]")):
        ax.plot(done["moisture_pct"], done[column], "o")
        fit = cal.fits.get(column)
        if fit is not None and len(done):
            x = np.linspace(done["moisture_pct"].min(), done["moisture_pct"].max(), 50)
            ax.plot(x, np.polyval(fit["coefficients"], x), "-", label=f"degree {fit['degree']}, r² {fit['r2']:.3f}")
            ax.legend(fontsize=8)
        ax.set_xlabel("moisture content [%]")
        ax.set_ylabel(label)
    return fig


# --------------------------------------------------------------------------- the report


def _params_text(study: Study, params: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {format_value(float(v))}" for k, v in params.items())


def write_report(study: Study, output: str | Path | None = None, *, every_s: float | None = None) -> Path:
    """Write the report of ``study`` into ``output`` (default: ``<study>_report`` beside the study).

    Args:
        every_s: set by :func:`watch_report`: the page of a running study says
            that it is rewritten this often, and reloads itself at that pace.
    Returns:
        the directory.
    Raises:
        StoreError: no store, the study is not in it, or it has no trials yet.
        StudyConflict: the store holds the study with another spec (as ``calib run`` refuses it).
        CalibError: the output directory cannot be written.
    """
    return _write(study, Path(output) if output is not None else default_output(study), every_s)[0]


def _write(study: Study, out: Path, every_s: float | None) -> tuple[Path, Progress]:
    store, study_id = open_results(study)  # refuses a changed spec as `calib run` does
    try:
        trials = {case.moisture_pct: store.trials(study_id, case.moisture_pct) for case in study.moistures}
        if not any(trials.values()):
            raise StoreError(f"study '{study.name}' in {study.storage_url} has no trials yet; "
                             f"run `calib run {study.path or 'STUDY.yaml'}` first")
        check_output_dir(out)
        cal = calibration(study, store, study_id)
        doc = json.loads(render(study, cal, "json"))
        prog = progress(study, store, study_id)
        record = store.find_study(study.name)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CalibError(f"cannot create report directory {out}: {exc.strerror or exc}; give another directory with -o") from None
        plt = _plt()
        rows = {r["moisture_pct"]: r for r in doc["table"]}
        sections = []
        for case, row in zip(study.moistures, doc["table"]):
            sections.append(_moisture_section(plt, study, store, case, row, trials[case.moisture_pct], cal, out))
        fits_fig = None
        if cal.table["cohesion_normal_pa"].notna().any():
            fits_fig = _keep(plt, _fits_figure(plt, cal), out, "fits.png", "Calibrated parameters against moisture "
                             "content with their polynomial fits (paper Fig. 7)", "fits against moisture")
        _overview_pngs(plt, study, cal, rows, trials, out)
        diagnosis = load_diagnosis(study)
    finally:
        store.close()

    facts = _facts(study, record)
    page = Page(
        title=f"Calibration report: {study.name}",
        facts=facts,
        state=prog.state,
        status=prog.sentence(study, every_s),
        export_doc=doc,
        fits_figure=fits_fig,
        sections=sections,
        diagnosis_html=diagnosis_missing(study.path.name if study.path else "STUDY.yaml") if diagnosis is None
        else render_diagnosis(diagnosis),
        refresh_s=int(max(1, round(every_s))) if every_s and prog.state != "finished" else None,
    )
    _atomic_write(out / "table.csv", render(study, cal, "csv"))
    _atomic_write(out / "table.fits.csv", fits_table(cal).to_csv(index=False))
    _atomic_write(out / "index.md", _markdown(study, cal, sections))
    _atomic_write(out / "index.html", render_page(page))
    return out, prog


def _facts(study: Study, record) -> list[tuple[str, str]]:
    facts = [("study", study.name)]
    if study.description:
        facts.append(("description", study.description))
    if study.path is not None:
        facts.append(("study file", study.path.name))
    fid = study.fidelity
    facts += [
        ("backend", study.backend.name),
        ("fidelity", fid.name),
        ("sample seed", str(study.backend.seed)),
        ("optimiser", f"{study.optimizer.budget} trials per moisture, {study.optimizer.initial_points} initial points, "
                      f"acquisition {study.optimizer.acquisition}, seed {study.optimizer.seed}"),
        ("objective", f"{study.objective} of the Eq. 25 relative errors"),
    ]
    replicates = getattr(study.backend, "replicates", None)
    if replicates is not None:
        facts.append(("replicates", str(replicates)))
    facts.append(("calib", calib_version()))
    if record is not None and getattr(record, "calib_version", ""):
        facts.append(("study started with calib", f"{record.calib_version}, {record.created_at:%Y-%m-%d %H:%M} UTC"))
    url = study.storage_url
    facts.append(("store", f"SQLite file {Path(url.split('///', 1)[-1]).name}" if url.startswith("sqlite") else safe_url(url)))
    return facts


def _moisture_section(plt, study: Study, store, case, row: dict[str, Any], trials, cal: Calibration,
                      out: Path) -> MoistureSection:
    m = case.moisture_pct
    label = f"{m:g}"
    best_id = cal.best_trial_ids.get(m)
    best = next((t for t in trials if t.id == best_id), None)
    details = (best.details or {}) if best is not None else {}
    done = sum(t.state.is_finished() for t in trials)
    failed = [t for t in trials if t.state is TrialState.FAILED]
    running = sum(t.state is TrialState.RUNNING for t in trials)
    if best is None:
        summary = f"No complete trial yet: {done} finished ({len(failed)} failed), {running} running."
    else:
        se = "" if best.objective_se is None else f" ± {format_value(best.objective_se)}"
        summary = (f"Best trial #{best.number}: {study.objective} error {format_value(best.objective)}{se} % "
                   f"({_params_text(study, best.params)}); {done} trials finished, {len(failed)} failed"
                   + (f", {running} running" if running else "") + ".")
    figures = []
    fig, ax = plt.subplots(figsize=(4.8, 3.6))
    _envelope_axes(ax, case, row, details)
    ax.set_title(f"envelopes, x = {label} %")
    figures.append(_keep(plt, fig, out, None, "Lab and simulated Mohr–Coulomb envelopes "
                         "(best trial)", f"envelopes at {label} %"))
    fig, ax = plt.subplots(figsize=(4.8, 3.6))
    _convergence_axes(ax, study, trials)
    ax.set_title(f"search, x = {label} %")
    figures.append(_keep(plt, fig, out, None, "Objective of every trial and the best so far",
                         f"convergence at {label} %"))
    notes = []
    if best is not None:
        fig, ax = plt.subplots(figsize=(4.8, 3.6))
        lab_curves = _lab_curves(case)
        _curve_axes(ax, case, store.runs(trial_id=best.id), lab_curves)
        ax.set_title(f"best trial #{best.number}, x = {label} %")
        caption = "Shear stress against displacement of the best trial at each load"
        caption += " beside the lab curves" if lab_curves else "; dotted: the lab's peak shear stress"
        figures.append(_keep(plt, fig, out, f"curves_{label}.png", caption, f"shear curves at {label} %"))
    failed_rows = [(t.number, _params_text(study, t.params), t.error or "(no reason stored)") for t in failed]
    return MoistureSection(m, summary, figures, failed_rows, notes)


def _overview_pngs(plt, study: Study, cal: Calibration, rows, trials, out: Path) -> None:
    """convergence.png and envelopes.png: every moisture on one plot (kept beside the page)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    plotted = False
    for case in study.moistures:
        hist = observations(trials[case.moisture_pct])
        trace = np.asarray(objective_trace(hist), float) if hist else np.array([])
        if np.isfinite(trace).any():
            ax.plot(np.arange(len(trace)), trace, marker=".", label=f"{case.moisture_pct:g} %")
            plotted = True
    ax.set_xlabel("trial")
    ax.set_ylabel(f"best {study.objective} relative error [%]")
    if plotted:
        ax.set_yscale("log")
        ax.legend(title="moisture", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no complete trial yet", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(out / "convergence.png", dpi=110)
    plt.close(fig)
    nrows, ncols = _grid(len(study.moistures))
    fig, axes = plt.subplots(nrows, ncols, figsize=(4 * ncols, 3.3 * nrows), squeeze=False)
    for ax, case in zip(axes.flat, study.moistures):
        trial_id = cal.best_trial_ids.get(case.moisture_pct)
        best = next((t for t in trials[case.moisture_pct] if t.id == trial_id), None)
        _envelope_axes(ax, case, rows.get(case.moisture_pct, {}), (best.details or {}) if best else {})
        ax.set_title(f"x = {case.moisture_pct:g} %")
    for ax in list(axes.flat)[len(study.moistures):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(out / "envelopes.png", dpi=110)
    plt.close(fig)


def _markdown(study: Study, cal: Calibration, sections: list[MoistureSection]) -> str:
    lines = [f"# Calibration report: {study.name}", "", "The whole report: [index.html](index.html).", "",
             f"Objective: {study.objective} of the Eq. 25 relative errors.", ""]
    lines += ["| " + " | ".join(cal.table.columns) + " |", "|" + "---|" * len(cal.table.columns)]
    for _, row in cal.table.iterrows():
        lines.append("| " + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in row) + " |")
    lines += ["", "![convergence](convergence.png)", "", "![envelopes](envelopes.png)", ""]
    if cal.table["cohesion_normal_pa"].notna().any():
        lines += ["![fits](fits.png)", ""]
    lines += [f"![curves](curves_{s.moisture_pct:g}.png)" for s in sections if len(s.figures) > 2]
    return "\n".join(lines) + "\n"


def _atomic_write(path: Path, text: str) -> None:
    """Write ``path`` whole or not at all (a browser reloading it never reads half a page)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def watch_report(study: Study, output: str | Path | None = None, every_s: float = 10.0,
                 on_write: Callable[[Path, Progress], None] | None = None,
                 sleep: Callable[[float], None] = time.sleep) -> Path:
    """Rewrite the report every ``every_s`` seconds until every moisture has used its budget.

    Each pass reopens the store, so it sees what the running coordinator has
    written since. Stops (and returns the directory) after the pass that finds
    the study finished. Once a page has been written, a pass that cannot read
    the store (a database busy or moved for a moment) is logged and retried at
    the next one, up to ``WATCH_RETRIES`` in a row; a changed spec stops at once.
    """
    if not every_s > 0:
        raise CalibError(f"--every must be a positive number of seconds, got {every_s:g}")
    out = Path(output) if output is not None else default_output(study)
    written, failures = False, 0
    while True:
        try:
            out, prog = _write(study, out, every_s)
        except StoreError as exc:
            failures += 1
            if not written or isinstance(exc, StudyConflict) or failures > WATCH_RETRIES:
                raise
            log.warning("report not rewritten (store unreadable, retrying in %g s): %s", every_s, exc)
            sleep(every_s)
            continue
        written, failures = True, 0
        if on_write is not None:
            on_write(out, prog)
        if prog.state == "finished":
            return out
        sleep(every_s)
