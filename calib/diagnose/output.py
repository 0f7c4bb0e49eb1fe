"""What `calib diagnose` prints and writes: the ranked table, diagnosis.json and the plots."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from calib.diagnose.search import CHI2_95
from calib.diagnose.separate import lines as separating


def _f(x: float | None, fmt: str = ".2f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def _profiled(si, to_end) -> str:
    """The searched strength's profiled interval; an end that reaches the effect's range's end says so."""
    ends = [f"{v:.3g}" + (" (the range's end)" if e else "") for v, e in zip(si, to_end or (False, False))]
    return f"strengths within {CHI2_95:.2f} of its profiled X2: {ends[0]} to {ends[1]}"


def table(result: dict[str, Any]) -> list[str]:
    """The printed answer: the gap, the ranking, the refits."""
    g = result["gap"]
    lines = [f"gap at the calibrated parameters: X2 = {g['chi2']:.1f} on {g['dof']} degrees of freedom "
             f"(p = {_f(g['p'], '.2g')}): {'beyond noise' if g['beyond_noise'] else 'within the noise'}"]
    taus = [p for p in g["points"] if p["feature"] == "tau_kpa"]
    gaps = [p for p in g["points"] if p["verdict"] == "gap"]
    lines.append(f"  points beyond 1.96 standard errors: {len(gaps)} of {len(g['points'])}"
                 + (": " + ", ".join(f"{p['moisture_pct']:g} % / {p['normal_stress_kpa']:g} kPa {p['feature']} "
                                     f"({p['z']:+.1f} se)" for p in gaps[:8]) if gaps else ""))
    bf = g.get("base_fit") or {}
    if bf.get("mean_error_pct") is not None:
        lines.append(f"  tau error at the calibrated parameters on the diagnosis samples: {bf['mean_error_pct']:.2f} % "
                     f"+- {_f(bf['mean_error_se_pct'])} (mean over {len(taus)} points)")
    for e in g["envelope"]:
        if "phi_sim_deg" in e:
            lines.append(f"  x = {e['moisture_pct']:5.1f} %: phi {e['phi_sim_deg']:.1f} +- {_f(e['phi_se_deg'], '.1f')} deg "
                         f"(lab {e['phi_lab_deg']:.1f}), c {e['c_sim_kpa']:.2f} +- {_f(e['c_se_kpa'])} kPa (lab {e['c_lab_kpa']:.2f})")
    for k, t in g["trends"].items():
        if t["slope"] is not None:
            lines.append(f"  trend {k}: {t['slope']:+.3g} +- {t['se']:.2g} (p = {t['p']:.2g})")
    lines.append("ranking (score statistic beyond re-tuning sigma_coh and eta, chi-square 1 without the effect; "
                 "* significant: p below the Bonferroni threshold):")
    det = result.get("detectability") or {}
    lines.append(f"  {'effect':28s} {'score':>7s} {'p':>9s} {'strength':>9s} {'95 % interval':>20s} "
                 f"{'detectable':>10s}  most alike (cosine)")
    for r in result["ranking"]:
        lo, hi = r["interval"]
        mark = " *" if r["significant"] else " "
        alike = r.get("most_alike")
        lines.append(f"  {r['effect']:28s} {r['score_stat']:7.2f} {r['p']:9.2g} {r['strength']:9.3g} "
                     f"{'[' + format(lo, '.3g') + ', ' + format(hi, '.3g') + ']':>20s} "
                     f"{_f(r.get('detectable_strength'), '.3g'):>10s} {r['unit']:6s}{mark} "
                     + ("" if alike is None else f"{alike['effect']} ({alike['cosine']:+.2f})"))
    if det:
        lines.append(f"  detectable: the smallest |strength| the screening finds with probability {det['power']:.0%} at "
                     f"p < {det['alpha']:.2g} (from one probe's signature beyond re-tuning against the scatter); "
                     f"most alike: the effect whose signature beyond re-tuning is closest (cosine near +-1: the "
                     f"screening cannot tell them apart)")
    for f in result["refits"]:
        ins, fr, lo = f["in_sample"] or {}, f["fresh"] or {}, f["leave_one_load_out"]
        si = f.get("strength_interval")
        lines.append(f"refit {f['model']} (strength {f['strength']:.3g}"
                     + ("" if si is None else ", searched; " + _profiled(si, f.get("strength_interval_to_range_end")))
                     + f"): in sample {_f(ins.get('mean_error_pct'))} % "
                     f"(X2 {_f(ins.get('chi2'), '.1f')}), fresh samples {_f(fr.get('mean_error_pct'))} % "
                     f"+- {_f(fr.get('mean_error_se_pct'))}, leave one load out {_f(lo.get('mean_abs_error_pct'))} %"
                     + ("" if f.get("chi2_gain") is None else
                        f"; X2 lower than the base model's refit by {f['chi2_gain']:.1f} in sample, "
                        f"{_f(f.get('fresh_chi2_gain'), '.1f')} on the fresh samples"))
    a = result["answer"]
    named = "no effect named" if not a["effect"] else (
        f"effect {a['effect']}" + ("" if a.get("confirmed") else " (screening only, not confirmed by a refit)")
        + (f" or {' or '.join(a['not_told_apart_from'])} (not told apart)" if a.get("not_told_apart_from") else ""))
    lines.append(f"answer: {named}. {a['why']}")
    lines += separating(result)
    return lines


def write_json(result: dict[str, Any], path: Path) -> None:
    def clean(o):
        if isinstance(o, float):
            return o if math.isfinite(o) else None
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, (np.floating, np.integer)):
            return clean(o.item())
        if isinstance(o, np.bool_):
            return bool(o)
        return o

    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(clean(result), indent=1, ensure_ascii=False), encoding="utf-8")
    tmp.replace(path)


def plots(result: dict[str, Any], out: Path) -> list[Path]:
    """residuals.png, envelopes.png and signatures.png in ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    pts = [p for p in result["gap"]["points"] if p["feature"] == "tau_kpa"]
    ms = sorted({p["moisture_pct"] for p in pts})
    n = len(ms)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    refit = {f["model"]: f for f in result["refits"]}
    top = result["answer"]["effect"] or (result["ranking"][0]["effect"] if result["ranking"] else None)
    index = {(p["moisture_pct"], p["normal_stress_kpa"], p["feature"]): i for i, p in enumerate(result["gap"]["points"])}

    def tau_of(f, mp, m):
        return [f["in_sample"]["tau_kpa"][index[(m, p["normal_stress_kpa"], "tau_kpa")]] for p in mp]

    def residual_panel(ax, m, mp, x):
        r = [100 * (p["residual"] or np.nan) / p["lab"] for p in mp]
        band = [196 * (p["se"] or np.nan) / p["lab"] for p in mp]
        ax.fill_between(x, [-b for b in band], band, color="0.85", label="1.96 se")
        ax.plot(x, r, "o-", label="re-tuned base model")
        f = refit.get(top)
        if f and f["in_sample"]:
            ax.plot(x, [100 * ((v if v is not None else np.nan) - p["lab"]) / p["lab"] for v, p in zip(tau_of(f, mp, m), mp)],
                    "^-", label=f"refit with {top}")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel("tau sim - lab [% of lab]")

    def envelope_panel(ax, m, mp, x):
        ax.plot(x, [p["lab"] for p in mp], "ko", label="lab")
        ax.errorbar(x, [p["sim"] or np.nan for p in mp], yerr=[1.96 * (p["se"] or 0) for p in mp], fmt="o-",
                    label="re-tuned base model")
        f = refit.get(top)
        if f and f["in_sample"]:
            ax.plot(x, [v if v is not None else np.nan for v in tau_of(f, mp, m)], "^-", label=f"with {top}")
        ax.set_ylabel("tau max [kPa]")

    for name, panel in (("residuals.png", residual_panel), ("envelopes.png", envelope_panel)):
        fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
        for ax, m in zip(axes.flat, ms):
            mp = [p for p in pts if p["moisture_pct"] == m]
            panel(ax, m, mp, [p["normal_stress_kpa"] for p in mp])
            ax.set_title(f"x = {m:g} %")
            ax.set_xlabel("normal stress [kPa]")
        for ax in list(axes.flat)[n:]:
            ax.axis("off")
        axes.flat[0].legend(fontsize=7)
        fig.tight_layout()
        written.append(out / name)
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(max(6, 0.35 * len(pts)), 3.5))
    k = np.arange(len(pts))
    res = [100 * (p["residual"] or np.nan) / p["lab"] for p in pts]
    ax.bar(k, res, color="0.7", label="gap (re-tuned base model)")
    for r in result["ranking"][:3]:
        sig = [r["signature"][index[(p["moisture_pct"], p["normal_stress_kpa"], "tau_kpa")]] for p in pts]
        ax.plot(k, [-100 * (v if v is not None else np.nan) * r["strength"] / p["lab"] for v, p in zip(sig, pts)], "o-",
                label=f"- {r['effect']} x {r['strength']:.3g}")
    ax.set_xticks(k)
    ax.set_xticklabels([f"{p['moisture_pct']:g}/{p['normal_stress_kpa']:g}" for p in pts], rotation=90, fontsize=6)
    ax.set_ylabel("% of lab tau")
    ax.set_title("gap and effect signatures (moisture % / kPa), before re-tuning")
    ax.legend(fontsize=7)
    fig.tight_layout()
    written.append(out / "signatures.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)
    return written


__all__ = ["plots", "table", "write_json"]
