"""Summaries of a sweep (``summary.json``, ``summary.md``) and the reproduction-study table.

Gaps are relative differences of the SOC-corrected cost (``cost_corrected_cny``, the objective
DP minimizes; docs/model.md section 14) in percent: ``gap_dp_pct = (cost - DP) / DP * 100``, likewise
``gap_cdcs_pct`` against the rule-based CD-CS baseline (negative: cheaper than CD-CS). A run
``comparable_with_dp`` met the demand and kept SOC in DP's window (report.compare.comparable); a
seed ``beats_cdcs`` when it is cheaper than CD-CS with the demand met.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

COST_KEY = "cost_corrected_cny"
"""The cost every gap of a sweep is computed on (DP's objective: no strategy can beat DP on it)."""


def write_json(path: Path, obj):
    """Strict JSON (no NaN), written atomically."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n")
    tmp.replace(path)


def trial_dir(out: Path, variant: str, seed: int) -> Path:
    return out / "trials" / variant / f"seed_{seed}"


def trial_line(rec: dict) -> str:
    """One progress line: variant, seed, node, wall time, evaluation costs."""
    head = f"{rec['variant']} seed {rec['seed']} on {rec['node']}"
    if rec.get("interrupted"):
        return f"{head}: interrupted after chunk {rec['chunks']}"
    if "error" in rec:
        return f"{head}: FAILED ({rec['error']}); run again with --resume"
    costs = ", ".join(f"{k} {e[COST_KEY]:.2f}" for k, e in rec["eval"].items())
    return f"{head}: {rec['wall_s']:.0f} s, corrected cost {costs} CNY"


def _with_gaps(rec: dict, base: dict) -> dict:
    from .report.compare import comparable

    ev = {}
    for key, e in rec["eval"].items():
        dp, cd = base[key]["dp"], base[key]["cdcs"]
        c = e[COST_KEY]
        ev[key] = dict(e, gap_dp_pct=(c - dp) / dp * 100, gap_cdcs_pct=(c - cd) / cd * 100,
                       comparable_with_dp=comparable(e),
                       beats_cdcs=bool(c < cd and e["shortfall_s"] == 0))
    return dict(rec, eval=ev)


def collect(spec, out: Path, base: dict) -> list[dict]:
    """The records of every finished trial (spec order), with their gaps."""
    recs = []
    for v, s in spec.trials():
        f = trial_dir(out, v.name, s) / "trial.json"
        if f.is_file():
            recs.append(_with_gaps(json.loads(f.read_text()), base))
    return recs


def _ms(vals, fmt: str = ".2f") -> str:
    a = np.asarray(vals, float)
    return f"{a.mean():{fmt}} +- {a.std():{fmt}}" if a.size else "n/a"


def stats(recs: list[dict], variant: str, case: str) -> dict:
    """Mean and std over the variant's finished seeds on one case; seeds beating CD-CS."""
    rs = [r for r in recs if r["variant"] == variant]
    e = [r["eval"][case] for r in rs]
    return dict(n=len(rs), cost=[x[COST_KEY] for x in e], gap_dp=[x["gap_dp_pct"] for x in e],
                gap_cdcs=[x["gap_cdcs_pct"] for x in e],
                n_comparable=sum(x["comparable_with_dp"] for x in e),
                beats=[r["seed"] for r in rs if r["eval"][case]["beats_cdcs"]])


def summary_md(spec, recs: list[dict], base: dict) -> str:
    lines = [f"# Sweep {spec.name}", ""]
    if spec.description:
        lines += [spec.description, ""]
    lines += [f"{len(recs)} of {len(spec.trials())} trials finished; seeds {list(spec.seeds)}; "
              "each trial's best checkpoint (selected on its training cycle), evaluated "
              "deterministically. Mean +- std over seeds.", ""]
    for key, *_ in spec.cases():
        dp, cd = base[key]["dp"], base[key]["cdcs"]
        lines += [f"## {key}: DP {dp:.2f} CNY, CD-CS {cd:.2f} CNY (corrected cost)", "",
                  "| variant | seeds done | corrected cost CNY | gap to DP % | gap to CD-CS % | "
                  "seeds cheaper than CD-CS | comparable with DP |", "|---|---|---|---|---|---|---|"]
        for v in spec.variants:
            s = stats(recs, v.name, key)
            beats = ", ".join(map(str, s["beats"])) or "none"
            lines.append(f"| {v.name} | {s['n']} | {_ms(s['cost'])} | {_ms(s['gap_dp'], '.1f')} "
                         f"| {_ms(s['gap_cdcs'], '.1f')} | {beats if s['n'] else 'n/a'} "
                         f"| {s['n_comparable']} of {s['n']} |")
        lines.append("")
    lines += ["Comparable with DP: demand met and SOC kept in DP's window; the other runs solve an "
              "easier problem (their gaps can be negative). Cheaper than CD-CS counts only runs "
              "that met the demand.", ""]
    return "\n".join(lines)


def write_summary(spec, out: Path, base: dict) -> dict:
    """Write summary.json (one record per finished trial) and summary.md; return the former."""
    recs = collect(spec, out, base)
    doc = dict(spec=spec.name, n_trials=len(spec.trials()), n_finished=len(recs),
               baselines={k: dict(dp_cost_corrected_cny=b["dp"], cdcs_cost_corrected_cny=b["cdcs"])
                          for k, b in base.items()},
               trials=recs)
    write_json(out / "summary.json", doc)
    tmp = out / "summary.md.tmp"
    tmp.write_text(summary_md(spec, recs, base) + "\n")
    tmp.replace(out / "summary.md")
    return doc


# --------------------------------------------------------------------------- reproduction table


def _changes(v) -> str:
    if not v.changes:
        return "(as [sweep])" if v.extends is None else "(same as " + v.extends + ")"
    return ", ".join(f"{k} = {val!r}" for k, val in v.changes.items())


def reproduction_md(spec, recs: list[dict], base: dict) -> str:
    """One row per variant on the first evaluation cycle: cost and gap to DP (mean +- std) at
    each SOC0, seeds cheaper than CD-CS at every SOC0, and what the row's change bought: the
    change of the mean gap to DP against the variant it extends, else the row above [percentage
    points; negative: closer to DP]."""
    cycle, rep = spec.eval_cycles[0]
    keys = [k for k, c, r, _ in spec.cases() if (c, r) == (cycle, rep)]
    socs = [k.split("@")[1] for k in keys]
    head = ["variant", "change (on top of the row it extends)"]
    for s in socs:
        head += [f"corrected cost SOC0 {s} CNY", f"gap to DP SOC0 {s} %"]
    head += [f"seeds cheaper than CD-CS at every SOC0 (of {len(spec.seeds)})",
             "what this change bought: mean gap change, pp (" + " / ".join(socs) + ")"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    seen: dict = {}
    last = None
    for v in spec.variants:
        st = [stats(recs, v.name, k) for k in keys]
        cells = [v.name, _changes(v)]
        for s in st:
            mark = " †" if s["n_comparable"] < s["n"] else ""
            cells += [_ms(s["cost"]), _ms(s["gap_dp"], ".1f") + mark]
        n = st[0]["n"]
        both = set.intersection(*(set(s["beats"]) for s in st)) if n else set()
        cells.append(f"{len(both)} of {n}" if n else "n/a")
        means = [float(np.mean(s["gap_dp"])) if s["n"] else None for s in st]
        ref = seen.get(v.extends or last)
        cells.append(" / ".join(f"{m - r:+.1f}" for m, r in zip(means, ref))
                     if ref and None not in means and None not in ref else "")
        seen[v.name], last = means, v.name
        lines.append("| " + " | ".join(cells) + " |")
    dp = ", ".join(f"{k} DP {base[k]['dp']:.2f} / CD-CS {base[k]['cdcs']:.2f}" for k in keys)
    return "\n".join(lines) + (f"\n\nBaselines (CNY): {dp}. †: a seed missed the demand or "
                                "left DP's SOC window (not comparable with DP).\n")
