"""``di2 reproduce --plan``: what a study costs, without running it — demonstrations to collect, episodes to
evaluate, training steps per stage and method, and core-hours (GPU-hours where a GPU rate is measured) from
the measured rates in ``docs/rates.json`` (the figures of docs/BENCHMARKS.md, with their commands).

Each phase of :mod:`di2_trl.study.phases` is priced on its own: collection = demonstrations × the mean
expert episode length / the collection rate; the feature cache = the same frames / the cache-build rate;
training = steps × batch / the stage's windows per second; evaluation = episodes × their task's step limit
(a successful episode ends earlier) / the evaluation rate of the study's ``eval_backend`` (``rates.eval`` for
``parallel_env``, ``rates.eval_process`` for ``process``) + its start-up. Both rates are the RGB policy's: DI²'s
chains and the RGB-D evaluations step slower, so a study of many of them can take longer than its price (the
powered study's seed 0 evaluated in 1.18x its price, docs/BENCHMARKS.md). The analyses'
offline replays have no measured rate and are listed unpriced. core-hours = seconds × the cores the rate was
measured on / 3600; ``critical_path_h`` is the longest chain of dependent phases: the wall time with as many
machines as phases, each like the measuring one.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from di2_trl.io import atomic_write_json, atomic_write_text, read_json
from di2_trl.study.config import ReproduceConfig
from di2_trl.study.phases import CACHE, COLLECT, EVAL, TRAIN, Phase, Work, study_phases

RATES_FORMAT = "di2-rates/1"
RATES = Path(__file__).resolve().parents[2] / "docs" / "rates.json"
PLAN_JSON, PLAN_MD = "plan.json", "plan.md"
OPTIONAL_RATES = ("eval_process",)  # checked where present; a plan that needs one refuses a file without it


class RatesError(ValueError):
    pass


def load_rates(path: str | Path = RATES) -> dict[str, Any]:
    """The rates file, checked: every rate the planner reads is there, positive, with its cores and command."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: rates file not found (the measured rates of docs/BENCHMARKS.md; "
                                "pass --rates FILE)")
    data = read_json(path, "rates")
    if not isinstance(data, dict) or data.get("format") != RATES_FORMAT:
        raise RatesError(f"{path}: not a rates file of format {RATES_FORMAT!r}")
    rates = data.get("rates")
    if not isinstance(rates, dict):
        raise RatesError(f"{path}: no 'rates' object")
    optional = [k for k in OPTIONAL_RATES if k in rates]
    for key in ("collect", "expert_episode_steps", "eval", "eval_startup", "feature_cache", "train", *optional):
        entry = rates.get(key)
        if not isinstance(entry, dict):
            raise RatesError(f"{path}: missing rate 'rates.{key}'")
        values = entry.get("values") if key == "train" else {"value": entry.get("value")}
        if not isinstance(values, dict) or not values:
            raise RatesError(f"{path}: 'rates.{key}' has no values")
        for name, v in values.items():
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise RatesError(f"{path}: 'rates.{key}.{name}' must be a positive number, got {v!r}")
        for field in ("cores", "command", "machine"):
            if field not in entry:
                raise RatesError(f"{path}: 'rates.{key}' has no '{field}'")
    train = rates["train"]
    for key, stand_in in (train.get("stand_ins") or {}).items():
        if stand_in not in train["values"]:
            raise RatesError(f"{path}: 'rates.train.stand_ins.{key}' = {stand_in!r} is not a measured train rate")
    return {**data, "path": str(path)}


def _train_rate(train: dict[str, Any], key: str, path: str) -> tuple[float, str]:
    """The windows/s of training run ``key`` (``warmup``, ``baseline/rgb``, ...) and the rate it is."""
    if key in train["values"]:
        return float(train["values"][key]), key
    stand_in = (train.get("stand_ins") or {}).get(key)
    if stand_in is None:
        raise RatesError(f"{path}: no train rate for {key!r} (rates.train.values or rates.train.stand_ins)")
    return float(train["values"][stand_in]), stand_in


def eval_rate_key(backend: str, rates: dict[str, Any]) -> str:
    """The rate that prices evaluation on ``backend``: ``eval_process`` for the ``process`` backend (a policy
    copy per worker, which keeps both cores busy: BENCHMARKS.md "Where the study's evaluation time goes"), else
    ``eval`` (``parallel_env``: one batched policy in the main process)."""
    if backend == "process":
        if "eval_process" not in rates["rates"]:
            raise RatesError(f"{rates['path']}: the study evaluates with the process backend but the rates file has "
                             "no 'rates.eval_process' (measure it: bench/bench_eval.py --backend process)")
        return "eval_process"
    return "eval"


def price(work: Work, rates: dict[str, Any], eval_key: str = "eval") -> dict[str, Any]:
    """Seconds, core-hours and GPU-hours (``None``: no GPU rate) of ``work``, and the rate it used
    (``eval_key``: the evaluation rate, :func:`eval_rate_key`)."""
    r, path = rates["rates"], rates["path"]
    if work.kind == COLLECT:
        entry, unit = r["collect"], float(r["expert_episode_steps"]["value"])
        seconds, used = work.amount * unit / float(entry["value"]), "collect"
    elif work.kind == CACHE:
        entry = r["feature_cache"]
        seconds, used = work.amount * float(r["expert_episode_steps"]["value"]) / float(entry["value"]), "feature_cache"
    elif work.kind == TRAIN:
        entry = r["train"]
        value, used = _train_rate(entry, work.rate, path)
        seconds, used = work.amount / value, f"train/{used}"
    elif work.kind == EVAL:
        entry = r[eval_key]
        seconds = work.amount / float(entry["value"]) + work.runs * float(r["eval_startup"]["value"])
        used = eval_key
    else:
        return {"seconds": None, "core_hours": None, "gpu_hours": None, "rate": None}
    gpus = entry.get("gpus")
    return {"seconds": seconds, "core_hours": seconds * float(entry["cores"]) / 3600,
            "gpu_hours": seconds * float(gpus) / 3600 if gpus else None, "rate": used}


def _sum(xs: list[float | None]) -> float | None:
    have = [x for x in xs if x is not None]
    return sum(have) if have else None


def make_plan(cfg: ReproduceConfig, rates: dict[str, Any], probe_budget: int = 0) -> dict[str, Any]:
    """The plan of study ``cfg``: each phase with its work and price, the totals and the rates used."""
    phases = study_phases(cfg, probe_budget)
    eval_key = eval_rate_key(cfg.eval_backend, rates)
    rows = []
    for p in phases:
        priced = [price(w, rates, eval_key) for w in p.work]
        rows.append({
            "phase": p.name, "kind": p.kind, "after": list(p.after),
            "demonstrations": sum(w.episodes for w in p.work if w.kind == COLLECT),
            "eval_episodes": sum(w.episodes for w in p.work if w.kind == EVAL),
            "eval_env_steps_max": sum(int(w.amount) for w in p.work if w.kind == EVAL),
            "train_steps": sum(w.steps for w in p.work if w.kind == TRAIN),
            "train_windows": sum(int(w.amount) for w in p.work if w.kind == TRAIN),
            "replayed_episodes": sum(w.episodes for w in p.work if w.kind not in (COLLECT, EVAL, TRAIN, CACHE)),
            "seconds": _sum([x["seconds"] for x in priced]),
            "core_hours": _sum([x["core_hours"] for x in priced]),
            "gpu_hours": _sum([x["gpu_hours"] for x in priced]),
            "rates": sorted({x["rate"] for x in priced if x["rate"]}),
        })
    steps: dict[str, dict[str, int]] = {}
    for p in phases:
        if p.kind == TRAIN and "variant" in p.args:
            run = p.args["run"]
            method = run.removeprefix("baselines/") if run.startswith("baselines/") else p.args["variant"]
            stage = "baseline" if run.startswith("baselines/") else run
            steps.setdefault(method, {})[stage] = p.work[0].steps
    by_name = {r["phase"]: r for r in rows}
    longest: dict[str, float] = {}
    for p in phases:  # phases come after the phases they need
        longest[p.name] = (by_name[p.name]["seconds"] or 0.0) + max((longest[a] for a in p.after), default=0.0)
    total = {k: sum(r[k] for r in rows) for k in ("demonstrations", "eval_episodes", "eval_env_steps_max",
                                                   "train_steps", "train_windows", "replayed_episodes")}
    total.update({k: _sum([r[k] for r in rows]) for k in ("seconds", "core_hours", "gpu_hours")})
    total["critical_path_h"] = max(longest.values()) / 3600
    used = sorted({u.split("/")[0] for r in rows for u in r["rates"]} | {"expert_episode_steps", "eval_startup"})
    return {
        "format": "di2-plan/1", "scale": cfg.scale, "probe_budget": probe_budget,
        "config": {k: getattr(cfg, k) for k in ("tasks", "demos", "trials", "batch_size", "warmup_steps",
                                                "align_steps", "codebook_steps", "finetune_steps", "noise_tasks",
                                                "noise_trials", "noise_severities", "max_steps", "workers",
                                                "eval_backend")},
        "rates_file": rates["path"],
        "rates": {k: {f: rates["rates"][k].get(f) for f in ("value", "values", "unit", "cores", "gpus", "machine",
                                                             "command", "section") if f in rates["rates"][k]}
                  for k in used},
        "machines": rates.get("machines", {}),
        "gpu": "no GPU rate in the rates file" if total["gpu_hours"] is None else "measured",
        "train_steps": steps, "phases": rows, "total": total,
    }


def _h(x: float | None) -> str:
    return "—" if x is None else f"{x:,.2f}" if x < 10 else f"{x:,.1f}"


def plan_markdown(plan: dict[str, Any]) -> str:
    t, c = plan["total"], plan["config"]
    lines = [
        f"# Plan of `di2 reproduce --scale {plan['scale']}`" + (f" --probe-budget {plan['probe_budget']}"
                                                                if plan["probe_budget"] else ""),
        "",
        f"{len(c['tasks'])} tasks × {c['demos']} demonstrations, {c['trials']} evaluation trials per task, batch "
        f"{c['batch_size']}. Priced with `{plan['rates_file']}` (docs/BENCHMARKS.md's measured rates; "
        "evaluation episodes counted to their step limit at the RGB policy's rate; DI²'s and the RGB-D "
        "evaluations step slower).",
        "",
        "| total | value |",
        "|---|---|",
        f"| demonstrations to collect | {t['demonstrations']:,} |",
        f"| evaluation episodes (tables, noise sweep{', probe' if plan['probe_budget'] else ''}) | "
        f"{t['eval_episodes']:,} |",
        f"| evaluation env steps, at most | {t['eval_env_steps_max']:,} |",
        f"| training steps (all runs) | {t['train_steps']:,} |",
        f"| core-hours | {_h(t['core_hours'])} |",
        f"| GPU-hours | {_h(t['gpu_hours'])}{'' if t['gpu_hours'] is not None else ' (' + plan['gpu'] + ')'} |",
        f"| hours on one measuring machine, phases in sequence | {_h((t['seconds'] or 0) / 3600)} |",
        f"| hours along the longest chain of dependent phases | {_h(t['critical_path_h'])} |",
        "",
        "## Training steps per stage and method",
        "",
    ]
    stages = ["warmup", "align", "codebook", "finetune", "baseline"]
    lines += ["| method | " + " | ".join(stages) + " |", "|---|" + "---|" * len(stages)]
    for method, s in plan["train_steps"].items():
        lines.append(f"| {method} | " + " | ".join(f"{s[x]:,}" if x in s else "" for x in stages) + " |")
    lines += ["", "## Phases", "", "| phase | after | work | core-hours |", "|---|---|---|---|"]
    collect = [r for r in plan["phases"] if r["kind"] == COLLECT]
    if collect:  # one row for the tasks' collections (plan.json lists each)
        lines.append(f"| data/<task> × {len(collect)} | | {sum(r['demonstrations'] for r in collect):,} demos | "
                     f"{_h(_sum([r['core_hours'] for r in collect]))} |")
    for r in plan["phases"]:
        if r["kind"] == COLLECT:
            continue
        work = []
        if r["demonstrations"]:
            work.append(f"{r['demonstrations']:,} demos")
        if r["train_steps"]:
            work.append(f"{r['train_steps']:,} steps ({r['train_windows']:,} windows)")
        if r["eval_episodes"]:
            work.append(f"{r['eval_episodes']:,} episodes (≤ {r['eval_env_steps_max']:,} steps)")
        if r["replayed_episodes"]:
            work.append(f"{r['replayed_episodes']:,} demos replayed (no rate)")
        after = ", ".join(r["after"]) if len(r["after"]) <= 2 else f"{len(r['after'])} phases"
        lines.append(f"| {r['phase']} | {after} | {'; '.join(work)} | {_h(r['core_hours'])} |")
    lines += ["", "## Rates", "", "| rate | value | cores | measured by |", "|---|---|---|---|"]
    for k, v in plan["rates"].items():
        value = v.get("value", None)
        shown = f"{value} {v.get('unit', '')}" if value is not None else \
            ", ".join(f"{n} {x}" for n, x in v["values"].items()) + f" {v.get('unit', '')}"
        lines.append(f"| {k} | {shown} | {v['cores']} | `{v['command']}` ({v['machine']}) |")
    return "\n".join(lines) + "\n"


def write_plan(plan: dict[str, Any], out_dir: str | Path) -> tuple[Path, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / PLAN_JSON, plan)
    atomic_write_text(out / PLAN_MD, plan_markdown(plan))
    return out / PLAN_JSON, out / PLAN_MD


__all__ = ["RATES", "RatesError", "load_rates", "price", "make_plan", "plan_markdown", "write_plan", "Phase"]
