"""`calib diagnose`: where the sim-to-real gap lies, which unmodelled effect causes it, how far it shrinks.

    from calib.diagnose import Options, diagnose_study
    result = diagnose_study(study, Options(replicates=4), out_dir)

See :mod:`calib.diagnose.runner` (the stages and their runs),
:mod:`calib.diagnose.stats` (the statistics and their assumptions) and
:mod:`calib.diagnose.library` (the candidate effects).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from calib.diagnose.library import candidate
from calib.diagnose.runner import Diagnoser, Options, check_options
from calib.diagnose.search import PROFILE_GRID, PROFILE_ROUNDS, SPREAD
from calib.diagnose.separate import FACTORS
from calib.diagnose.shift import SHIFT_STEPS

#: at most this many Gauss-Newton steps re-tune the base model before the screening
MAX_CENTER_STEPS = 3


def default_out_dir(study) -> Path:
    """``<study file's folder>/<study file's stem>-diagnosis``."""
    if study.path is not None:
        return Path(study.path).parent / f"{Path(study.path).stem}-diagnosis"
    return Path.cwd() / f"{study.name}-diagnosis"


def _search(d, scr, name: str, strength: float, sets, start, planned):
    """The recalibration of model ``name`` (:mod:`calib.diagnose.search`): a Latin hypercube of SPREAD points and
    ``d.opts.search`` rounds of the tau surrogate on the K samples, told the model's runs so far (``sets``: label,
    parameters by moisture, strength; appended to), a strength effect's shared strength searched with them; then
    every moisture's best point (at the best strength) on the K and the H fresh samples too (label
    "refit:<name>:best"). A strength effect's strength is then profiled: the sensitivities at those points
    (:func:`_sensitivities_at`) relax every point's X2 (search.relaxed), a set at each of PROFILE_GRID strengths
    over the range (search.profile_grid; label "profile:<name>:0:<j>") and up to PROFILE_ROUNDS profile steps
    (search.profile_probes; "profile:<name>:<step>:<j>") give the profile its points, every moisture at its best
    predicted parameters there, and the interval is read from the fitted profile (search.profile_interval).
    Returns the points, the strength and its interval (low, high, whether each end reaches the range's end; None:
    not searched)."""
    import zlib

    from calib.diagnose import analysis, search

    lay, se = scr.data.lay, scr.base.se
    names = [dim.name for dim in d.study.parameters.dimensions]
    seed = d.study.optimizer.seed + zlib.crc32(name.encode())

    def points(more=()):
        data = analysis.collect(d, planned, lay)
        return search.told([(data.values[lbl], p, s) for lbl, p, s in list(sets) + list(more) if lbl in data.values],
                           d.cases, names, lay, se)

    cand = None if name == "base" else candidate(name)
    shared = cand is not None and cand.kind == "strength"
    spreads = search.spread(d.study.parameters, d.cases, start, seed)
    strengths = search.spread_strengths(cand.low, cand.high, seed, len(spreads)) if shared else [strength] * len(spreads)
    for i, (spread, s) in enumerate(zip(spreads, strengths), start=1):
        jobs = d.set_jobs(f"spread:{name}:{i}", spread, cand, s)
        planned += jobs
        d.execute(jobs, f"search {name}: spread point {i}" + (f" (strength {s:.3g} {cand.unit})" if shared else ""))
        sets.append((f"spread:{name}:{i}", spread, s))
    params, s = start, strength
    for r in range(1, d.opts.search + 1):
        if shared:
            params, s = search.propose_shared(d.study.parameters, d.cases, points(), lay, d.study.objective, params,
                                              (cand.low, cand.high), s, r, seed)
        else:
            params = search.propose(d.study.parameters, d.cases, points(), lay, d.study.objective, params, r, seed)
        jobs = d.set_jobs(f"search:{name}:{r}", params, cand, s)
        planned += jobs
        d.execute(jobs, f"search {name} round {r}" + (f" (strength {s:.3g} {cand.unit})" if shared else ""))
        sets.append((f"search:{name}:{r}", params, s))
    interval, told, s = None, points(), strength
    if shared:
        # the strength and the points kept come from the search's sets alone, as for the base model; the profile's
        # own sets (the sensitivities at the best points, the profile steps) only profile the strength
        s, _ = search.shared_strength(told, strength)
        more: list = []
        J = _sensitivities_at(d, name, cand, search.best(d.cases, names, told, start, s), s, more, planned, lay)
        dof = lay.size - len(d.cases) * len(names)

        def profile(t):
            return search.strength_profile(t, search.relaxed(t, lay, se, J))

        for r in range(search.PROFILE_ROUNDS + 1):
            t = points(more)
            probes = (search.profile_grid((cand.low, cand.high)) if r == 0
                      else search.profile_probes(profile(t), (cand.low, cand.high), dof))
            if not probes:
                break
            at = search.propose_at(d.study.parameters, d.cases, t, lay, d.study.objective, params,
                                   (cand.low, cand.high), probes, 1000 + r, seed)
            jobs = []
            for j, (p, ps) in enumerate(zip(at, probes), start=1):
                jobs += d.set_jobs(f"profile:{name}:{r}:{j}", p, cand, ps)
                more.append((f"profile:{name}:{r}:{j}", p, ps))
            planned += jobs
            d.execute(jobs, f"profile {name} step {r} (strength {', '.join(f'{v:.3g}' for v in probes)} {cand.unit})")
        interval = search.profile_interval(profile(points(more)), (cand.low, cand.high), dof, keep=s)
    final = search.best(d.cases, names, told, start, s)
    jobs = d.refit_jobs(name, "best", final, s)
    planned += jobs
    d.execute(jobs, f"refit {name} at its best points")
    return final, s, interval


def _shift(d, scr, name: str, strength: float, sets, params, label: str, planned):
    """The shifted starts of model ``name`` (:mod:`calib.diagnose.shift`), the first from its runs ``label`` at
    ``params``, each next from the runs at the one before: each on the K samples ("shift:<name>:<i>"; appended
    to ``sets``); where one fits best at some moisture content, the kept parameters on the K and the H
    fresh samples ("refit:<name>:shift"). Returns the parameters, the label to read and, per moisture, which
    point was kept (0: ``params``, i: start i; None: no start was proposed)."""
    import zlib

    from calib.diagnose import analysis, shift

    lay = scr.data.lay
    cand = None if name == "base" else candidate(name)
    names = [dim.name for dim in d.study.parameters.dimensions]
    seed = d.study.optimizer.seed + zlib.crc32(name.encode())
    Y = analysis.collect(d, [j for j in planned if j.label == label], lay).values.get(label)
    if Y is None:
        return params, label, None
    tried = [(Y, params)]
    for i in range(1, shift.SHIFT_STEPS + 1):
        start = shift.shifted(d, lay, *tried[-1], seed + i)
        if start is None or any(not shift.moved(d.cases, names, p, start) for _, p in tried):
            break
        jobs = d.set_jobs(f"shift:{name}:{i}", start, cand, strength)
        planned += jobs
        d.execute(jobs, f"shifted start {i} of {name}")
        sets.append((f"shift:{name}:{i}", start, strength))
        Y = analysis.collect(d, jobs, lay).values.get(f"shift:{name}:{i}")
        if Y is None:
            break
        tried.append((Y, start))
    if len(tried) == 1:
        return params, label, None
    kept, took = shift.keep_lowest(d.cases, lay, tried)
    if not any(took):
        return params, label, took
    jobs = d.refit_jobs(name, "shift", kept, strength)
    planned += jobs
    d.execute(jobs, f"refit {name} at its kept points")
    return kept, f"refit:{name}:shift", took


def _separating(d, result, planned) -> list:
    """Where the answer's effect is not told apart from others: each of them at its refitted point at the
    separating loads (:mod:`calib.diagnose.separate`) on the K samples ("separate:<model>"), with every searched
    parameter stepped there and at the lab's loads ("separate-d:<model>:<parameter>", for the parameters'
    share of the difference's variance), and the table of what a further lab test there would tell."""
    import numpy as np

    from calib.diagnose import analysis, separate
    from calib.diagnose import stats as st

    a = result["answer"]
    if not a.get("effect") or not a.get("not_told_apart_from"):
        return []
    pairs = [(a["effect"], r) for r in a["not_told_apart_from"]]
    fits = {f["model"]: f for f in result["refits"]}
    loads = {c.moisture_pct: separate.candidate_loads([p.normal_stress_kpa for p in c.points]) for c in d.cases}
    seeds, _ = d.seeds()
    models = [m for m in dict.fromkeys(m for p in pairs for m in p) if m in fits]
    origins, jobs = {}, []
    for name in models:
        f = fits[name]
        cand = None if name == "base" else candidate(name)
        origins[name] = origin = {c.moisture_pct: f["params"][str(c.moisture_pct)] for c in d.cases}
        for label, params in [(f"separate:{name}", origin)] + d.step_sets(f"separate-d:{name}", origin):
            for case in d.cases:
                every = [p.normal_stress_kpa for p in case.points] + loads[case.moisture_pct]
                jobs += [d.job(label, case, seed, load, params[case.moisture_pct], cand, f["strength"])
                         for seed in seeds for load in every]
    planned += jobs
    d.execute(jobs, f"separating tests ({', '.join(' or '.join(p) for p in pairs)})")
    done = d.results(jobs)
    tau: dict = {}
    for i, j in enumerate(jobs):
        arr = tau.setdefault((j.label, j.case.moisture_pct, j.load_kpa), np.full(len(seeds), np.nan))
        if i in done:
            arr[seeds.index(j.seed)] = analysis.sim_features(d.study, done[i])[st.TAU]
    lay = analysis.layout(d, d.study.fidelity.shear_distance_mm)
    data = analysis.collect(d, jobs, lay)  # the runs at the lab's loads
    names = [dim.name for dim in d.study.parameters.dimensions]

    def at_new(label: str, m: float) -> np.ndarray:
        """tau of set ``label`` at moisture ``m``'s separating loads (loads x K samples)."""
        return np.array([tau[(label, m, load)] for load in loads[m]])

    J, g = {}, {}
    for name in models:
        Jm = analysis.stepped_jacobian(d, data, f"separate:{name}", f"separate-d:{name}", origins[name])
        if Jm is None:
            continue
        J[name] = Jm
        h = analysis._step_sizes(d, origins[name])
        for b, case in enumerate(d.cases):
            m = case.moisture_pct
            gm = st.sensitivities(at_new(f"separate:{name}", m), [at_new(f"separate-d:{name}:{n}", m) for n in names],
                                  list(h[b]))
            g.update({(name, m, load): gm[i] for i, load in enumerate(loads[m])})
    par, shift = {}, {}
    for x, y in pairs:
        if x not in J or y not in J:
            continue
        se = st.common_se(*(analysis.fit_values(fits[n]["in_sample"], "se") for n in (x, y)))
        # each model's step towards its best fit to the lab, on the pair's one yardstick (separate's docstring)
        step = {n: st.linear_step(analysis.fit_values(fits[n]["in_sample"], "tau_kpa") - lay.lab, se, J[n], lay,
                                  *analysis._room(d, origins[n])) for n in (x, y)}
        for b, case in enumerate(d.cases):
            rows = lay.blocks[b]
            rows = rows[np.isfinite(se[rows]) & (se[rows] > 0) & np.all(np.isfinite(J[x][rows]), axis=1)
                        & np.all(np.isfinite(J[y][rows]), axis=1)]
            if rows.size == 0:
                continue
            w, _ = st.whitener(lay, rows, se)
            for load in loads[case.moisture_pct]:
                gx, gy = g.get((x, case.moisture_pct, load)), g.get((y, case.moisture_pct, load))
                if gx is not None and gy is not None and np.all(np.isfinite(gx)) and np.all(np.isfinite(gy)):
                    key = (x, y, case.moisture_pct, load)
                    par[key] = separate.parameter_variance(w(J[x][rows]), gx, w(J[y][rows]), gy)
                    shift[key] = (separate.best_fit_shift(gx, step[x][b]), separate.best_fit_shift(gy, step[y][b]))
    sep_tau = {(lbl.split(":", 1)[1], m, load): v for (lbl, m, load), v in tau.items() if lbl.startswith("separate:")}
    return separate.table(pairs, sep_tau, loads, d.opts.lab_cv_pct, par, shift)


def _sensitivities_at(d, name: str, cand, origin, strength: float, sets, planned, lay):
    """J (points x searched parameters) of model ``name`` at ``origin`` (parameters by moisture) and ``strength``:
    its runs there ("at:<name>", the same runs as the search's point) and each searched parameter stepped from it
    ("ds:<name>:<parameter>", appended to ``sets`` as label, parameters, strength), on the K samples; 0 where a
    run is missing."""
    import numpy as np

    from calib.diagnose import analysis

    jobs = d.set_jobs(f"at:{name}", origin, cand, strength)
    for label, q in d.step_sets(f"ds:{name}", origin):
        jobs += d.set_jobs(label, q, cand, strength)
        sets.append((label, q, strength))
    planned += jobs
    d.execute(jobs, f"search {name}: sensitivities at its best points (strength {strength:.3g} {cand.unit})")
    J = analysis.stepped_jacobian(d, analysis.collect(d, planned, lay), f"at:{name}", f"ds:{name}", origin)
    return np.zeros((lay.size, len(d.study.parameters.dimensions))) if J is None else np.where(np.isfinite(J), J, 0.0)


def diagnose_study(study, opts: Options, out_dir: Path | None = None, *, executor=None,
                   say: Callable[[str], None] = print) -> dict[str, Any]:
    """Run what the diagnosis still needs, analyse it, write diagnosis.json and the plots; return the result."""
    from calib.diagnose import analysis, output, stats
    from calib.errors import CalibError, StudyError
    from calib.store import TrialStore

    out = Path(out_dir) if out_dir is not None else default_out_dir(study)
    if out.exists() and not out.is_dir():
        raise StudyError(f"-o {out}: is a file; name a folder")
    if not out.exists() and not out.parent.is_dir():
        raise StudyError(f"-o {out}: its parent folder {out.parent} does not exist; create it or name another")
    store = TrialStore(study.storage_url, create=False)
    own = False
    try:
        d = Diagnoser(study, store, None, opts, on_progress=say)
        plan = d.sensitivity_jobs()
        todo, deposits = d.missing(plan)
        k, h = opts.replicates, opts.fresh
        loads = sum(len(c.points) for c in d.cases)
        per_set = k * loads
        ndim = len(study.parameters.dimensions)
        every = opts.refit == "all"  # every candidate refitted with its own sensitivities
        top = len(d.candidates) if every else min(opts.top, len(d.candidates))
        searched = ((opts.search + SPREAD + ndim + PROFILE_GRID + 2 * PROFILE_ROUNDS) * per_set + (k + h) * loads) if opts.search else 0  # per model, at most
        shifted = (SHIFT_STEPS * k + h) * loads if opts.shift else 0  # per model, at most
        per_model = opts.budget * (k + h) * loads + shifted + searched  # a refitted model's runs, at most
        refit_runs = ((1 + top) * per_model + top * ndim * per_set) if opts.budget else 0  # at most
        say(f"diagnosis of '{study.name}': {len(d.cases)} moisture contents, {k} samples (+{h} fresh for the refits), "
            f"{len(d.candidates)} effects ({', '.join(c.name for c in d.candidates)})")
        say(f"  runs: sensitivities {len(plan)} ({len(plan) - len(todo)} stored; {deposits} depositions), re-tuning up to "
            f"{MAX_CENTER_STEPS * per_set}, screening {len(d.candidates) * per_set}, refits up to {refit_runs} (with each candidate's own sensitivities"
            + ("" if every or not opts.budget else
               f"; {per_model + ndim * per_set} more for each near twin of a significant candidate")
            + "); "
            f"{per_set} runs a set (a finished run is never redone)"
            + (f"; where the answer's effect is not told apart from another, separating tests up to "
               f"{top * (1 + ndim) * k * (len(FACTORS) * len(d.cases) + loads)}" if opts.separate and opts.budget else ""))
        if d.skipped:
            say(f"  left out (calibration not finished): {', '.join(f'{m:g} %' for m in d.skipped)}")
        if executor is None:
            from calib.executors import make_executor

            spec = study.executor
            executor = make_executor(spec.kind, workers=spec.workers, address=spec.address)
            own = True
        d.executor = executor
        d.execute(plan, "sensitivities")
        planned = list(plan)
        data, J = analysis.sensitivities(d, planned)
        if "base" in data.values and stats.without_scatter(data.values["base"], data.lay):
            raise CalibError(f"diagnosis: the {k} samples gave the same tau_max at every load (no scatter between "
                             f"samples), so a gap cannot be told from noise; the backend's samples must differ by seed, "
                             f"or give the lab's own scatter with --lab-cv PCT")
        center, center_params = "base", {c.moisture_pct: d.params(c) for c in d.cases}
        current = analysis.deviance_of(data, center)
        centers = []  # every re-tuning step's set (label, parameters by moisture), kept or not
        for i in range(1, MAX_CENTER_STEPS + 1):
            nxt = analysis.center_step(d, data, J, center, center_params)
            jobs = d.set_jobs(f"center:{i}", nxt)
            planned += jobs
            d.execute(jobs, f"re-tuning step {i}")
            centers.append((f"center:{i}", nxt))
            data, _ = analysis.sensitivities(d, planned)
            dev = analysis.deviance_of(data, f"center:{i}")
            say(f"  re-tuning step {i}: deviance {current:.1f} -> {dev:.1f}" + ("" if dev < current else " (not kept)"))
            if not dev < current:
                break
            center, center_params, current = f"center:{i}", nxt, dev
        probes = d.probe_jobs(center_params)
        planned += probes
        d.execute(probes, "screening")
        scr = analysis.screen(d, planned, center, center_params)
        models = ["base"]
        ranks = scr.rankings
        twins: list[str] = []
        if ranks and opts.budget > 0:
            # every candidate in the screening's order, or the top one and the next significant ones up to opts.top,
            # and the significant ones' near twins (analysis.near_twins: the screening cannot tell them apart)
            models += [r.name for r in ranks] if every else (
                [ranks[0].name] + [r.name for r in ranks[1:opts.top] if r.profile.p_value < scr.threshold_p])
            if not every:
                twins = analysis.near_twins(scr, [r.name for r in ranks if r.name in models
                                                  and r.profile.p_value < scr.threshold_p])
                models += twins
        refits = []
        if opts.budget > 0:
            for name in models:
                rank = next((r for r in ranks if r.name == name), None)
                strength = 0.0 if rank is None else analysis.refit_strength(rank)
                J = scr.J
                # the runs this model has made on the K samples so far (label, parameters by moisture, strength): the
                # search's first points
                probe = 0.0 if name == "base" else candidate(name).probe
                if name == "base":
                    sets = [(lbl, p, 0.0) for lbl, p in [("base", {c.moisture_pct: d.params(c) for c in d.cases})]
                            + d.step_sets("d") + centers]
                else:
                    sets = [(f"probe:{name}", center_params, probe)]
                # the candidate's own sensitivities where its refit can name it (a significant candidate)
                if rank is not None and (every or rank.profile.p_value < scr.threshold_p or name in twins):
                    jobs = d.candidate_sensitivity_jobs(name, center_params)
                    planned += jobs
                    d.execute(jobs, f"sensitivities with {name}")
                    J = analysis.candidate_jacobian(d, scr, name, strength, planned)
                    sets += [(lbl, p, probe) for lbl, p in d.step_sets(f"dc:{name}", center_params)]
                params = analysis.refit_point(d, scr, name, strength, J)
                previous = center_params
                for step in range(1, opts.budget + 1):
                    jobs = d.refit_jobs(name, step, params, strength)
                    planned += jobs
                    d.execute(jobs, f"refit {name} step {step}")
                    sets.append((f"refit:{name}:{step}", params, strength))
                    if step < opts.budget:
                        nxt, J = analysis.next_point(d, scr, name, step, params, strength, planned, J, previous)
                        previous, params = params, nxt
                label, interval, took = f"refit:{name}:{opts.budget}", None, None
                if opts.shift:
                    params, label, took = _shift(d, scr, name, strength, sets, params, label, planned)
                if opts.search > 0:
                    params, strength, interval = _search(d, scr, name, strength, sets, params, planned)
                    label = f"refit:{name}:best"
                refits.append(analysis.refit_summary(d, scr, name, strength, params, opts.budget, planned, label,
                                                     strength_interval=interval))
                if took is not None:  # per moisture content: which point was kept (0: the refit step's, i: shifted start i)
                    refits[-1]["shifted"] = {f"{c.moisture_pct:g}": t for c, t in zip(d.cases, took)}
        result = analysis.summarise(d, scr, refits, planned)
        if opts.separate:
            result["separating_tests"] = _separating(d, result, planned)
        result["failed_runs"] = len(d.failures())
        out.mkdir(exist_ok=True)
        output.write_json(result, out / "diagnosis.json")
        result["files"] = [str(out / "diagnosis.json")] + [str(p) for p in output.plots(result, out)]
        return result
    finally:
        if own and executor is not None:
            executor.close()
        store.close()


__all__ = ["Diagnoser", "Options", "check_options", "default_out_dir", "diagnose_study"]
