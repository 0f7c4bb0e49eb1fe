"""The calibrated parameter table and its fits against moisture (paper Fig. 7).

One row per moisture content: the best COMPLETE trial's parameters, the
Mohr–Coulomb envelope of its simulated points, the lab envelope, the Eq. 25
relative error at each normal load, mean and max error, and how many trials
were used. The fits are second-order polynomials of each calibrated parameter
against moisture (lower order when fewer moisture contents are calibrated).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from calib.calibrator import best_trial
from calib.envelope import fit_envelope, polyfit_vs_moisture
from calib.errors import StoreError
from calib.store import TrialStore
from calib.study import Study

FORMATS = ("csv", "json", "yaml")
PARAMETER_COLUMNS = ("cohesion_normal_pa", "cohesion_shear_pa", "eta_roll", "eta_twist")


@dataclass
class Calibration:
    """The table, the fits, and the best trial id per moisture (for reports)."""

    table: pd.DataFrame
    fits: dict[str, dict[str, Any]]
    best_trial_ids: dict[float, int]


def open_results(study: Study) -> tuple[TrialStore, int]:
    """Open the study's store read-only-ish (never creates a database)."""
    store = TrialStore(study.storage_url, create=False)
    record = store.find_study(study.name)
    if record is None:
        store.close()
        raise StoreError(f"study '{study.name}' has no results in {study.storage_url}; run `calib run {study.path or 'STUDY.yaml'}` first")
    return store, record.id


def calibration(study: Study, store: TrialStore, study_id: int) -> Calibration:
    rows: list[dict[str, Any]] = []
    best_ids: dict[float, int] = {}
    for case in study.moistures:
        trials = store.trials(study_id, case.moisture_pct)
        best = best_trial(trials)
        used = sum(t.state in ("COMPLETE", "FAILED") for t in trials)
        loads = [p.normal_stress_kpa for p in case.points]
        lab = fit_envelope(np.array(loads), np.array([p.tau_kpa for p in case.points]))
        row: dict[str, Any] = {"moisture_pct": case.moisture_pct}
        if best is None:
            row.update({c: np.nan for c in PARAMETER_COLUMNS})
            row.update(trials_used=used, trials_failed=sum(t.state == "FAILED" for t in trials), best_trial=None)
            rows.append(row)
            continue
        best_ids[case.moisture_pct] = best.id
        material = study.parameters.material_overrides(dict(best.params))
        row.update({c: float(material[c]) for c in PARAMETER_COLUMNS})
        d = best.details or {}
        row.update(
            friction_angle_sim_deg=d.get("friction_angle_deg"),
            cohesion_sim_kpa=d.get("cohesion_kpa"),
            friction_angle_lab_deg=lab.friction_angle_deg,
            cohesion_lab_kpa=lab.cohesion_kpa,
        )
        for load, tau_lab, tau_sim, err in zip(d.get("normal_stress_kpa", []), d.get("tau_lab_kpa", []),
                                               d.get("tau_sim_kpa", []), d.get("rel_error_pct", [])):
            row[f"tau_lab_{load:g}kpa"] = tau_lab
            row[f"tau_sim_{load:g}kpa"] = tau_sim
            row[f"rel_error_{load:g}kpa_pct"] = err
        errors = np.asarray(d.get("rel_error_pct", [np.nan]), float)
        row.update(
            mean_error_pct=float(np.mean(errors)),
            max_error_pct=float(np.max(errors)),
            objective=best.objective,
            trials_used=used,
            trials_failed=sum(t.state == "FAILED" for t in trials),
            best_trial=best.number,
        )
        rows.append(row)
    table = pd.DataFrame(rows)
    fits: dict[str, dict[str, Any]] = {}
    done = table.dropna(subset=["cohesion_normal_pa"]) if len(table) else table
    for column in PARAMETER_COLUMNS:
        n = len(done)
        if n < 2:
            continue
        degree = min(2, n - 1)
        fit = polyfit_vs_moisture(done["moisture_pct"].to_numpy(float), done[column].to_numpy(float), degree=degree)
        fits[column] = {"degree": degree, **fit}
    return Calibration(table, fits, best_ids)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return None if not np.isfinite(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def render(study: Study, cal: Calibration, fmt: str) -> str:
    """The calibration as text in ``fmt`` (csv, json or yaml)."""
    if fmt == "csv":
        lines = [cal.table.to_csv(index=False).rstrip("\n")]
        for column, fit in cal.fits.items():
            coeffs = " ".join(f"{c:.6g}" for c in fit["coefficients"])
            lines.append(f"# fit {column} vs moisture_pct: degree {fit['degree']}, coefficients (highest first) {coeffs}, r2 {fit['r2']:.4f}")
        return "\n".join(lines) + "\n"
    doc = {
        "study": study.name,
        "objective": study.objective,
        "table": _jsonable(cal.table.to_dict(orient="records")),
        "fits": _jsonable(cal.fits),
    }
    if fmt == "json":
        return json.dumps(doc, indent=2) + "\n"
    if fmt == "yaml":
        import yaml

        return yaml.safe_dump(doc, sort_keys=False)
    raise ValueError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")


def export(study: Study, fmt: str = "csv", output: str | Path | None = None) -> str:
    store, study_id = open_results(study)
    try:
        text = render(study, calibration(study, store, study_id), fmt)
    finally:
        store.close()
    if output is not None:
        Path(output).write_text(text)
    return text
