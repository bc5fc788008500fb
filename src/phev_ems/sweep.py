"""``phev-ems sweep SPEC.toml``: train config variants x seeds in parallel, evaluate, summarize.

Spec (TOML)::

    [sweep]
    seeds = [0, 1, 2]                    # required
    eval = ["3xwltc", "5xnedc"]          # evaluation cycles, REPEATxNAME (default: training cycle)
    eval_soc0 = [0.8, 0.3]               # evaluation SOC0s (default 0.8, 0.3)
    algo = "pdqn-td3"                    # any training-config field: the base of every variant
    cycle = "wltc"
    repeat = 3
    steps = 172_800                      # alias of total_steps
    # optional: vehicle = "car.toml" (relative to the spec), dp_soc_points, dp_torque_points

    [[variant]]
    name = "paper"                       # required, unique; a folder name
    gamma = 0.99                         # any training-config field, top-level or nested
    [[variant]]
    name = "noise"
    extends = "paper"                    # optional: start from an earlier variant's settings
    exploration_noise = 0.1

Every (variant, seed) is a trial. Output folder::

    spec.json                        the resolved spec (a resumed sweep must match it)
    dp.json                          DP and CD-CS cost per evaluation case, computed once
    trials/<variant>/seed_<s>/       the training run (rl.train.train_seed) and trial.json
    summary.json, summary.md         one record per finished trial; mean +- std per variant
"""

from __future__ import annotations

import json
import re
import time
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

from .errors import InputError
from .overrides import apply_overrides, as_flat_dict, get_value
from .sweep_report import COST_KEY, trial_dir, write_json

SWEEP_KEYS = ("seeds", "eval", "eval_soc0", "vehicle", "dp_soc_points", "dp_torque_points",
              "description")
"""Keys of the [sweep] table that are not training-config fields."""
VARIANT_KEYS = ("name", "extends", "description")
ALIASES = {"steps": "total_steps"}
EVAL_KEYS = ("cost_cny", "cost_corrected_cny", "fuel_l", "electricity_kwh", "soc_end", "soc_min",
             "shortfall_s", "clutch_engaged_pct")
"""Summary keys kept per evaluation run (those the simulator reports); gaps use
cost_corrected_cny (sweep_report.COST_KEY)."""
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")
_CASE = re.compile(r"^(?:(\d+)x)?(.+)$")


@dataclass(frozen=True)
class Variant:
    name: str
    changes: dict
    """The keys this variant sets itself, as written (the rest comes from `extends` / [sweep])."""
    config: object
    """The training config (rl.pdqn_td3.Config) of the variant; each trial sets its seed."""
    extends: str | None = None


@dataclass(frozen=True)
class Spec:
    name: str
    variants: tuple
    seeds: tuple
    eval_cycles: tuple
    """((cycle name, repeat), ...)"""
    eval_soc0: tuple
    vehicle: str | None = None
    dp: tuple = ()
    """DPConfig overrides as ((key, value), ...)."""
    description: str = ""

    def trials(self) -> list:
        return [(v, s) for v in self.variants for s in self.seeds]

    def cases(self) -> list:
        """[(key, cycle, repeat, soc0)], key like '3xwltc@0.8'."""
        return [(case_key(c, r, s), c, r, s) for c, r in self.eval_cycles for s in self.eval_soc0]

    def as_dict(self) -> dict:
        return dict(name=self.name, description=self.description, seeds=list(self.seeds),
                    eval=[f"{r}x{c}" for c, r in self.eval_cycles], eval_soc0=list(self.eval_soc0),
                    vehicle=self.vehicle, dp=dict(self.dp),
                    variants=[dict(name=v.name, extends=v.extends, changes=v.changes,
                                   config=as_flat_dict(v.config)) for v in self.variants])


def case_key(cycle: str, repeat: int, soc0: float) -> str:
    return f"{repeat}x{Path(cycle).stem if cycle.endswith('.csv') else cycle}@{soc0:g}"


# --------------------------------------------------------------------------- spec


def _parse_value(text: str):
    """A --set value: TOML syntax (1e-3, [0, 1], true, "x"), else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_sets(items) -> dict:
    """``["key=value", ...]`` (the CLI's --set) as a dict."""
    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--set expects KEY=VALUE, got {item!r}")
        out[key.strip()] = _parse_value(value.strip())
    return out


def _config_keys(table: dict) -> dict:
    return {ALIASES.get(k, k): v for k, v in table.items()}


def _seeds(value) -> tuple:
    if (not isinstance(value, list) or not value
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in value)
            or len(set(value)) != len(value)):
        raise InputError(f"[sweep] seeds must be a list of distinct integers >= 0, got {value!r}")
    return tuple(value)


def _eval_cycles(value, base) -> tuple:
    from .cycles import load_cycle

    if value is None:
        return ((get_value(base, "cycle"), get_value(base, "repeat")),)
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise InputError(f"[sweep] eval must be a list like [\"3xwltc\"], got {value!r}")
    out = []
    for text in value:
        m = _CASE.match(text.strip())
        name, rep = m.group(2), int(m.group(1) or 1)
        if rep < 1:
            raise InputError(f"[sweep] eval: repeat must be >= 1 in {text!r}")
        load_cycle(name, rep)  # InputError for an unknown cycle
        out.append((name, rep))
    return tuple(out)


def _soc0s(value) -> tuple:
    from .simulation import check_soc0

    if not isinstance(value, list) or not value or any(isinstance(v, bool) for v in value):
        raise InputError(f"[sweep] eval_soc0 must be a list of numbers, got {value!r}")
    return tuple(check_soc0(v) for v in value)


def _variants(raw, base, sets: dict) -> tuple:
    if not isinstance(raw, list) or not raw or not all(isinstance(v, dict) for v in raw):
        raise InputError("the spec needs at least one [[variant]] table with a name")
    done: dict = {}
    out = []
    for i, table in enumerate(raw):
        name = table.get("name")
        if not isinstance(name, str) or not _NAME.match(name):
            raise InputError(f"[[variant]] number {i + 1} needs a name (letters, digits, _.+-), "
                             f"got {name!r}")
        if name in done:
            raise InputError(f"variant name '{name}' is used twice")
        where = f"variant '{name}'"
        parent = table.get("extends")
        if parent is not None and parent not in done:
            raise InputError(f"{where} extends '{parent}', which is not an earlier variant")
        changes = {k: v for k, v in table.items() if k not in VARIANT_KEYS}
        cfg = done[parent] if parent else base
        cfg = apply_overrides(cfg, _config_keys(changes), where)
        done[name] = cfg
        final = apply_overrides(cfg, sets, "--set")
        try:
            final.validate()
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        out.append(Variant(name, changes, final, parent))
    return tuple(out)


def load_spec(path, sets: dict | None = None) -> Spec:
    """Parse and check a sweep spec; ``sets`` ({key: value}) override [sweep] keys and every
    variant's training config (applied last). Any problem is one InputError line."""
    from .rl.pdqn_td3 import Config

    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"sweep spec not found: {path}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    if not isinstance(doc.get("sweep"), dict):
        raise InputError(f"{path}: missing the [sweep] table")
    extra = sorted(set(doc) - {"sweep", "variant"})
    if extra:
        raise InputError(f"{path}: unknown table(s) {', '.join(extra)} (expected [sweep] and "
                         "[[variant]])")
    sets = dict(sets or {})
    top = {**doc["sweep"], **{k: sets.pop(k) for k in list(sets) if k in SWEEP_KEYS}}
    base = apply_overrides(Config(), _config_keys(
        {k: v for k, v in top.items() if k not in SWEEP_KEYS}), "[sweep]")
    sets = _config_keys(sets)
    if "seeds" not in top:
        raise InputError(f"{path}: [sweep] needs seeds = [...]")
    vehicle = top.get("vehicle")
    if vehicle is not None:
        vehicle = str((path.parent / vehicle).resolve())
    dp = {k.removeprefix("dp_"): top[k] for k in ("dp_soc_points", "dp_torque_points") if k in top}
    for k, v in dp.items():
        if not isinstance(v, int) or isinstance(v, bool) or v < 3:
            raise InputError(f"[sweep] dp_{k} must be an integer >= 3, got {v!r}")
    return Spec(name=path.stem, variants=_variants(doc.get("variant"), base, sets),
                seeds=_seeds(top["seeds"]), eval_cycles=_eval_cycles(top.get("eval"), base),
                eval_soc0=_soc0s(top.get("eval_soc0", [0.8, 0.3])), vehicle=vehicle,
                dp=tuple(sorted(dp.items())), description=str(top.get("description", "")))


# --------------------------------------------------------------------------- running


def run_trial(job: dict) -> dict:
    """One trial (runs in a worker): train (continuing from a checkpoint), then evaluate the best
    policy on every case. Returns the trial's record, or ``interrupted=True``."""
    from .cycles import load_cycle
    from .rl.policy import load_policy
    from .rl.train import train_seed
    from .runner import node_name
    from .simulation import simulate
    from .vehicle import load_vehicle

    t0 = time.perf_counter()
    out = Path(job["out"])
    head = dict(variant=job["variant"], seed=job["seed"], node=node_name())
    try:
        veh = load_vehicle(job["vehicle"])
        res = train_seed(job["config"], veh, out, resume=True, progress=False,
                         stop_after_chunks=job.get("stop_after_chunks"))
    except Exception as exc:  # one failed trial must not end the others; reported, not saved
        return dict(head, error=f"{type(exc).__name__}: {exc}")
    if res.get("interrupted"):
        return dict(head, interrupted=True, chunks=res["chunks"])
    policy = load_policy(out / "best_policy.npz")
    ev = {}
    for key, cycle, repeat, soc0 in job["cases"]:
        s = simulate(veh, load_cycle(cycle, repeat), policy, soc0).summary
        ev[key] = {k: s[k] for k in EVAL_KEYS if k in s}
    return dict(head, wall_s=time.perf_counter() - t0, steps=res["steps"], eval=ev)


def baselines(spec: Spec, veh, out: Path, progress: bool = True) -> dict:
    """{case: {"dp": cost, "cdcs": cost}} [CNY, corrected cost], cached in out/dp.json (a cached
    entry of another cost or DP config is recomputed). The SOC0s of one cycle share DP's
    backward pass (:func:`~phev_ems.dp.solve_dp_each`)."""
    from .cycles import load_cycle
    from .dp import DPConfig, solve_dp_each
    from .simulation import simulate

    path = out / "dp.json"
    cache = json.loads(path.read_text()) if path.is_file() else {}
    dp_cfg = replace(DPConfig(), **dict(spec.dp))
    todo: dict[tuple, list] = {}
    for key, cycle, repeat, soc0 in spec.cases():
        if cache.get(key, {}).get("cost") == COST_KEY and cache[key]["dp_config"] == dict(spec.dp):
            continue
        todo.setdefault((cycle, repeat), []).append((key, soc0))
    for (cycle, repeat), cases in todo.items():
        if progress:
            print(f"DP and CD-CS on {', '.join(k for k, _ in cases)}", flush=True)
        cyc = load_cycle(cycle, repeat)
        sols = solve_dp_each(veh, cyc, [s for _, s in cases], config=dp_cfg)
        for (key, soc0), sol in zip(cases, sols):
            cache[key] = dict(dp=sol.result.summary[COST_KEY],
                              cdcs=simulate(veh, cyc, "cdcs", soc0).summary[COST_KEY],
                              dp_config=dict(spec.dp), cost=COST_KEY)
        write_json(path, cache)
    return cache


TURNED_ON = {"teacher_weight": 0.0, "teacher_advantage_weight": 0.0, "teacher_bc_weight": 1.0}
"""Options added after trials that ran without them, with the value those trials had: the DP
teacher, added off and on since stop 22; its advantage regression, on since stop 38; the
actor's share of its weight (teacher_bc_weight), 1 before stop 39."""

IDLE_WHEN_OFF = {"teacher_weight": ("teacher_points", "teacher_every",
                                    "teacher_advantage_weight", "teacher_bc_weight")}
"""Options that change nothing while the option they serve is 0 (off): a trial with the
teacher off is the same trial whatever its grid and batch settings (their defaults changed
in stop 23)."""


def _check_out(spec: Spec, out: Path, resume: bool):
    """A new sweep needs a fresh folder. ``--resume`` accepts the spec the folder was started
    with, or one that only adds variants: every variant already there must have the same
    config, and the seeds, evaluation cases, vehicle and DP settings must not change (so the
    finished trials stay valid: only the added ones run)."""
    saved = out / "spec.json"
    if not resume and (saved.exists() or (out / "trials").exists()):
        raise InputError(f"{out} already holds a sweep; pass --resume to continue it, or choose "
                         "another --out")
    if not (resume and saved.is_file()):
        return
    old, new = json.loads(saved.read_text()), json.loads(json.dumps(spec.as_dict()))
    if old == new:
        return
    same_frame = all(old.get(k) == new.get(k) for k in ("seeds", "eval", "eval_soc0", "vehicle",
                                                        "dp"))
    now = {v["name"]: v["config"] for v in new["variants"]}
    # An option added to the code since the sweep started reads as its off value in old trials
    # (its dataclass field's default: options are added off, bit-identical to the old code).
    from .rl.env import EnvConfig
    from .rl.pdqn_td3 import Config

    default = {**as_flat_dict(Config()),
               **{f"env.{k}": v for k, v in as_flat_dict(EnvConfig()).items()}, **TURNED_ON}
    def as_now(v):  # an old variant's config, with the options added since at their off value
        cfg = {**{k: default[k] for k in now[v["name"]] if k not in v["config"]}, **v["config"]}
        new = now[v["name"]]
        for key, idle in IDLE_WHEN_OFF.items():   # and today's values of what it left idle
            if cfg.get(key) == 0 and new.get(key) == 0:
                cfg.update({k: new[k] for k in idle if k in new})
        return cfg

    kept = all(v["name"] in now and now[v["name"]] == as_now(v) for v in old["variants"])
    if not (same_frame and kept):
        raise InputError(f"the spec differs from the one {out} was started with ({saved}) in "
                         "more than added variants; use another --out")


def run_sweep(spec: Spec, out, backend: str = "auto", address: str | None = None,
              max_concurrent: int | None = None, resume: bool = False, progress: bool = True,
              stop_after_chunks: int | None = None) -> dict:
    """Run every unfinished trial of ``spec`` into ``out``, then write summary.json and
    summary.md. Returns the summary. ``stop_after_chunks`` interrupts each trial (tests)."""
    from . import sweep_report
    from .runner import choose_backend, first_chunk_written, run_jobs
    from .vehicle import load_vehicle

    out = Path(out).resolve()
    backend = choose_backend(backend, address)
    _check_out(spec, out, resume)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "spec.json", spec.as_dict())
    base = baselines(spec, load_vehicle(spec.vehicle), out, progress)
    todo = [(v, s) for v, s in spec.trials()
            if not (trial_dir(out, v.name, s) / "trial.json").is_file()]
    jobs = [dict(variant=v.name, seed=s, config=replace(v.config, seed=s),
                 out=str(trial_dir(out, v.name, s)), vehicle=spec.vehicle, cases=spec.cases(),
                 stop_after_chunks=stop_after_chunks) for v, s in todo]
    if progress:
        print(f"sweep {spec.name}: {len(jobs)} of {len(spec.trials())} trials to run on "
              f"{backend}" + (f" at {address}" if address else ""), flush=True)
    t0, n_done = time.perf_counter(), [0]

    failed = []

    def finished(i, rec):
        n_done[0] += 1
        if "error" in rec:
            failed.append(rec)
        elif not rec.get("interrupted"):
            write_json(Path(jobs[i]["out"]) / "trial.json", rec)
        if progress:
            print(f"[{n_done[0]}/{len(jobs)} {time.perf_counter() - t0:.0f} s] "
                  + sweep_report.trial_line(rec), flush=True)

    # The first trial compiles alone; the others then load its programs from the cache.
    lead = first_chunk_written(Path(jobs[0]["out"])) if jobs else None
    run_jobs(run_trial, jobs, backend, address, max_concurrent, finished, lead=lead)
    return dict(sweep_report.write_summary(spec, out, base), failed=failed)


def write_reproduction(sweep_dir, out_file, title: str | None = None) -> str:
    """Turn a finished sweep folder into a markdown table (docs/results/reproduction.md)."""
    from . import sweep_report

    d = Path(sweep_dir)
    try:
        sj = json.loads((d / "spec.json").read_text())
        base = json.loads((d / "dp.json").read_text())
    except FileNotFoundError:
        raise InputError(f"{d} is not a sweep folder (no spec.json / dp.json)") from None
    spec = Spec(name=sj["name"], description=sj["description"], seeds=tuple(sj["seeds"]),
                eval_cycles=tuple((e.split("x", 1)[1], int(e.split("x", 1)[0]))
                                  for e in sj["eval"]),
                eval_soc0=tuple(sj["eval_soc0"]), vehicle=sj["vehicle"],
                variants=tuple(Variant(v["name"], v["changes"], None, v["extends"])
                               for v in sj["variants"]))
    recs = sweep_report.collect(spec, d, base)
    text = [f"# {title or 'Sweep ' + spec.name}", ""]
    if spec.description:
        text += [spec.description, ""]
    text += [f"Generated by `phev-ems sweep-report` from the sweep `{spec.name}` "
             f"({len(recs)} of {len(spec.trials())} trials finished; each seed's best checkpoint, "
             f"evaluated on {spec.eval_cycles[0][1]}x{spec.eval_cycles[0][0]}).", "",
             sweep_report.reproduction_md(spec, recs, base)]
    out = Path(out_file)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(text))
    return out.read_text()
