"""envs/ and recipes/ are top-level folders (the design card) installed as di2_trl.envs / di2_trl.recipes:
no generic top-level package that could collide with another project's, and every package is listed."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"di2_trl.envs": "envs", "di2_trl.recipes": "recipes"}


def _source_files() -> list[Path]:
    return [p for d in ("di2_trl", "envs", "recipes", "tests", "bench") for p in (ROOT / d).rglob("*.py")]


def test_no_code_imports_the_generic_top_level_names() -> None:
    bad = re.compile(r"^\s*(import|from)\s+(envs|recipes)\b", re.M)
    offenders = [str(p.relative_to(ROOT)) for p in _source_files() if bad.search(p.read_text())]
    assert not offenders, f"import di2_trl.envs / di2_trl.recipes instead in {offenders}"


def test_installed_names_outside_the_checkout(tmp_path: Path) -> None:
    code = ("import importlib.util as u, di2_trl.envs, di2_trl.recipes.common; "
            "print(u.find_spec('envs') is None, u.find_spec('recipes') is None, di2_trl.envs.__file__)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    no_envs, no_recipes, where = out.stdout.split()
    assert no_envs == "True" and no_recipes == "True"
    assert Path(where) == ROOT / "envs" / "__init__.py"


def test_every_package_is_listed_in_pyproject() -> None:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    assert cfg["package-dir"] == FOLDERS
    found = set()
    for init in sorted((ROOT / "di2_trl").rglob("__init__.py")):
        found.add(".".join(init.parent.relative_to(ROOT).parts))
    for name, folder in FOLDERS.items():
        for init in sorted((ROOT / folder).rglob("__init__.py")):
            found.add(".".join([name, *init.parent.relative_to(ROOT / folder).parts]))
    assert found == listed, f"missing {sorted(found - listed)}, stale {sorted(listed - found)}"
