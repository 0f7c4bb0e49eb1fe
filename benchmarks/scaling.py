"""Scaling of the executors, and the coordinator's own cost per trial.

Three measurements, printed and written to ``benchmarks/scaling.txt``:

1. **Runs per hour at 1 and 2 workers**, local process pool and Dask
   LocalCluster, on one fixed small study: ``studies/quick.yaml`` reduced to
   its first ``--moistures`` moisture contents and ``--budget`` trials each,
   at the ``smoke`` fidelity with deposition relaxed (unbalanced force 0.5,
   at most 50 000 steps) so that it ends on today's engine. This is a
   throughput workload, not a physics result. A run is one backend call
   (a deposit or one normal load of a trial). Each executor is started and
   warmed up (every worker loads the Numba kernels once) before the clock
   starts; each configuration gets a fresh store, so nothing is reused. With
   a fixed seed and batch size the set of candidates must not depend on the
   number of workers; the script checks that and prints it.
2. **Service overhead per trial (ask + store)** at ``--overhead-trials``
   trials of one moisture content, measured with a *benchmark double*
   backend (``bench-null``, defined below: a closed-form Mohr-Coulomb curve,
   no simulation) run in-process by an inline executor. Only the
   coordinator's work is timed: proposing (skopt, rebuilt from the history
   each time; the GP kernel refitted at checkpoints, see calib/optimizer.py),
   scoring, and writing the trial and its three runs to SQLite. With
   ``--overhead-baseline REV`` the same measurement is also made, in the same
   run, with ``calib/optimizer.py`` as it was at git revision REV.
3. **Executor round trip per job**: a no-op job through each executor
   (transport only), sequentially and 200 at once.

The machine is shared: the load average before and after each measurement is
recorded with it.

Usage (from the repository root)::

    python benchmarks/scaling.py [--sections 1,2,3] [--budget 3] [--moistures 2] [--repeat 2]
        [--overhead-trials 200] [--overhead-baseline REV] [--out PATH] [--note TEXT]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from calib import jobs  # noqa: E402
from calib.backends import registry  # noqa: E402
from calib.backends.base import Backend  # noqa: E402
from calib.shear import Packing, ShearResult, ShearTest  # noqa: E402
from calib.calibrator import run_study  # noqa: E402
from calib.executors import DaskExecutor, Executor, LocalExecutor  # noqa: E402
from calib.optimizer import CandidateOptimizer  # noqa: E402
from calib.store import TrialStore  # noqa: E402
from calib.study import Study, load_study  # noqa: E402

STUDY = ROOT / "studies" / "quick.yaml"
THROUGHPUT_FIDELITY = {"preset": "smoke", "deposit_unbalanced": 0.5, "deposit_max_steps": 50_000}
WARMUP_FIDELITY = {**THROUGHPUT_FIDELITY, "shear_distance_mm": 0.05}  # a whole deposit, a short shear


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"{one:.2f}/{five:.2f}"


# --------------------------------------------------------------------------- 1. throughput


def throughput_study(storage_url: str, budget: int, moistures: int) -> Study:
    study = load_study(STUDY, storage_url=storage_url, budget=budget, fidelity=THROUGHPUT_FIDELITY)
    return study.with_overrides(moistures=study.moistures[:moistures])


def warm_up(executor: Executor) -> float:
    """One tiny shear test per worker, all at once, so that each worker loads the kernels."""
    study = load_study(STUDY, fidelity=WARMUP_FIDELITY)
    case = study.moistures[0]
    test = study.shear_test(case, case.points[0].normal_stress_kpa, {"cohesion_pa": 1e4, "eta": 0.1})
    b = study.backend
    t0 = time.perf_counter()
    pending = [executor.submit(f"warm-up-{i}", jobs.run_shear, b.name, dict(b.options), test.to_dict(), 600.0)
               for i in range(executor.slots)]
    for job in pending:
        out = executor.result(job)
        if not out.get("ok"):
            raise SystemExit(f"warm-up run failed: {out.get('error')}")
    return time.perf_counter() - t0


def measure_throughput(kind: str, workers: int, budget: int, moistures: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="calib-scaling-") as tmp:
        url = f"sqlite:///{Path(tmp) / 'scaling.db'}"
        study = throughput_study(url, budget, moistures)
        load_before = _load()
        executor: Executor = LocalExecutor(workers=workers) if kind == "local" else DaskExecutor(workers=workers)
        with executor:
            warm_s = warm_up(executor)
            metered = _Metered(executor)
            cpu0 = _worker_cpu_s()
            t0 = time.perf_counter()
            run_study(study, executor=metered)
            elapsed = time.perf_counter() - t0
            cpu_s = _worker_cpu_s() - cpu0
        with TrialStore(url) as store:
            sid = store.find_study(study.name).id
            runs = store.runs(study_id=sid)
            trials = [t for c in study.moistures for t in store.trials(sid, c.moisture_pct)]
            deposits = sum(store.load_sample(_sample_key(study, c)) is not None for c in study.moistures)
        busy = sum(r.wall_s or 0.0 for r in runs)
        n_runs = len(runs) + deposits
        return {
            "kind": kind,
            "workers": workers,
            "elapsed_s": elapsed,
            "warm_up_s": warm_s,
            "runs": n_runs,
            "shear_runs_complete": sum(r.status == "COMPLETE" for r in runs),
            "shear_runs_failed": sum(r.status != "COMPLETE" for r in runs),
            "deposits": deposits,
            "trials": len(trials),
            "trials_complete": sum(t.state == "COMPLETE" for t in trials),
            "runs_per_hour": n_runs / elapsed * 3600.0,
            "shear_busy_s": busy,
            "worker_cpu_s": cpu_s,
            "job_wall_s": metered.job_wall_s,
            "occupancy": metered.job_wall_s / (elapsed * workers),
            "cpu_share": cpu_s / (elapsed * workers),
            "runs_per_cpu_s": n_runs / cpu_s if cpu_s > 0 else float("nan"),
            "candidates": sorted(
                (t.moisture_pct, t.number, tuple(sorted((k, round(float(v), 12)) for k, v in t.params.items())))
                for t in trials
            ),
            "load": f"{load_before} -> {_load()}",
        }


class _Metered:
    """Passes everything to an executor and adds up the wall time each job reports.

    Every job of the calibrator (deposit or shear run) returns a dict with its
    own ``wall_s``; their sum over wall time x workers is the slot occupancy.
    """

    def __init__(self, inner: Executor) -> None:
        self.inner = inner
        self.job_wall_s = 0.0

    @property
    def slots(self) -> int:
        return self.inner.slots

    def submit(self, key: str, fn: Any, /, *args: Any, **kwargs: Any) -> Any:
        return self.inner.submit(key, fn, *args, **kwargs)

    def wait(self, jobs: Any, timeout: float | None = None) -> Any:
        return self.inner.wait(jobs, timeout)

    def result(self, job: Any) -> Any:
        out = self.inner.result(job)
        if isinstance(out, dict):
            self.job_wall_s += float(out.get("wall_s") or 0.0)
        return out

    def close(self) -> None:
        self.inner.close()


def _worker_cpu_s() -> float:
    """CPU seconds (user + system) used so far by every process below this one.

    Over a measurement, this divided by wall time x workers is the share of a
    core each worker actually got: 1.0 on an idle machine, less when other
    people's work competes for the cores.
    """
    total = 0.0
    for child in psutil.Process().children(recursive=True):
        try:
            t = child.cpu_times()
        except psutil.Error:
            continue
        total += t.user + t.system
    return total


def _sample_key(study: Study, case: Any) -> str:
    from calib.calibrator import deposit_test

    return deposit_test(study, case).key()


# --------------------------------------------------------------------------- 2. overhead (benchmark doubles)


class NullBackend(Backend):
    """BENCHMARK DOUBLE, not a simulation: tau follows a Mohr-Coulomb line of the parameters.

    It exists so that the coordinator's own cost per trial can be timed with
    no simulation time mixed in.
    """

    name = "bench-null"

    def _simulate(self, test: ShearTest, workdir: Path) -> ShearResult:
        p = test.particle
        c_kpa = 4.0 * math.log10(max(p.cohesion_normal_pa, 1.0)) - 8.0
        tau = c_kpa + test.normal_stress_kpa * math.tan(math.radians(22.0 + 60.0 * p.eta_roll))
        x = np.linspace(0.0, 2.0, 21)
        curve = tau * np.sin(np.clip(x, 0.0, 1.0) * math.pi / 2)
        tau_max, at = ShearResult.peak(x, curve)
        return ShearResult(x, curve * 3.6, curve, np.full_like(x, 30.0), np.full_like(x, test.normal_stress_kpa),
                           tau_max, at, counts={"spheres": 0})

    def deposit(self, test: ShearTest) -> Packing:
        rng = np.random.default_rng(test.seed)
        return Packing(rng.uniform(0.0, 10.0, (4, 3)), np.full(4, 0.9), {"unbalanced_force": 0.0, "coordination": 0.0})


class _InlineJob:
    def __init__(self, key: str, value: Any, error: BaseException | None) -> None:
        self.key, self.value, self.error, self.attempts = key, value, error, 1


class InlineExecutor:
    """BENCHMARK DOUBLE: runs each job at submit time in this process (no transport)."""

    slots = 2

    def submit(self, key: str, fn: Any, /, *args: Any, **kwargs: Any) -> _InlineJob:
        try:
            return _InlineJob(key, fn(*args, **kwargs), None)
        except Exception as exc:
            return _InlineJob(key, None, exc)

    def wait(self, jobs: Any, timeout: float | None = None) -> tuple[list, list]:
        return list(jobs), []

    def result(self, job: _InlineJob) -> Any:
        if job.error is not None:
            raise job.error
        return job.value

    def close(self) -> None:
        pass


def optimizer_at(rev: str) -> type:
    """``CandidateOptimizer`` of ``calib/optimizer.py`` as committed at git revision ``rev``.

    Loaded from ``git show`` as a module of its own, so that the old and the
    new proposal code can be timed side by side in one run.
    """
    import importlib.util
    import subprocess

    source = subprocess.run(["git", "show", f"{rev}:calib/optimizer.py"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout
    name = f"_calib_optimizer_at_{rev.replace('/', '_').replace('~', '_').replace('^', '_')}"
    with tempfile.TemporaryDirectory(prefix="calib-optimizer-") as tmp:
        path = Path(tmp) / f"{name}.py"
        path.write_text(source)
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # dataclasses look their module up
        spec.loader.exec_module(module)
    return module.CandidateOptimizer


def measure_overhead(n_trials: int, optimizer_cls: type = CandidateOptimizer) -> dict[str, Any]:
    import calib.calibrator as calibrator

    unregister = registry.register("bench-null", lambda: NullBackend)
    ask_s: list[float] = []
    original = optimizer_cls.propose

    def timed_propose(self: Any, history: Any) -> dict[str, float]:
        t = time.perf_counter()
        try:
            return original(self, history)
        finally:
            ask_s.append(time.perf_counter() - t)

    stamps: list[float] = []
    optimizer_cls.propose = timed_propose  # type: ignore[method-assign]
    in_use = calibrator.CandidateOptimizer
    calibrator.CandidateOptimizer = optimizer_cls  # type: ignore[misc]
    try:
        with tempfile.TemporaryDirectory(prefix="calib-overhead-") as tmp:
            url = f"sqlite:///{Path(tmp) / 'overhead.db'}"
            study = load_study(STUDY, storage_url=url, budget=n_trials)
            study = study.with_overrides(
                moistures=study.moistures[:1],
                backend=dataclasses.replace(study.backend, name="bench-null", options={}),
            )
            load_before = _load()
            t0 = time.perf_counter()
            run_study(study, executor=InlineExecutor(), on_trial=lambda m, t: stamps.append(time.perf_counter()))
            elapsed = time.perf_counter() - t0
            with TrialStore(url) as store:
                trials = store.trials(store.find_study(study.name).id, study.moistures[0].moisture_pct)
                candidates = [dict(t.params) for t in trials]
                best = min((t.objective for t in trials if t.objective is not None), default=math.nan)
    finally:
        optimizer_cls.propose = original  # type: ignore[method-assign]
        calibrator.CandidateOptimizer = in_use  # type: ignore[misc]
        unregister()
    gaps = np.diff([t0] + stamps)
    ask = np.asarray(ask_s)
    return {
        "trials": len(stamps),
        "elapsed_s": elapsed,
        "per_trial_s": elapsed / max(len(stamps), 1),
        "ask_mean_s": float(np.mean(ask)),
        "ask_last20_s": float(np.mean(ask[-20:])),
        "ask_max_s": float(np.max(ask)),
        "ask_max_at": int(np.argmax(ask)),
        "ask_max_after_first_s": float(np.max(ask[1:])) if len(ask) > 1 else math.nan,
        "first20_per_trial_s": float(np.mean(gaps[:20])),
        "last20_per_trial_s": float(np.mean(gaps[-20:])),
        "rest_per_trial_s": (elapsed - float(np.sum(ask))) / max(len(stamps), 1),
        "best_objective": best,
        "candidates": candidates,
        "load": f"{load_before} -> {_load()}",
    }


# --------------------------------------------------------------------------- 3. transport


def measure_round_trip(kind: str, workers: int = 2, n: int = 200) -> dict[str, Any]:
    executor: Executor = LocalExecutor(workers=workers) if kind == "local" else DaskExecutor(workers=workers)
    with executor:
        executor.result(executor.submit("warm", math.sqrt, 4.0))
        t0 = time.perf_counter()
        for i in range(50):
            executor.result(executor.submit(f"seq-{i}", math.sqrt, float(i)))
        sequential = (time.perf_counter() - t0) / 50
        t0 = time.perf_counter()
        batch = [executor.submit(f"batch-{i}", math.sqrt, float(i)) for i in range(n)]
        assert [executor.result(j) for j in batch] == [math.sqrt(float(i)) for i in range(n)]
        batched = (time.perf_counter() - t0) / n
    return {"kind": kind, "workers": workers, "sequential_s": sequential, "batched_s": batched}


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--budget", type=int, default=3, help="trials per moisture content in the throughput study")
    ap.add_argument("--moistures", type=int, default=2, help="moisture contents in the throughput study")
    ap.add_argument("--overhead-trials", type=int, default=200)
    ap.add_argument("--overhead-baseline", default="", metavar="REV",
                    help="also time section 2 with calib/optimizer.py as of this git revision (e.g. a commit)")
    ap.add_argument("--repeat", type=int, default=2, help="rounds of the four throughput configurations")
    ap.add_argument("--sections", default="1,2,3", help="which measurements to run, e.g. 1 or 2,3")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("scaling.txt"))
    ap.add_argument("--json", type=Path, default=None, help="also write the raw figures here")
    ap.add_argument("--note", default="", help="a line about the code measured (commit, snapshot)")
    args = ap.parse_args(argv)
    sections = {int(x) for x in args.sections.split(",") if x.strip()}
    logging.basicConfig(level=logging.ERROR)

    lines = [
        "calib executor scaling  (python benchmarks/scaling.py "
        f"--sections {args.sections} --budget {args.budget} --moistures {args.moistures} --repeat {args.repeat} "
        f"--overhead-trials {args.overhead_trials}"
        + (f" --overhead-baseline {args.overhead_baseline})" if args.overhead_baseline else ")"),
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; shared with others "
        "(load average 1/5 min shown)",
    ]
    if args.note:
        lines.append(f"code: {args.note}")
    lines.append("")

    def emit(line: str) -> None:
        print(line, flush=True)
        lines.append(line)

    for line in lines:
        print(line)
    raw: dict[str, Any] = {}

    if 1 in sections:
        emit(f"1. throughput: {STUDY.relative_to(ROOT)}, first {args.moistures} moisture contents x {args.budget} trials "
             f"x 3 loads + 1 deposit each; fidelity {json.dumps(THROUGHPUT_FIDELITY)}; {args.repeat} rounds")
        emit(f"   {'executor':<8} {'workers':>7} {'runs':>5} {'failed':>6} {'wall s':>8} {'runs/h':>8} "
             f"{'occupancy':>9} {'cpu share':>9} {'runs/cpu s':>10}  load")
        results: dict[tuple[str, int], list[dict[str, Any]]] = {}
        for rnd in range(args.repeat):
            order = [(k, w) for k in ("local", "dask") for w in (1, 2)]
            for kind, workers in order if rnd % 2 == 0 else order[::-1]:
                r = measure_throughput(kind, workers, args.budget, args.moistures)
                results.setdefault((kind, workers), []).append(r)
                emit(f"   {kind:<8} {workers:>7} {r['runs']:>5} {r['shear_runs_failed'] + (args.moistures - r['deposits']):>6} "
                     f"{r['elapsed_s']:>8.1f} {r['runs_per_hour']:>8.0f} {r['occupancy']:>9.2f} {r['cpu_share']:>9.2f} "
                     f"{r['runs_per_cpu_s']:>10.3f}  {r['load']}")
        emit("   occupancy: wall time the jobs report / (wall x workers), i.e. how full the executor kept its slots;")
        emit("   cpu share: CPU seconds the workers got / (wall x workers), 1.0 = a whole core each;")
        emit("   runs/cpu s: runs per CPU second of the workers (the cost of a run, whatever the machine's load)")

        def mean(cfg: tuple[str, int], field: str) -> float:
            return float(np.mean([r[field] for r in results[cfg]]))

        for kind in ("local", "dask"):
            one, two = (kind, 1), (kind, 2)
            measured = mean(two, "runs_per_hour") / mean(one, "runs_per_hour")
            estimate = 2.0 * (mean(two, "runs_per_cpu_s") / mean(one, "runs_per_cpu_s")) * (
                mean(two, "occupancy") / mean(one, "occupancy"))
            emit(f"   {kind:<6} mean runs/h {mean(one, 'runs_per_hour'):5.0f} at 1 worker, {mean(two, 'runs_per_hour'):5.0f} at 2: "
                 f"measured speed-up {measured:.2f}x with cpu share {mean(one, 'cpu_share'):.2f} vs {mean(two, 'cpu_share'):.2f}; "
                 f"estimate for two free cores {estimate:.2f}x (target >= 1.8x)")
        emit("   estimate = 2 x (runs/cpu s at 2 / at 1) x (occupancy at 2 / at 1): the speed-up if each worker had a core")
        cands = [r["candidates"] for rs in results.values() for r in rs]
        emit(f"   same candidates in every configuration: {'yes' if all(c == cands[0] for c in cands) else 'NO'} "
             f"({len(cands[0])} trials)")
        raw["throughput"] = {f"{k}-{w}": [{kk: vv for kk, vv in r.items() if kk != "candidates"} for r in rs]
                             for (k, w), rs in results.items()}
        emit("")

    if 2 in sections:
        configs: list[tuple[str, type]] = [("this tree", CandidateOptimizer)]
        if args.overhead_baseline:
            configs.insert(0, (f"optimizer.py at {args.overhead_baseline}", optimizer_at(args.overhead_baseline)))
        emit(f"2. service overhead per trial (ask + store), {args.overhead_trials} trials, one moisture content, "
             "BENCHMARK DOUBLE backend 'bench-null' run inline (no simulation):")
        runs: dict[str, dict[str, Any]] = {}
        for label, cls in configs:
            o = measure_overhead(args.overhead_trials, cls)
            runs[label] = o
            raw.setdefault("overhead", {})[label] = {k: v for k, v in o.items() if k != "candidates"}
            emit(f"   {label}: per trial {o['per_trial_s']:.3f} s mean (first 20: {o['first20_per_trial_s']:.3f} s, "
                 f"last 20: {o['last20_per_trial_s']:.3f} s); ask alone {o['ask_mean_s']:.3f} s mean, "
                 f"{o['ask_last20_s']:.3f} s over the last 20, slowest {o['ask_max_s']:.3f} s (proposal "
                 f"{o['ask_max_at']}), slowest after the first {o['ask_max_after_first_s']:.3f} s; store + scoring "
                 f"+ the rest {o['rest_per_trial_s']:.3f} s; best objective {o['best_objective']:.2f} %;  "
                 f"load {o['load']}")
        if len(runs) == 2:
            (la, a), (lb, b) = runs.items()
            same = next((i for i, (x, y) in enumerate(zip(a["candidates"], b["candidates"])) if x != y), None)
            emit(f"   candidates: {'identical' if same is None else f'identical up to trial {same - 1}, then differ'} "
                 f"({la} vs {lb})")
        emit("")

    if 3 in sections:
        emit("3. executor round trip of a no-op job (transport only), 2 workers:")
        for kind in ("local", "dask"):
            t = measure_round_trip(kind)
            raw[f"round_trip_{kind}"] = t
            emit(f"   {kind:<6} one at a time {t['sequential_s'] * 1e3:7.2f} ms/job;  200 at once "
                 f"{t['batched_s'] * 1e3:7.2f} ms/job")

    args.out.write_text("\n".join(lines) + "\n")
    if args.json:
        args.json.write_text(json.dumps(raw, indent=2, default=str))
    print(f"\nwritten to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
