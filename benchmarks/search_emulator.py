"""The search alone, many times: optimizer.surrogate objective against tau on an emulator of the main job.

A main-job run costs 15 minutes and gives one draw of its search; this script
gives many. The emulator stands in for the shear box: a response surface for
log tau (a full quadratic in the four inputs, sigma_coh in log scale, eta,
moisture and log load, each mapped to [0, 1], plus the cubic terms of sigma_coh and
eta; 19 coefficients by least squares) fitted to the 90 trials x 3 loads of two
six-sample main-job runs (``search_emulator-trials.csv``, taken from the
stores of benchmarks/main_job_k6.txt's first two rows). A trial's tau is that
surface times lognormal noise of two parts, as the stores show it:

* a bias per moisture and load, drawn once per repetition and shared by every
  trial (common random numbers: every trial runs on the same samples), sd
  ``--bias-sd``;
* a draw per trial, sd ``--trial-sd``, correlated between the loads of a trial
  by ``--rho`` (their replicates share packings); together with the bias they
  make the standard error of a trial's mean tau in the stores
  (median se / tau 0.041 over the 270 rows; within-trial correlation of
  replicate deviations between loads 0.43).

Each repetition runs all six moistures through the calibrator's rule
(``CandidateOptimizer`` as the calibrator builds it: batch_size 2,
share_moistures, the study's lab points; proposal k sees trials 0 .. k - 2
of every moisture, trial k - 1 pending), picks the best trial per moisture by
its noisy objective as ``calib export`` does, and scores it on the surface
without noise: the error a calibration would have on fresh samples, up to the
surface's misfit. The surface's own optimum per moisture (the floor no search
beats) is printed too. The same repetition seeds draw the same bias and
(for equal budgets) the same trial noise for every setting: differences are paired.

Run:  python benchmarks/search_emulator.py [--reps 12] [--settings objective:4:8 tau:4:8 ...] [--jobs 2] [--out STEM]
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import sys
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from benchstats import end_meta, footer, mean_se, run_meta  # noqa: E402

from calib.envelope import objective, relative_errors_pct  # noqa: E402
from calib.optimizer import CandidateOptimizer, Observation  # noqa: E402
from calib.study import Dimension, OptimizerSpec, ParameterSpace  # noqa: E402

TRIALS = HERE / "search_emulator-trials.csv"
#: the main job's searched range (studies/quick.yaml)
SPACE = ParameterSpace((Dimension("cohesion_pa", 2e3, 2e5, "log"), Dimension("eta", 0.0, 0.15, "linear")))


def read_trials(path: Path = TRIALS) -> tuple[np.ndarray, dict[float, dict[float, float]]]:
    """Rows (moisture, cohesion, eta, load, tau) and the lab tau per moisture and load."""
    rows, lab = [], {}
    with path.open(newline="") as f:
        for r in csv.DictReader(f):
            m, s = float(r["moisture_pct"]), float(r["normal_stress_kpa"])
            rows.append((m, float(r["cohesion_pa"]), float(r["eta"]), s, float(r["tau_sim_kpa"])))
            lab.setdefault(m, {})[s] = float(r["tau_lab_kpa"])
    return np.array(rows), lab


class Surface:
    """The emulator's response surface of log tau (see the module docstring)."""

    def __init__(self, rows: np.ndarray) -> None:
        self.m_range = (rows[:, 0].min(), rows[:, 0].max())
        self.s_range = (rows[:, 3].min(), rows[:, 3].max())
        X = self.features(rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3])
        y = np.log(rows[:, 4])
        self.beta, *_ = np.linalg.lstsq(X, y, rcond=None)
        self.residual_sd = float(np.std(y - X @ self.beta, ddof=X.shape[1]))

    def features(self, m, coh, eta, s) -> np.ndarray:
        d = SPACE.dimensions
        us = (np.log(coh) - math.log(d[0].low)) / (math.log(d[0].high) - math.log(d[0].low))
        ue = (eta - d[1].low) / (d[1].high - d[1].low)
        um = (m - self.m_range[0]) / (self.m_range[1] - self.m_range[0])
        ul = (np.log(s) - math.log(self.s_range[0])) / (math.log(self.s_range[1]) - math.log(self.s_range[0]))
        base = [us, ue, um, ul]
        cols = [np.ones_like(us)] + base + [a * b for a, b in itertools.combinations_with_replacement(base, 2)]
        return np.column_stack(cols + [us**3, ue**3, us * us * ue, us * ue * ue])

    def tau(self, m: float, values: dict[str, float], loads) -> np.ndarray:
        n = len(loads)
        return np.exp(self.features(np.full(n, m), np.full(n, values["cohesion_pa"]), np.full(n, values["eta"]),
                                    np.asarray(loads, float)) @ self.beta)

    def floor(self, m: float, lab: dict[float, float], grid: int = 201) -> tuple[float, float, float]:
        """The surface's lowest error at moisture m on a grid: (error %, sigma_coh, eta)."""
        d = SPACE.dimensions
        u = np.linspace(0, 1, grid)
        us, ue = (a.ravel() for a in np.meshgrid(u, u))
        coh = np.exp(math.log(d[0].low) + us * (math.log(d[0].high) - math.log(d[0].low)))
        eta = d[1].low + ue * (d[1].high - d[1].low)
        f = np.zeros(coh.size)
        for s, t in lab.items():
            tau = np.exp(self.features(np.full(coh.size, m), coh, eta, np.full(coh.size, s)) @ self.beta)
            f += np.abs(tau - t) / t * 100 / len(lab)
        k = int(np.argmin(f))
        return float(f[k]), float(coh[k]), float(eta[k])


def relative_error(tau: np.ndarray, lab: np.ndarray) -> float:
    """A trial's objective as the main job scores it (Eq. 25, mean over the loads)."""
    return objective(relative_errors_pct(tau, lab), "mean")


def run_one(args: tuple) -> dict:
    """One repetition of one setting: the six moistures calibrated on the emulator."""
    surrogate, initial, budget, rep, trial_sd, bias_sd, rho = args
    rows, lab = read_trials()
    surface = Surface(rows)
    moistures = sorted(lab)
    loads = {m: sorted(lab[m]) for m in moistures}
    every = [s for m in moistures for s in loads[m]]
    rng = np.random.default_rng(1000 + rep)
    spec = OptimizerSpec(initial_points=initial, budget=budget, acquisition="gp_hedge", seed=rep, batch_size=2,
                         share_moistures=True, surrogate=surrogate)
    opts = {m: CandidateOptimizer(SPACE, spec, m, (moistures[0], moistures[-1]), lab=[(s, lab[m][s]) for s in loads[m]],
                                  objective="mean", load_range_kpa=(min(every), max(every))) for m in moistures}
    bias = {m: rng.normal(0.0, bias_sd, len(loads[m])) for m in moistures}
    history: dict[float, list[Observation]] = {m: [] for m in moistures}

    def finish(m: float, i: int) -> None:
        n = len(loads[m])
        cov = trial_sd**2 * (rho * np.ones((n, n)) + (1 - rho) * np.eye(n))
        v = history[m][i].values
        tau = surface.tau(m, v, loads[m]) * np.exp(bias[m] + rng.multivariate_normal(np.zeros(n), cov))
        se = tau * math.hypot(trial_sd, bias_sd)
        tl = np.array([lab[m][s] for s in loads[m]])
        history[m][i] = Observation(v, relative_error(tau, tl), True, None, normal_stress_kpa=tuple(loads[m]),
                                    tau_kpa=tuple(map(float, tau)), tau_se_kpa=tuple(map(float, se)))

    t0 = time.process_time()
    for k in range(budget):
        for m in moistures:
            others = [(o, h) for o in moistures if o != m for h in history[o][:max(k - 1, 0)]]
            history[m].append(Observation(opts[m].propose(history[m][:k], others), None, False))
        if k >= 1:
            for m in moistures:
                finish(m, k - 1)
    for m in moistures:
        finish(m, budget - 1)
    cpu = time.process_time() - t0
    true, noisy, params = [], [], []
    for m in moistures:
        best = min(history[m], key=lambda h: h.objective)
        tl = np.array([lab[m][s] for s in loads[m]])
        true.append(relative_error(surface.tau(m, best.values, loads[m]), tl))
        noisy.append(best.objective)
        params.append((best.values["cohesion_pa"], best.values["eta"]))
    return {"setting": f"{surrogate}:{initial}:{budget}", "rep": rep, "true_pct": true, "in_sample_pct": noisy,
            "params": params, "cpu_s_per_proposal": cpu / (budget * len(moistures))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=12)
    ap.add_argument("--settings", nargs="+", default=["objective:4:8", "tau:4:8", "objective:2:7", "tau:2:7", "tau:3:7"],
                    help="surrogate:initial_points:budget")
    ap.add_argument("--trial-sd", type=float, default=0.03)
    ap.add_argument("--bias-sd", type=float, default=0.025)
    ap.add_argument("--rho", type=float, default=0.43)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="STEM: write STEM.txt and STEM.json")
    a = ap.parse_args()
    settings = []
    for s in a.settings:
        try:
            surrogate, initial, budget = s.split(":")
            settings.append((surrogate, int(initial), int(budget)))
        except ValueError:
            ap.error(f"--settings: {s!r} is not surrogate:initial_points:budget (e.g. tau:3:7)")
    meta = run_meta()
    rows, lab = read_trials()
    surface = Surface(rows)
    jobs = [(s, i, b, rep, a.trial_sd, a.bias_sd, a.rho) for s, i, b in settings for rep in range(1, a.reps + 1)]
    with Pool(a.jobs) as pool:
        results = pool.map(run_one, jobs, chunksize=1)
    end_meta(meta)
    by = {f"{s}:{i}:{b}": [r for r in results if r["setting"] == f"{s}:{i}:{b}"] for s, i, b in settings}
    floors = {m: surface.floor(m, lab[m]) for m in sorted(lab)}
    out = [f"# benchmarks/search_emulator.py --reps {a.reps} --settings {' '.join(a.settings)} --trial-sd {a.trial_sd:g} "
           f"--bias-sd {a.bias_sd:g} --rho {a.rho:g}",
           f"# emulator: {len(rows)} rows of {TRIALS.name}, response surface residual sd {surface.residual_sd:.3f} in log tau "
           f"(the stores' noise and the surface's misfit together)",
           "# error of the calibrated trial on the surface without noise [%] (best trial picked by its noisy objective), "
           f"mean +- se over {a.reps} repetitions",
           f"{'setting':<16} {'mean over moistures':>20} {'worst moisture':>16} {'reps mean>5':>12} {'reps worst>10':>14} "
           f"{'in-sample mean':>15} {'cpu s/proposal':>15}"]
    for key, rs in by.items():
        mean = [np.mean(r["true_pct"]) for r in rs]
        worst = [np.max(r["true_pct"]) for r in rs]
        ins = [np.mean(r["in_sample_pct"]) for r in rs]
        m, se = mean_se(mean)
        w, wse = mean_se(worst)
        out.append(f"{key:<16} {m:>12.2f} +- {se:4.2f} {w:>8.2f} +- {wse:4.2f} {sum(x > 5 for x in mean):>12d} "
                   f"{sum(x > 10 for x in worst):>14d} {np.mean(ins):>15.2f} {np.mean([r['cpu_s_per_proposal'] for r in rs]):>15.3f}")
    out.append("# paired by repetition (the same bias and noise draws where the budgets agree), tau minus objective:")
    for key in by:
        if not key.startswith("tau:"):
            continue
        twin = "objective:" + key.split(":", 1)[1]
        if twin in by:
            d = [np.mean(t["true_pct"]) - np.mean(o["true_pct"]) for t, o in zip(by[key], by[twin])]
            dw = [np.max(t["true_pct"]) - np.max(o["true_pct"]) for t, o in zip(by[key], by[twin])]
            m, se = mean_se(d)
            w, wse = mean_se(dw)
            out.append(f"#   {key}: mean {m:+.2f} +- {se:.2f}, worst {w:+.2f} +- {wse:.2f} %-points")
    out.append("# the surface's own optimum per moisture (no search does better on it): "
               + ", ".join(f"{m:g} %: {f:.2f} % at {c / 1e3:.1f} kPa, eta {e:.3f}" for m, (f, c, e) in floors.items())
               + f"; mean {np.mean([f for f, _, _ in floors.values()]):.2f} %")
    out.append(footer(meta, a.jobs))
    text = "\n".join(out)
    print(text)
    if a.out is not None:
        a.out.with_name(a.out.name + ".txt").write_text(text + "\n")
        a.out.with_name(a.out.name + ".json").write_text(json.dumps({"results": results, "floors": floors}, indent=0))


if __name__ == "__main__":
    main()
