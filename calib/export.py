"""The calibrated parameter table and its fits against moisture (paper Fig. 7).

One row per moisture content: the best COMPLETE trial's parameters, the
Mohr–Coulomb envelope of its simulated points, the lab envelope, the Eq. 25
relative error at each normal load, mean and max error, the objective's
standard error over replicate samples (empty: unknown, one sample), an
interval on each searched parameter (``interval_low_<name>`` /
``interval_high_<name>``, :mod:`calib.intervals`; for a row calibrated by a
refine trial, :func:`calib.refine.corrected_intervals`), the out-of-sample error
of `calib validate` with its standard error (``oos_error_pct``,
``oos_error_se_pct``, ``oos_samples``; empty before validation), the error
an exact model would score on as many fresh samples (``oos_floor_pct``,
:func:`calib.validate.noise_floor_pct`; empty for an objective other than
``mean`` or with fewer than 2 fresh samples) and how
many trials were used. With ``optimizer.refine`` (:mod:`calib.refine`)
``fidelity`` names the fidelity the row's trial ran at (the refine fidelity
once a refine trial finished, else the study's), ``search_error_pct`` is the
objective of the search's best trial on the study's own (cheap) box and
``refine_before_error_pct`` that same trial's objective on the large box
(refine trial 0), so before and after the correction are side by side;
``trials_used`` counts the refine trials too. ``runs_peak_at_end`` counts the
calibrated trial's runs whose curve peaks at its last sample (still rising when
the run stopped: their τmax is the stress at the fidelity's shear distance, so
a longer shear would give more; :func:`calib.results.peaks_at_end`). The fits are second-order polynomials of each calibrated parameter
against moisture (lower order when fewer moisture contents are calibrated).

Formats: ``csv`` is the table alone, a plain CSV (``pandas.read_csv`` reads
it with numeric columns); its fits go to their own CSV beside it
(:func:`fits_path`: ``table.csv`` -> ``table.fits.csv``). ``json`` and
``yaml`` hold the table and the fits in one document. Load columns are named
by :func:`calib.shear.keys.load_label` (``rel_error_11.96kpa_pct``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calib.envelope import fit_envelope, polyfit_vs_moisture
from calib.shear import load_label

if TYPE_CHECKING:  # imported when a table is built: the CLI imports this module for FORMATS
    import pandas as pd

    from calib.store import TrialStore
    from calib.study import Study

#: Export formats (``calib export --format``).
FORMATS = ("csv", "json", "yaml")
PARAMETER_COLUMNS = ("cohesion_normal_pa", "cohesion_shear_pa", "eta_roll", "eta_twist")


@dataclass
class Calibration:
    """The table, the fits, and the best trial id per moisture (for reports)."""

    table: pd.DataFrame
    fits: dict[str, dict[str, Any]]
    best_trial_ids: dict[float, int]


def open_results(study: Study) -> tuple[TrialStore, int]:
    """See :func:`calib.results.open_results` (read-only, with the spec check)."""
    from calib.results import open_results as _open

    return _open(study)


def tau_column(kind: str, normal_stress_kpa: float) -> str:
    """``tau_lab_11.96kpa`` / ``tau_sim_11.96kpa``: the column of a load's shear stress."""
    return f"tau_{kind}_{load_label(normal_stress_kpa)}kpa"


def error_column(normal_stress_kpa: float) -> str:
    """``rel_error_11.96kpa_pct``: the column of a load's Eq. 25 error."""
    return f"rel_error_{load_label(normal_stress_kpa)}kpa_pct"


def calibration(study: Study, store: TrialStore, study_id: int) -> Calibration:
    import pandas as pd

    from calib.intervals import parameter_intervals
    from calib.refine import corrected_intervals
    from calib.results import (best_trial, peaks_at_end, refine_index, search_best, split_trials, trial_fidelity,
                               trial_study)
    from calib.shear import moisture_key
    from calib.store import TrialState
    from calib.validate import summarize as validation_summary

    rows: list[dict[str, Any]] = []
    best_ids: dict[float, int] = {}
    oos = {moisture_key(v.moisture_pct): v for v in validation_summary(study, store, study_id)}
    for case in study.moistures:
        trials = store.trials(study_id, case.moisture_pct)
        best = best_trial(trials)
        used = sum(t.state in (TrialState.COMPLETE, TrialState.FAILED) for t in trials)
        failed = sum(t.state is TrialState.FAILED for t in trials)
        loads = [p.normal_stress_kpa for p in case.points]
        lab = fit_envelope(np.array(loads), np.array([p.tau_kpa for p in case.points]))
        row: dict[str, Any] = {"moisture_pct": case.moisture_pct}
        if best is None:
            row.update({c: np.nan for c in PARAMETER_COLUMNS})
            row.update(trials_used=used, trials_failed=failed, best_trial=None)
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
            row[tau_column("lab", load)] = tau_lab
            row[tau_column("sim", load)] = tau_sim
            row[error_column(load)] = err
        errors = np.asarray(d.get("rel_error_pct", [np.nan]), float)
        row.update(
            mean_error_pct=float(np.mean(errors)),
            max_error_pct=float(np.max(errors)),
            objective=best.objective,
            objective_se=np.nan if best.objective_se is None else best.objective_se,
            replicates=int(d.get("replicates", 1)),
        )
        search, refined = split_trials(trials, study.optimizer.budget)
        cheap = search_best(search)
        row.update(
            fidelity=trial_fidelity(best) or study.fidelity.name,
            search_error_pct=np.nan if cheap is None else cheap.objective,
        )
        if study.optimizer.refine is not None:
            before = next((t for t in refined if refine_index(t) == 0 and t.objective is not None), None)
            row["refine_before_error_pct"] = np.nan if before is None else before.objective
        # the surrogate's interval is of the search's box: refine trials (another box) are left out; a row
        # calibrated by a refine trial gets the interval of that surrogate corrected to the large box
        if trial_fidelity(best) is not None:
            intervals = corrected_intervals(study, case, search, best) or {}
        else:
            intervals = parameter_intervals(study.parameters, search, seed=study.optimizer.seed) or {}
        for name in study.parameters.names:
            low, high = intervals.get(name, (np.nan, np.nan))
            row[f"interval_low_{name}"] = low
            row[f"interval_high_{name}"] = high
        v = oos.get(moisture_key(case.moisture_pct))
        row.update(
            oos_error_pct=np.nan if v is None or v.error_pct is None else v.error_pct,
            oos_error_se_pct=np.nan if v is None or v.error_se_pct is None else v.error_se_pct,
            oos_samples=0 if v is None else v.samples,
            oos_floor_pct=np.nan if v is None or v.floor_pct is None else v.floor_pct,
        )
        row.update(
            runs_peak_at_end=peaks_at_end(store.runs(best.id), trial_study(study, best).fidelity),
            trials_used=used,
            trials_failed=failed,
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


def fits_table(cal: Calibration) -> pd.DataFrame:
    """The fits as a table: one row per parameter; value = sum of ``coef_xk * moisture_pct**k``."""
    import pandas as pd

    top = max((fit["degree"] for fit in cal.fits.values()), default=0)
    powers = list(range(top, -1, -1))
    rows = []
    for column, fit in cal.fits.items():
        coeffs = list(fit["coefficients"])  # highest power first
        row: dict[str, Any] = {"parameter": column, "versus": "moisture_pct", "degree": fit["degree"]}
        for k in powers:
            row[f"coef_x{k}"] = float(coeffs[len(coeffs) - 1 - k]) if k < len(coeffs) else 0.0
        row["r2"] = fit["r2"]
        rows.append(row)
    return pd.DataFrame(rows, columns=["parameter", "versus", "degree"] + [f"coef_x{k}" for k in powers] + ["r2"])


def fits_path(table_path: str | Path) -> Path:
    """Where the fits of a CSV table go: beside it, ``table.csv`` -> ``table.fits.csv``."""
    p = Path(table_path)
    return p.with_name(f"{p.stem if p.suffix.lower() == '.csv' else p.name}.fits.csv")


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
    """The calibration as text in ``fmt``: csv (the table alone; see :func:`fits_table`), json or yaml."""
    if fmt == "csv":
        return cal.table.to_csv(index=False)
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


def export(study: Study, fmt: str = "csv", output: str | Path | None = None) -> tuple[str, list[Path]]:
    """The calibration of ``study`` as text in ``fmt``, and the files written.

    With ``output`` the text goes to that file; in csv format the fits go to
    :func:`fits_path` beside it.
    """
    store, study_id = open_results(study)
    try:
        cal = calibration(study, store, study_id)
    finally:
        store.close()
    text = render(study, cal, fmt)
    written: list[Path] = []
    if output is not None:
        Path(output).write_text(text)
        written.append(Path(output))
        if fmt == "csv":
            fits = fits_path(output)
            fits.write_text(fits_table(cal).to_csv(index=False))
            written.append(fits)
    return text, written
