"""bench/import_graph.py: the import cycles of the package, imports inside functions included."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OWNED = ("di2_trl.evaluation", "di2_trl.envs")  # the lead widens this to the whole package


def _graph_module():
    spec = importlib.util.spec_from_file_location("import_graph", ROOT / "bench" / "import_graph.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _write(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return root


def test_no_import_cycle_through_evaluation_or_envs():
    ig = _graph_module()
    graph = ig.import_graph(ROOT)
    assert "di2_trl.evaluation.driver" in graph and "di2_trl.envs.queue" in graph  # the folders are mapped
    found = ig.cycles(graph, OWNED)
    assert found == [], "\n".join(" -> ".join(ig.closed_path(graph, c)) for c in found)


def test_the_whole_package_has_no_import_cycle():
    """Issue #30's number: 0 circles among the modules of di2_trl, envs/ and recipes/ (function-level imports too)."""
    ig = _graph_module()
    graph = ig.import_graph(ROOT)
    assert "di2_trl.recipes.train_stage" in graph and "di2_trl.study.phases" in graph
    found = ig.cycles(graph)
    assert found == [], "\n".join(" -> ".join(ig.closed_path(graph, c)) for c in found)


def test_a_cycle_through_a_function_level_import_is_found(tmp_path):
    ig = _graph_module()
    root = _write(tmp_path, {
        "di2_trl/__init__.py": "",
        "di2_trl/a.py": "from di2_trl.envs import queue\n",
        "envs/__init__.py": "",
        # envs/queue.py installs as di2_trl.envs.queue; its import of `a` runs only when f is called
        "envs/queue.py": "def f():\n    from di2_trl import a\n    return a\n",
        "recipes/__init__.py": "",
        # under TYPE_CHECKING: never runs, so no edge
        "recipes/r.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from di2_trl import a\n",
        "di2_trl/b.py": "from . import c\n",
        "di2_trl/c.py": "import di2_trl.recipes.r\n",
    })
    graph = ig.import_graph(root)
    assert graph["di2_trl.a"] == {"di2_trl.envs.queue"} and graph["di2_trl.envs.queue"] == {"di2_trl.a"}
    assert graph["di2_trl.recipes.r"] == set()
    assert graph["di2_trl.b"] == {"di2_trl.c"} and graph["di2_trl.c"] == {"di2_trl.recipes.r"}
    assert ig.cycles(graph) == [["di2_trl.a", "di2_trl.envs.queue"]]
    assert ig.cycles(graph, ["di2_trl.recipes"]) == []
    pair = ["di2_trl.a", "di2_trl.envs.queue"]
    assert ig.closed_path(graph, pair) == [*pair, "di2_trl.a"]
    assert ig.main(["--root", str(root)]) == 1


def test_a_three_module_cycle_and_its_path(tmp_path):
    ig = _graph_module()
    graph = {"x": {"y"}, "y": {"z", "w"}, "z": {"x"}, "w": set()}
    assert ig.cycles(graph) == [["x", "y", "z"]]
    assert ig.closed_path(graph, ["x", "y", "z"]) == ["x", "y", "z", "x"]
    modules = {"p.a": set(), "p.a.m": {"p.b.n"}, "p.b": set(), "p.b.n": {"p.top"}, "p.top": {"p.a.k"}, "p.a.k": set()}
    assert ig.package_graph(modules) == {"p.a": {"p.b"}, "p.b": {"p.top"}, "p.top": {"p.a"}}
