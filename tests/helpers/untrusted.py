"""Checkpoints whose config names components by import path, and a module whose import leaves a trace."""

from __future__ import annotations

import json
import shutil
import sys
import textwrap
from pathlib import Path

from di2_trl.checkpoint import HEADER

MODULE = "di2_untrusted_marker"  # imported only if a trust check is missing


def marker_module(root: Path, monkeypatch) -> Path:
    """Write ``root/di2_untrusted_marker.py`` (importable: ``root`` goes on sys.path) and return the marker
    file its import creates. Its ``head``/``fusion`` factories build the default components."""
    root.mkdir(parents=True, exist_ok=True)
    marker = root / "imported.marker"
    (root / f"{MODULE}.py").write_text(textwrap.dedent(f"""
        from pathlib import Path

        Path({str(marker)!r}).write_text("imported")


        def head(cfg):
            from di2_trl.modules.head import ActionHead
            from di2_trl.policies import head_in_dim

            return ActionHead(cfg.head, head_in_dim(cfg))


        def fusion(cfg):
            from di2_trl.modules.fusion import GatedFusion

            return GatedFusion(cfg.fusion, cfg.width)
    """))
    monkeypatch.syspath_prepend(str(root))
    monkeypatch.delitem(sys.modules, MODULE, raising=False)  # an earlier test's import: this one must import it
    return marker


def with_components(ckpt: Path, out: Path, components: dict) -> Path:
    """A copy of checkpoint ``ckpt`` whose header's config names ``components`` (weights unchanged)."""
    shutil.copytree(ckpt, out)
    header = json.loads((out / HEADER).read_text())
    header["config"]["components"] = dict(components)
    (out / HEADER).write_text(json.dumps(header))
    return out


def flip_byte(path: Path, offset: int | None = None) -> None:
    """Flip one byte of ``path`` (default: the middle of the file, inside the tensor data)."""
    data = bytearray(path.read_bytes())
    i = len(data) // 2 if offset is None else offset
    data[i] ^= 0xFF
    path.write_bytes(bytes(data))
