"""The study package: its imports form a DAG (no circle through it anywhere in the house), the local run does
the plan's phases in their order, its data phases, and the method facts the reports read from VARIANTS."""

from __future__ import annotations

import ast
import dataclasses
import json
from pathlib import Path

import pytest

from di2_trl.policies import BASELINE_VARIANTS, VARIANTS
from di2_trl.study.config import data_dir, load_config, task_data_dir
from di2_trl.study.phases import REPORT, study_phases

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"di2_trl": ROOT / "di2_trl", "di2_trl.envs": ROOT / "envs", "di2_trl.recipes": ROOT / "recipes"}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg, folder in FOLDERS.items():
        for f in folder.rglob("*.py"):
            if "envs" in f.relative_to(folder).parts[:1] and pkg == "di2_trl":
                continue
            parts = list(f.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([pkg, *parts])] = f
    return out


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """The house's modules that ``path`` imports anywhere (inside functions too)."""
    got = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(name.split(".")[: -node.level] + ([base] if base else []))
            names = [base, *(f"{base}.{a.name}" for a in node.names)]
        else:
            continue
        got |= {n for n in names if n in known}
    return got - {name}


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: _imports(p, m, set(mods)) for m, p in mods.items()}


def _cycle_through(graph: dict[str, set[str]], start: str) -> list[str] | None:
    stack, seen = [(start, [start])], set()
    while stack:
        node, path = stack.pop()
        for nxt in graph.get(node, ()):
            if nxt == start:
                return [*path, start]
            if nxt not in seen:
                seen.add(nxt)
                stack.append((nxt, [*path, nxt]))
    return None


def test_the_study_imports_form_a_dag_and_no_circle_runs_through_it():
    graph = _graph()
    study = sorted(m for m in graph if m.startswith("di2_trl.study"))
    assert {"di2_trl.study.config", "di2_trl.study.phases", "di2_trl.study.reproduce", "di2_trl.study.plan",
            "di2_trl.study.ray_backend", "di2_trl.study.report", "di2_trl.study.seeds_report"} <= set(study)
    for m in study:
        assert _cycle_through(graph, m) is None, _cycle_through(graph, m)
    # the study's old homes are gone: one place for each
    for old in ("di2_trl.recipes.reproduce_phases", "di2_trl.recipes.reproduce_plan", "di2_trl.recipes.reproduce_ray",
                "di2_trl.evaluation.study_report", "di2_trl.evaluation.seeds_report"):
        assert old not in graph
    assert graph["di2_trl.recipes.reproduce"] <= {"di2_trl.commands.reproduce", "di2_trl.study.reproduce",
                                                  "di2_trl.commands", "di2_trl.study"}


def test_the_cycle_finder_finds_a_circle():
    assert _cycle_through({"a": {"b"}, "b": {"c"}, "c": {"a"}}, "a") == ["a", "b", "c", "a"]
    assert _cycle_through({"a": {"b"}, "b": {"c"}, "c": set()}, "a") is None


def _record_phases(monkeypatch, tmp_path):
    done: list[str] = []

    def fake(cfg, phase, progress):
        done.append(phase.name)
        return Path(cfg.out_dir) / (phase.name.rsplit("/", 1)[0] if "/" in phase.name else "") / "RESULTS.md" \
            if phase.kind == REPORT else None

    import di2_trl.study.reproduce as local

    monkeypatch.setattr(local, "do_phase", fake)
    return local, done


def test_the_local_run_does_the_plans_phases_in_order(monkeypatch, tmp_path):
    local, done = _record_phases(monkeypatch, tmp_path)
    cfg = load_config("small", [f"out_dir={tmp_path}"])
    lines: list[str] = []
    path = local.run(cfg, progress=False, log=lines.append, probe_budget=2)
    assert done == [p.name for p in study_phases(cfg, 2)]
    assert path == tmp_path / "RESULTS.md"
    timing = json.loads((tmp_path / "timing.json").read_text())
    assert list(timing["phases"]) == ["data", "train", "eval", "analyses", "probe_budget2x"]  # the report: untimed
    assert [line[:5] for line in lines] == ["[1/5]", "[2/5]", "[3/5]", "[4/5]", "[4b] ", "[5/5]"]


def test_the_local_run_of_several_seeds(monkeypatch, tmp_path):
    local, done = _record_phases(monkeypatch, tmp_path)
    cfg = load_config("small", [f"out_dir={tmp_path}", "seeds=2", "methods=[rgb,di2]"])
    assert local.run(cfg, progress=False) == tmp_path / "RESULTS.md"  # the pooled report, the last phase
    assert done == [p.name for p in study_phases(cfg)] and done[-1] == "report"
    assert list(json.loads((tmp_path / "timing.json").read_text())["phases"]) == ["data"]
    for k in (0, 1):
        seed = tmp_path / f"seed{k}"
        assert (seed / "reproduce.yaml").is_file()
        assert list(json.loads((seed / "timing.json").read_text())["phases"]) == ["train", "eval", "analyses"]


def test_a_tasks_collection_is_skipped_once_the_dataset_is_combined(monkeypatch, tmp_path):
    import di2_trl.data.collect as collect
    import di2_trl.data.combine as combine
    from di2_trl.study import runs

    cfg = load_config("small", [f"out_dir={tmp_path}", "tasks=[goal/open_drawer,object/red_can_in_basket,"
                                                         "goal/red_cube_in_bowl]"])
    sources: list[list[str]] = []
    monkeypatch.setattr(combine, "combine_datasets", lambda src, out: sources.append([str(s) for s in src]))
    monkeypatch.setattr(collect, "collect", lambda ccfg, out, **kw: (ccfg.tasks, out))
    assert runs.collect_task(cfg, "goal/open_drawer", False) == (["goal/open_drawer"],
                                                                   task_data_dir(cfg, "goal/open_drawer"))
    runs.combine_tasks(cfg)  # suite by suite, as one collection per suite ordered them
    assert sources == [[str(task_data_dir(cfg, t)) for t in ("goal/open_drawer", "goal/red_cube_in_bowl",
                                                              "object/red_can_in_basket")]]
    (data_dir(cfg)).mkdir(parents=True)
    (data_dir(cfg) / "manifest.json").write_text("{}")
    assert runs.collect_task(cfg, "goal/open_drawer", False) is None
    runs.combine_tasks(cfg)
    assert len(sources) == 1


def test_the_reports_read_the_methods_facts_from_variants(monkeypatch):
    from di2_trl.evaluation.analysis_actions import error_label
    from di2_trl.evaluation.report import PAPER_NAMES
    from di2_trl.study import report
    from tests.test_eval_report import _res

    assert report.rows("II") == [*BASELINE_VARIANTS, "di2"]
    assert report.rows("I") == ["rgbd", "data_aug", "mm_prompt", "ours*"]
    assert report.rows("III") == ["di2_mlp_no_dac", "di2_no_dac", "di2", "di2_mlp"]
    assert PAPER_NAMES == {v: s.label for v, s in VARIANTS.items()} and all(PAPER_NAMES.values())
    assert report.DISTILLATION_AND_DROPOUT == ("cmkd", "crd", "data_aug", "mm_prompt")
    assert [error_label(v, "pred") for v in ("di2", "di2_no_dac", "di2_mlp", "di2_mlp_no_dac")] == [
        "di2: DCM + DAC", "di2_no_dac: DCM alone", "di2_mlp: MLP + DAC", "di2_mlp_no_dac: MLP alone"]
    table = "\n".join(report._table_rgb({"rgb": _res("rgb", "rgb", 5)}, ["goal", "spatial"], ["rgb"]))
    assert "| 57.95 | 51.8 | 69.6 |" in table
    spec = VARIANTS["rgb"]
    monkeypatch.setitem(VARIANTS, "rgb", dataclasses.replace(spec, paper=dataclasses.replace(
        spec.paper, rgb=12.34, rgb_suites={"goal": 5.6})))
    table = "\n".join(report._table_rgb({"rgb": _res("rgb", "rgb", 5)}, ["goal", "spatial"], ["rgb"]))
    assert "| 12.34 | 5.6 | – |" in table


def test_a_teacher_baseline_is_the_variants_teacher(tmp_path):
    from di2_trl.recipes import pipeline

    p = pipeline.PipelineConfig(datasets=[str(tmp_path)], out_dir=str(tmp_path), baselines=list(BASELINE_VARIANTS))
    taught = [r.name for r in pipeline.stage_runs(p) if r.config.teacher_from]
    assert taught == [f"baselines/{v}" for v in BASELINE_VARIANTS if VARIANTS[v].teacher] == ["baselines/cmkd",
                                                                                               "baselines/crd"]


def test_recipes_reproduce_is_the_command(capsys):
    from di2_trl.recipes.reproduce import cli

    assert cli(["--scale", "paper", "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["scale"] == "paper"
    with pytest.raises(SystemExit):
        cli(["--scale", "huge"])
