"""The text of ``phev-ems compare``'s report.md: what was run, the tables, figures, discussion."""

from __future__ import annotations

from ..defaults import EVAL_SOC0
from . import paper
from .tables import gap, stat


def _what_was_run(meta: dict, summary: dict) -> list[str]:
    t, dp, e = meta["training"], meta["dp"], meta["ecms"]
    et = meta["ecms_trip"]
    trained = (f"trained policies from the run folder {t['policy']}" if "policy" in t else
               f"{t['steps']} training steps each on {t['repeat']}x{t['cycle']} with SOC0 ~ "
               f"U({t['soc0_low']}, {t['soc0_high']})"
               + (f", trips ending at one of {t['trip_ends']} points spaced evenly over the "
                  "cycle" if t.get("trip_ends", 1) > 1 else "")
               + (f", each episode starting at a step drawn from the first "
                  f"{t['trip_start_max']:.0%} of the "
                  + ("part before its end" if t.get("trip_ends", 1) > 1 else "cycle")
                  + " (trips of varying length)" if t.get("trip_start_max") else "")
               + ("; its reward shaped with DP's cost-to-go of the training trips (minus DP's "
                  "advantage of the action, docs/pdqn_td3.md): the policy's inputs stay causal "
                  "and no evaluation cycle is solved for it" if t.get("shaping") == "dp" else "")
               + (f"; a running engine less than {t['charge_band']:g} of SOC above the charge "
                  "reserve (the usable floor, without one) keeps charging at its most efficient "
                  "series power (the charging hysteresis, in the training and in the policy)"
                  if t.get("charge_band") else "")
               + (f"; a charge reserve of {t['reserve_soc']:g} of SOC above the usable floor "
                  "(below it, traction that draws on the battery is covered by the engine)"
                  if t.get("reserve_soc") else "; no charge reserve above the usable floor "
                  "(the common step's projection alone keeps the car on the trace there)"
                  if "reserve_soc" in t else "")
               + (f", and one of {t['burst_reserve_soc']:g} once the trip has asked for a burst "
                  "(a wheel power above 80 % of the generator's full power) to its end"
                  if t.get("burst_reserve_soc") else "")
               + ("; the discrete action chosen by the mean of the twin critics (Q_1 alone in "
                  "the paper)" if t.get("policy_critic") == "mean" else ""))
    return [
        "## What was run", "",
        f"* phev-ems {meta['version']}, Python {meta['python']} on {meta['machine']} "
        f"({meta['cpu_vector_isa']}), JAX {meta['jax']}"
        + (f", XLA_FLAGS `{meta['xla_flags']}`" if meta["xla_flags"] else "") + "; vehicle: "
        f"{meta['vehicle']} (docs/model.md), {meta['start_fuel_g']:g} g of fuel per engine start, "
        f"energy left above the usable floor worth {meta['end_soc_worth_cny_per_kwh']:g} CNY/kWh "
        "in the corrected cost.",
        f"* Cycles: {', '.join(summary)}; SOC0 {', '.join(str(s) for s in EVAL_SOC0)}.",
        f"* PDQN-TD3: seeds {meta['seeds']}, {trained}; per seed the checkpoint with the best "
        "deterministic evaluation on the training cycle (3xWLTC at SOC0 0.8 and 0.3), evaluated "
        "deterministically, no retraining on NEDC / CLTC.",
        f"* ECMS (causal baseline, not in the paper): equivalence factor {e['lambda0']:.1f} at SOC "
        f"{e['soc_target']:g} with a linear SOC feedback of {e['k_soc']:g} per unit SOC; per step "
        f"the least equivalent cost over DP's control grid ({2 * e['torque_points']} controls), a "
        "start paid when a control starts the engine, a started engine kept on >= "
        f"{e.get('min_on_s', 0.0):g} s; docs/model.md \"ECMS baseline\".",
        f"* ECMS-trip (the trip-aware agent's causal rival): the same controls, with a SOC "
        f"reference falling linearly with the distance driven from SOC0 to {et['soc_end']:g} at "
        f"the trip's end, equivalence factor {et['lambda0']:.1f} on it with a feedback of "
        f"{et['k_soc']:g} per unit SOC below it, and a started engine kept on >= "
        f"{et['min_on_s']:g} s; it knows the trip's distance, never the speed trace.",
        f"* DP: {dp['soc_points']} SOC x {dp['torque_points']} torque x 2 clutch controls x 2 "
        f"engine states, SOC in [{dp['soc_low']:g}, {dp['soc_high']:g}] (the window the battery "
        f"holds for every strategy), terminal {dp['terminal']}, objective {dp['objective']}.",
        f"* Total wall time {meta['timings']['total_s']:.0f} s.", ""]


def make_report(meta: dict, tables: str, fig: dict, summary: dict) -> str:
    head = []
    if meta["quick"]:
        head.append("**QUICK RUN: tiny training and DP budgets (a pipeline test); the numbers "
                    "below are not results.**\n")
    head += ["# phev-ems: energy management of a DM-i PHEV, DP vs PDQN-TD3 vs CD-CS vs ECMS vs ECMS-trip", ""]
    head += _what_was_run(meta, summary)
    head += ["## Results", "", tables, "", "## Figures", "",
             f"![training return]({fig['return']})", "", f"![cycles]({fig['cycles']})", ""]
    for s in EVAL_SOC0:
        head += [f"![SOC {s}]({fig[f'soc_{s}']})", "", f"![gap {s}]({fig[f'gap_{s}']})", "",
                 f"![engine {s}]({fig[f'engine_{s}']})", "", f"![motor {s}]({fig[f'motor_{s}']})",
                 ""]
    head += ["## Discussion", ""] + discussion(summary)
    return "\n".join(head)


def discussion(summary: dict) -> list[str]:
    wl = next(iter(summary))
    out = []
    for s in EVAL_SOC0:
        row = summary[wl][str(s)]
        key = "cost_corrected_cny"
        dp, cd, ec = row["dp"][key], row["cdcs"][key], row["ecms"][key]
        et = row["ecms-trip"][key]
        pq, _ = stat(row, "pdqn-td3", key)
        ranked = sorted([("DP", dp), ("PDQN-TD3", pq), ("CD-CS", cd), ("ECMS", ec),
                         ("ECMS-trip", et)],
                        key=lambda x: x[1])
        clutch = (row["cdcs"]["clutch_engaged_pct"], stat(row, "pdqn-td3",
                                                          "clutch_engaged_pct")[0],
                  row["dp"]["clutch_engaged_pct"])
        out.append(
            f"* {wl}, SOC0 {s} (corrected costs): " + " < ".join(n for n, _ in ranked)
            + f". PDQN-TD3 is {gap(pq, dp):.1f} % above DP (paper "
            f"{paper.TABLE3[s]['pdqn-td3'][2]} %), CD-CS {gap(cd, dp):.1f} % (paper "
            f"{paper.TABLE3[s]['cdcs'][2]} %), ECMS {gap(ec, dp):.1f} %, ECMS-trip "
            f"{gap(et, dp):.1f} % (neither in the paper). "
            f"Clutch engaged: CD-CS {clutch[0]:.1f} %, PDQN-TD3 {clutch[1]:.1f} %, DP "
            f"{clutch[2]:.1f} %.")
    out += ["", "**The absolute difference to the paper.** Our costs are about 30 % below the "
            "paper's, and the difference is close to a constant per hour of driving on every case "
            "(the calibration table: CNY/h of DP on the paper's problem), not per km or per kWh "
            "at the wheel: the signature of a time-proportional term in the paper's model, such "
            "as idle-level fuel while the engine is \"off\" or ~2.3 kW more auxiliaries. The "
            "calibrated vehicle `byd_dmi_paper_calibrated` (aux_power_w = 2600, no start cost) "
            "puts our DP next to the paper's DP in CNY and litres, so a reader can compare CNY "
            "too; the ranking and gaps above are on the built-in vehicle."]
    return out
