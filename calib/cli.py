"""Command line: calib run | resume | status | validate | diagnose | export | report | simulate | db.

Every command catches CalibError, prints one line and exits non-zero; the
traceback only with --debug.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from pathlib import Path
from typing import Sequence

from calib.errors import CalibError, StudyError

#: `calib diagnose --search`'s default (calib.diagnose.Options.search: the same number, checked by the tests)
DIAGNOSE_SEARCH_ROUNDS = 0

log = logging.getLogger("calib")

EXIT_ERROR = 1
EXIT_INTERRUPTED = 130


# --------------------------------------------------------------------------- commands


def _load(args, **overrides):
    from calib.study import load_study

    return load_study(args.study, storage_url=getattr(args, "storage", None), budget=getattr(args, "budget", None), **overrides)


def _not_run(s) -> str | None:
    """Why a moisture has no calibrated parameters (None: it has)."""
    if s.calibrated:
        return None
    if s.sample_error:
        return f"did not run: its sample could not be deposited ({s.sample_error})"
    if s.failed and not s.running:
        return f"not calibrated: all {s.failed} trials failed"
    if not (s.complete or s.failed or s.running):
        return "not run yet"
    return None  # still running


def _print_summary(summaries) -> None:
    for s in summaries:
        best = "-" if s.best_objective is None else f"{s.best_objective:.2f} %"
        if s.best_objective is not None:
            best += f" +- {s.best_objective_se:.2f}" if s.best_objective_se is not None else " (se unknown)"
            best += f" at {s.best_fidelity} (refine, {s.refined} trials)" if s.best_fidelity else ""
        params = "" if not s.best_params else "  " + ", ".join(f"{k}={v:.4g}" for k, v in s.best_params.items())
        why = _not_run(s)
        extra = f"  {why}" if why else ""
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
    finally:
        progress.close()
    print(f"study '{study.name}' ({study.storage_url}):")
    _print_summary(summaries)
    missing = [s for s in summaries if not s.calibrated]
    if missing:  # a study that calibrated nothing at some moisture did not succeed
        for s in missing:
            print(f"calib: error: moisture {s.moisture_pct:g} % was not calibrated: {_not_run(s)}", file=sys.stderr)
        return EXIT_ERROR
    return 0


def _output_file(path: str, option: str) -> Path:
    """Refuse an output file that cannot be written, before any work is done."""
    p = Path(path)
    if p.is_dir():
        raise StudyError(f"{option} {path}: is a directory; name a file in it, e.g. {p / 'out'}")
    if not p.parent.is_dir():
        raise StudyError(f"{option} {path}: folder {p.parent} does not exist; create it or name another file")
    if not os.access(p.parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise StudyError(f"{option} {path}: cannot write there (permission denied); name another file")
    return p


class _Progress:
    """tqdm bar: trials done over the whole study, best objective per moisture.

    The bar appears with the first finished trial, so that a run refused at
    start (a changed spec, a busy study) prints its one error line alone.
    """

    def __init__(self, study, budget, enabled: bool) -> None:
        self.best: dict[float, float] = {}
        self.bar = None
        self.enabled = enabled
        self.name = study.name
        self.total = (budget or study.optimizer.budget) * len(study.moistures)

    def update(self, moisture_pct: float, trial) -> None:
        from calib.store import TrialState

        if trial.state is TrialState.COMPLETE and trial.objective is not None:
            self.best[moisture_pct] = min(self.best.get(moisture_pct, float("inf")), trial.objective)
        if self.enabled and self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, desc=self.name, unit="trial", file=sys.stderr, dynamic_ncols=True)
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
    from calib.results import open_results, summarize
    from calib.shear import moisture_key

    study = _load(args)
    store, study_id = open_results(study)
    try:
        budget = args.budget or study.optimizer.budget
        failures = store.deposit_failures(study_id)
        summaries = [summarize(c.moisture_pct, store.trials(study_id, c.moisture_pct), budget,
                               failures.get(moisture_key(study.deposit_case(c).moisture_pct))) for c in study.moistures]
    finally:
        store.close()
    print(f"study '{study.name}' ({study.storage_url}), objective: {study.objective} relative error")
    _print_summary(summaries)
    return 0


def cmd_validate(args) -> int:
    from calib.store import TrialStore
    from calib.validate import Validator, format_floor, format_validation
    from calib.executors import make_executor

    study = _load(args)
    if args.samples is not None and args.samples < 1:
        raise StudyError(f"--samples {args.samples}: must be an integer >= 1")
    from calib.results import open_results

    probe, _ = open_results(study)  # read-only: no store, a changed spec or no study is refused before any work
    probe.close()
    store = TrialStore(study.storage_url, create=False)
    executor = None
    try:
        bar = None
        validator = Validator(study, store, None, samples=args.samples)
        todo = validator.missing_runs()
        print(f"validating study '{study.name}' on {validator.samples} fresh samples per moisture "
              f"(seeds {study.backend.validation_seed(0)}..{study.backend.validation_seed(validator.samples - 1)}): "
              f"{todo} runs to do", flush=True)
        if todo:
            spec = study.executor
            executor = make_executor(spec.kind, workers=spec.workers, address=spec.address)
            validator.executor = executor
            if not args.quiet:
                from tqdm import tqdm

                bar = tqdm(total=todo, desc="validate", unit="run", file=sys.stderr, dynamic_ncols=True)
                validator.on_run = lambda done, _: bar.update(1)
            try:
                results = validator.run()
            except KeyboardInterrupt:
                print(f"calib: interrupted; finished runs are kept. Continue with `calib validate {study.path or 'STUDY.yaml'}`",
                      file=sys.stderr)
                return EXIT_INTERRUPTED
            finally:
                if bar is not None:
                    bar.close()
        else:
            from calib.validate import summarize

            results = summarize(study, store, validator.study_id, validator.samples)
    finally:
        if executor is not None:
            executor.close()
        store.close()
    for v in results:
        print(format_validation(v))
    floor = format_floor(results)
    if floor is not None:
        print(floor)
    return 0


def cmd_diagnose(args) -> int:
    from calib.diagnose import Options, check_options, diagnose_study
    from calib.diagnose.output import table
    from calib.results import open_results

    study = _load(args)
    effects = None
    if args.effects is not None:
        effects = tuple(e.strip() for e in args.effects.split(",") if e.strip())
    opts = Options(effects=effects, replicates=args.replicates, fresh=args.fresh, budget=args.refit_budget,
                   search=DIAGNOSE_SEARCH_ROUNDS if args.search is None else args.search, lab_cv_pct=args.lab_cv, lab_samples=args.lab_samples, refit=args.refit,
                   shift=args.shift, separate=not args.no_separate)
    check_options(study, opts)  # bad options are refused before the store is opened
    probe, _ = open_results(study)  # read-only: no store, a changed spec or no study is refused before any work
    probe.close()
    try:
        result = diagnose_study(study, opts, Path(args.output) if args.output else None,
                                say=lambda m: print(m, flush=True))
    except KeyboardInterrupt:
        print(f"calib: interrupted; finished runs are kept. Continue with `calib diagnose {study.path or 'STUDY.yaml'}`",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    for line in table(result):
        print(line)
    print("wrote " + ", ".join(result["files"]))
    return 0


#: the format each extension of ``export -o FILE`` stands for
EXPORT_EXTENSIONS = {".csv": "csv", ".json": "json", ".yaml": "yaml", ".yml": "yaml"}


def _export_format(given: str | None, output: str | None) -> str:
    """The export's format: --format, else the extension of -o (csv, json, yaml), else csv.

    Raises:
        CalibError: an -o FILE whose extension is another format's than --format's, or none of them without --format.
    """
    if output is None:
        return given or "csv"
    ext = Path(output).suffix.lower()
    implied = EXPORT_EXTENSIONS.get(ext)
    if given is None:
        if implied is None:
            known = ", ".join(EXPORT_EXTENSIONS)
            raise CalibError(f"-o {output}: the extension {ext or '(none)'} names no export format; name a file ending "
                             f"in {known}, or give --format csv|json|yaml")
        return implied
    if implied is not None and implied != given:
        raise CalibError(f"-o {output}: the extension says {implied}, --format says {given}; make them agree")
    return given


def cmd_export(args) -> int:
    from calib.export import export, fits_path

    args.format = _export_format(args.format, args.output)
    study = _load(args)
    if args.output is not None:
        _output_file(args.output, "-o")
        if args.format == "csv":
            _output_file(str(fits_path(args.output)), "-o (its fits file)")
    text, written = export(study, args.format, args.output)
    if args.output is None:
        sys.stdout.write(text)
        if args.format == "csv":
            print("calib: the fits against moisture are not in the CSV table: use -o FILE (they go to FILE.fits.csv) "
                  "or --format json", file=sys.stderr)
    else:
        print(f"wrote {' and '.join(str(p) for p in written)}")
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

    from calib.fidelity import resolve
    from calib.jobs import make_backend, time_limit
    from calib.timeouts import Timeout

    for option, value, low in (("--cohesion", args.cohesion, 0.0), ("--eta", args.eta, 0.0),
                               ("--normal-stress", args.normal_stress, None)):
        if not math.isfinite(value) or (low is not None and value < low) or (low is None and value <= 0):
            bound = f">= {low:g}" if low is not None else "> 0"
            raise StudyError(f"{option} {value:g}: must be a finite number {bound}")
    if args.threads is not None and args.threads < 1:
        raise StudyError(f"--threads {args.threads}: must be an integer >= 1")
    if args.json:
        _output_file(args.json, "--json")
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
    backend, alarm_s = make_backend(name, options, Timeout.from_study(study))  # the study's time limit, as in a run
    t0 = time.perf_counter()
    with time_limit(alarm_s):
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
    from calib.store.engine import safe_url, sqlite_path
    from calib.store.migrate import current_revision, head_revision, schema_state, upgrade

    url = args.storage
    if url is None:
        if args.study is None:
            raise CalibError("calib db needs a study file or --storage URL")
        url = _load(args).storage_url
    shown = safe_url(url)
    if args.db_command == "upgrade":
        path = sqlite_path(url)
        before = None if path is not None and not path.exists() else current_revision(url)
        after = upgrade(url)
        print(f"{shown}: schema {before or 'empty'} -> {after}")
        return 0
    cur, state, usable = schema_state(url)
    print(f"{shown}: schema {cur or 'empty'} (head {head_revision()}) {state}")
    return 0 if usable else EXIT_ERROR


def cmd_schema(args) -> int:
    from calib.study import json_schema

    print(json.dumps(json_schema(), indent=2))
    return 0


# --------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    from calib.export import FORMATS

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

    sp = study_cmd("validate", "run each moisture's calibrated parameters on fresh samples (seeds the search never "
                               "used) and print the out-of-sample error with its standard error")
    sp.add_argument("--samples", type=int, help="fresh samples per moisture (default: the study's validation.samples, 3)")
    sp.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sp.set_defaults(func=cmd_validate)

    sp = study_cmd("diagnose", "where the calibrated model still misses the lab, which unmodelled effect explains it, "
                               "and how far the gap shrinks with it (writes diagnosis.json and plots)")
    sp.add_argument("--effects", help="comma-separated effects to screen (default: every library effect the backend models)")
    sp.add_argument("--replicates", type=int, default=4, help="diagnosis samples per moisture (default 4, at least 2)")
    sp.add_argument("--fresh", type=int, default=2, help="further fresh samples for the refits' held-out check (default 2)")
    sp.add_argument("--budget", type=int, default=1, dest="refit_budget",
                    help="refit steps per refitted model (default 1; 0: screening only)")
    sp.add_argument("--search", type=int, default=None, metavar="ROUNDS",
                    help=f"then recalibrate every refitted model, the base model too, with ROUNDS rounds of the tau "
                         f"surrogate's search per moisture, and confirm at each moisture's best point "
                         f"(default {DIAGNOSE_SEARCH_ROUNDS}; 0: the refit steps alone)")
    sp.add_argument("--shift", action="store_true",
                    help="also run every refitted model, the base model too, at two shifted starts (the "
                         "calibration's trials as a global model of tau, corrected by the model's own runs) and keep, "
                         "per moisture, the best of its three points on the diagnosis samples (two more sets a model, "
                         "and the kept points on the fresh samples)")
    sp.add_argument("--no-separate", action="store_true",
                    help="where the answer's effect is not told apart from another, do not run the two at loads "
                         "beyond the lab's to say which further lab test would tell them apart")
    sp.add_argument("--refit", default="significant", metavar="WHICH",
                    help="significant (default): refit the screening's top candidate and the next significant ones; "
                         "all: refit every candidate with its own sensitivities and name by the refits alone "
                         "(a likelihood-ratio test at the screening's Bonferroni level; on the quick study about 1 900 more runs "
                         "and 36 more depositions, about 1 h 15 min more on 2 cores)")
    sp.add_argument("--lab-cv", type=float, default=0.0, metavar="PCT",
                    help="the lab's relative standard error of tau_max [%%] (default 0: the lab values taken as exact)")
    sp.add_argument("--lab-samples", type=float, default=0.0, metavar="N",
                    help="the lab values also scatter like the mean of N simulated samples (one lab test per load on "
                         "a sample like the simulated ones: 1; default 0: only --lab-cv); a test given as n >= 2 repeated "
                         "curves (lab.curves with a replicate column) scatters like the mean of n samples")
    sp.add_argument("-o", "--output", help="directory (default: <study>-diagnosis beside the study file)")
    sp.set_defaults(func=cmd_diagnose)

    sp = study_cmd("export", "the calibrated parameter table with fits against moisture")
    sp.add_argument("--format", choices=FORMATS, default=None,
                    help="csv: the table alone (its fits go to FILE.fits.csv beside -o FILE); json, yaml: table and fits "
                         "(default: the extension of -o FILE, else csv)")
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
    except OSError as exc:
        # a path the system refuses (a name too long, a folder without permission, a full disk) that no
        # check before it caught: one line naming the file, as for any other bad input
        if args.debug:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"calib: error: {where}{exc.strerror or exc}; check the path or the disk", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("calib: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
