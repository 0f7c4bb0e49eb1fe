"""A report directory: the calibrated table plus PNG plots.

- ``table.csv``: as ``calib export``;
- ``convergence.png``: best objective so far against trial number, per moisture;
- ``envelopes.png``: lab and simulated failure envelopes per moisture;
- ``curves_<moisture>.png``: shear stress against displacement of the best
  trial at each normal load;
- ``fits.png``: calibrated parameters against moisture with their fits (Fig. 7);
- ``index.md``: the table and links to the plots.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calib.export import Calibration, calibration, open_results, render
from calib.calibrator import observations
from calib.optimizer import objective_trace
from calib.study import Study


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _grid(n: int):
    cols = min(3, max(n, 1))
    rows = (n + cols - 1) // cols
    return rows, cols


def write_report(study: Study, output: str | Path | None = None) -> Path:
    """Write the report of ``study`` into ``output`` (default: ``<study>_report`` beside the study)."""
    if output is None:
        base = study.path.parent if study.path is not None else Path.cwd()
        stem = study.path.stem if study.path is not None else study.name
        output = base / f"{stem}_report"
    out = Path(output)
    store, study_id = open_results(study)
    try:
        cal = calibration(study, store, study_id)
        out.mkdir(parents=True, exist_ok=True)
        (out / "table.csv").write_text(render(study, cal, "csv"))
        plt = _plt()
        _convergence(plt, study, store, study_id, out / "convergence.png")
        _envelopes(plt, study, cal, out / "envelopes.png")
        curve_files = _curves(plt, study, store, cal, out)
        _fits(plt, cal, out / "fits.png")
    finally:
        store.close()
    lines = [f"# Calibration report: {study.name}", "", f"Objective: {study.objective} of the Eq. 25 relative errors.", ""]
    lines += ["| " + " | ".join(cal.table.columns) + " |", "|" + "---|" * len(cal.table.columns)]
    for _, row in cal.table.iterrows():
        lines.append("| " + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in row) + " |")
    lines += ["", "![convergence](convergence.png)", "", "![envelopes](envelopes.png)", "", "![fits](fits.png)", ""]
    lines += [f"![curves]({name})" for name in curve_files]
    (out / "index.md").write_text("\n".join(lines) + "\n")
    return out


def _convergence(plt, study: Study, store, study_id: int, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    for case in study.moistures:
        trials = store.trials(study_id, case.moisture_pct)
        hist = observations(trials)
        if hist:
            ax.plot(np.arange(len(hist)), objective_trace(hist), marker=".", label=f"{case.moisture_pct:g} %")
    ax.set_xlabel("trial")
    ax.set_ylabel(f"best {study.objective} relative error [%]")
    ax.set_yscale("log")
    ax.legend(title="moisture", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _envelopes(plt, study: Study, cal: Calibration, path: Path) -> None:
    rows, cols = _grid(len(study.moistures))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.3 * rows), squeeze=False)
    for ax, case, (_, row) in zip(axes.flat, study.moistures, cal.table.iterrows()):
        sigma = np.array([p.normal_stress_kpa for p in case.points])
        lab = np.array([p.tau_kpa for p in case.points])
        s = np.linspace(0, sigma.max() * 1.1, 20)
        ax.plot(sigma, lab, "ko", label="lab")
        if "friction_angle_lab_deg" in row and np.isfinite(row.get("friction_angle_lab_deg", np.nan)):
            ax.plot(s, row["cohesion_lab_kpa"] + s * np.tan(np.radians(row["friction_angle_lab_deg"])), "k-", lw=0.8)
        sim = [row.get(f"tau_sim_{load:g}kpa", np.nan) for load in sigma]
        if np.all(np.isfinite(sim)):
            ax.plot(sigma, sim, "rs", label="DEM")
            ax.plot(s, row["cohesion_sim_kpa"] + s * np.tan(np.radians(row["friction_angle_sim_deg"])), "r--", lw=0.8)
        ax.set_title(f"x = {case.moisture_pct:g} %")
        ax.set_xlabel("normal stress [kPa]")
        ax.set_ylabel("peak shear stress [kPa]")
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(study.moistures):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _curves(plt, study: Study, store, cal: Calibration, out: Path) -> list[str]:
    names = []
    for case in study.moistures:
        trial_id = cal.best_trial_ids.get(case.moisture_pct)
        if trial_id is None:
            continue
        fig, ax = plt.subplots(figsize=(6, 4))
        for run in sorted(store.runs(trial_id=trial_id), key=lambda r: r.normal_stress_kpa):
            if run.status != "COMPLETE":
                continue
            res = run.result()
            ax.plot(res.displacement_mm, res.shear_stress_kpa, label=f"{run.normal_stress_kpa:g} kPa")
            ax.plot([res.displacement_at_peak_mm], [res.tau_max_kpa], "k.")
        ax.set_xlabel("shear displacement [mm]")
        ax.set_ylabel("shear stress [kPa]")
        ax.set_title(f"best trial, x = {case.moisture_pct:g} %")
        ax.legend(fontsize=8)
        fig.tight_layout()
        name = f"curves_{case.moisture_pct:g}.png"
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        names.append(name)
    return names


def _fits(plt, cal: Calibration, path: Path) -> None:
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
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
