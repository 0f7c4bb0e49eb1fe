"""Command line: calib run | resume | status | export | report | simulate | db.

Every command catches CalibError, prints one line and exits non-zero; the
traceback only with --debug.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Sequence

from calib.errors import CalibError

log = logging.getLogger("calib")

EXIT_ERROR = 1
EXIT_INTERRUPTED = 130


# --------------------------------------------------------------------------- commands


def _load(args, **overrides):
    from calib.study import load_study

    return load_study(args.study, storage_url=getattr(args, "storage", None), budget=getattr(args, "budget", None), **overrides)


def _print_summary(summaries) -> None:
    for s in summaries:
        best = "-" if s.best_objective is None else f"{s.best_objective:.2f} %"
        params = "" if not s.best_params else "  " + ", ".join(f"{k}={v:.4g}" for k, v in s.best_params.items())
        extra = f"  (sample failed: {s.sample_error})" if s.sample_error else ""
        running = f" / {s.running} running" if s.running else ""
        print(f"  x = {s.moisture_pct:5.1f} %  trials {s.complete} done / {s.failed} failed{running} / {s.budget} budget"
              f"  best {best}{params}{extra}")


def _calibrate(args, require_existing: bool) -> int:
    from calib.calibrator import Interrupted, run_study

    study = _load(args)
    progress = _Progress(study, args.budget, enabled=not args.quiet)
    try:
        summaries = run_study(study, budget=args.budget, on_trial=progress.update, require_existing=require_existing)
    except Interrupted as exc:
        progress.close()
        print(f"calib: {exc}", file=sys.stderr)
        return EXIT_INTERRUPTED
    progress.close()
    print(f"study '{study.name}' ({study.storage_url}):")
    _print_summary(summaries)
    return 0


class _Progress:
    """tqdm bar: trials done over the whole study, best objective per moisture."""

    def __init__(self, study, budget, enabled: bool) -> None:
        self.best: dict[float, float] = {}
        self.bar = None
        if enabled:
            from tqdm import tqdm

            total = (budget or study.optimizer.budget) * len(study.moistures)
            self.bar = tqdm(total=total, desc=study.name, unit="trial", file=sys.stderr, dynamic_ncols=True)

    def update(self, moisture_pct: float, trial) -> None:
        if trial.state == "COMPLETE" and trial.objective is not None:
            self.best[moisture_pct] = min(self.best.get(moisture_pct, float("inf")), trial.objective)
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix_str(" ".join(f"{m:g}%:{v:.1f}" for m, v in sorted(self.best.items())))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def cmd_run(args) -> int:
    return _calibrate(args, require_existing=False)


def cmd_resume(args) -> int:
    return _calibrate(args, require_existing=True)


def cmd_status(args) -> int:
    from calib.calibrator import summarize
    from calib.export import open_results

    study = _load(args)
    store, study_id = open_results(study)
    try:
        budget = args.budget or study.optimizer.budget
        summaries = [summarize(c.moisture_pct, store.trials(study_id, c.moisture_pct), budget) for c in study.moistures]
    finally:
        store.close()
    print(f"study '{study.name}' ({study.storage_url}), objective: {study.objective} relative error")
    _print_summary(summaries)
    return 0


def cmd_export(args) -> int:
    from calib.export import export

    study = _load(args)
    text = export(study, args.format, args.output)
    if args.output is None:
        sys.stdout.write(text)
    else:
        print(f"wrote {args.output}")
    return 0


def cmd_report(args) -> int:
    from calib.report import watch_report, write_report

    study = _load(args)
    if args.every is not None and not args.watch:
        raise CalibError("--every needs --watch (it sets how often --watch rewrites the page)")
    if not args.watch:
        out = write_report(study, args.output)
        print(f"wrote {out / 'index.html'} (and the PNGs beside it)")
        return 0

    def written(out, prog) -> None:
        print(f"{prog.written_at:%H:%M:%S} wrote {out / 'index.html'}: {prog.state}, "
              f"{sum(prog.done.values())}/{prog.budget * len(prog.done)} trials", flush=True)

    watch_report(study, args.output, every_s=args.every if args.every is not None else 10.0, on_write=written)
    return 0


def cmd_simulate(args) -> int:
    import time

    from calib.backends.registry import get_backend
    from calib.fidelity import resolve

    study = _load(args)
    case = study.moisture(args.moisture)
    values = {}
    for name in study.parameters.names:
        values[name] = args.cohesion if name.startswith("cohesion") else args.eta
    test = study.shear_test(case, args.normal_stress, values)
    changes = {}
    if args.fidelity is not None:
        changes["fidelity"] = resolve(args.fidelity, where="--fidelity")
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.threads is not None:
        changes["threads"] = args.threads
    if changes:
        test = test.replace(**changes)
    name = args.backend or study.backend.name
    options = dict(study.backend.options) if name == study.backend.name else {}
    backend = get_backend(name, **options)
    t0 = time.perf_counter()
    result = backend.run(test)
    wall = time.perf_counter() - t0
    counts = ", ".join(f"{k} {v}" for k, v in result.counts.items())
    phases = ", ".join(f"{k} {v:.1f} s" for k, v in result.wall_s.items())
    steps = ", ".join(f"{k} {v}" for k, v in result.steps.items())
    print(f"backend {result.backend} {result.backend_version}, fidelity {test.fidelity.name}, seed {test.seed}")
    print(f"x = {case.moisture_pct:g} %, sigma = {args.normal_stress:g} kPa, cohesion = {args.cohesion:g} Pa, eta = {args.eta:g}")
    print(f"tau_max = {result.tau_max_kpa:.3f} kPa at {result.displacement_at_peak_mm:.3f} mm")
    print(f"counts: {counts}")
    print(f"steps: {steps}")
    print(f"time: {phases} (wall {wall:.1f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_dict()))
        print(f"wrote {args.json}")
    return 0


def cmd_db(args) -> int:
    from calib.store.migrate import current_revision, head_revision, upgrade

    url = args.storage
    if url is None:
        if args.study is None:
            raise CalibError("calib db needs a study file or --storage URL")
        url = _load(args).storage_url
    if args.db_command == "upgrade":
        before = current_revision(url)
        upgrade(url)
        print(f"{url}: schema {before or 'empty'} -> {current_revision(url)}")
    else:
        cur = current_revision(url)
        head = head_revision()
        state = "up to date" if cur == head else f"outdated: run `calib db upgrade --storage {url}`"
        print(f"{url}: schema {cur or 'empty'} (head {head}) {state}")
    return 0


def cmd_schema(args) -> int:
    from calib.study import json_schema

    print(json.dumps(json_schema(), indent=2))
    return 0


# --------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="calib", description="Calibrate DEM micromechanical parameters against direct shear box tests.")
    p.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    def study_cmd(name: str, help_: str):
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.add_argument("study", help="the study file (YAML)")
        sp.add_argument("--storage", help="SQLAlchemy URL of the trial store (default: the study's)")
        return sp

    for name, help_, fn in (("run", "create or continue a study and calibrate every moisture content", cmd_run),
                            ("resume", "continue an interrupted study (reuses every finished run)", cmd_resume)):
        sp = study_cmd(name, help_)
        sp.add_argument("--budget", type=int, help="trials per moisture content (default: the study's)")
        sp.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
        sp.set_defaults(func=fn)

    sp = study_cmd("status", "per moisture: trials done / failed / budget, best objective and parameters")
    sp.add_argument("--budget", type=int, help="budget to show (default: the study's)")
    sp.set_defaults(func=cmd_status)

    sp = study_cmd("export", "the calibrated parameter table with fits against moisture")
    sp.add_argument("--format", choices=("csv", "json", "yaml"), default="csv")
    sp.add_argument("-o", "--output", help="file to write (default: standard output)")
    sp.set_defaults(func=cmd_export)

    sp = study_cmd("report", "one self-contained page (index.html) with the table, the fits and per moisture the "
                             "envelopes, convergence, shear curves and failed trials, plus the PNG plots")
    sp.add_argument("-o", "--output", help="directory (default: <study>_report beside the study file)")
    sp.add_argument("--budget", type=int, help="budget the page counts trials against (default: the study's)")
    sp.add_argument("--watch", action="store_true", help="rewrite the page every --every seconds until the study finishes")
    sp.add_argument("--every", type=float, metavar="N", help="seconds between rewrites with --watch (default 10)")
    sp.set_defaults(func=cmd_report)

    sp = study_cmd("simulate", "run one shear test and print tau_max, the displacement at peak, counts and timings")
    sp.add_argument("--moisture", type=float, required=True, help="moisture content [%%] (must be in the study)")
    sp.add_argument("--normal-stress", type=float, required=True, help="normal stress [kPa]")
    sp.add_argument("--cohesion", type=float, required=True, help="bond strength sigma_coh = tau_coh [Pa]")
    sp.add_argument("--eta", type=float, required=True, help="rolling/twisting resistance eta_r = eta_tw [-]")
    sp.add_argument("--backend", choices=("dem", "yade"), help="default: the study's")
    sp.add_argument("--fidelity", help="fidelity preset (default: the study's)")
    sp.add_argument("--seed", type=int, help="sample seed")
    sp.add_argument("--threads", type=int, help="engine threads")
    sp.add_argument("--json", help="write the whole result to this JSON file")
    sp.set_defaults(func=cmd_simulate)

    sp = sub.add_parser("schema", help="print the study file's JSON Schema (draft 2020-12) for editors",
                        description="Print the JSON Schema (draft 2020-12) of a study file, for editors to check and complete it.")
    sp.set_defaults(func=cmd_schema)

    db = sub.add_parser("db", help="trial store schema: upgrade | current")
    dbs = db.add_subparsers(dest="db_command", required=True)
    for name, help_ in (("upgrade", "migrate the store to the newest schema"), ("current", "show the schema revision")):
        sp = dbs.add_parser(name, help=help_)
        sp.add_argument("study", nargs="?", help="a study file (its storage URL is used)")
        sp.add_argument("--storage", help="SQLAlchemy URL")
        sp.set_defaults(func=cmd_db)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING, format="calib: %(levelname)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except CalibError as exc:
        if args.debug:
            raise
        print(f"calib: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("calib: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
