"""Writes tests/data/default_policy_outputs.safetensors: the outputs of default tiny policies on fixed inputs.

Run once on the code before ``head.pool`` / the proprio keys existed (commit 25a1587); tests/test_head_pool.py
checks today's default policies against it bit for bit. Rerun only for a deliberate change of the defaults:
``python -m tests.helpers.make_default_outputs tests/data/default_policy_outputs.safetensors``.
"""

from __future__ import annotations

import sys

from safetensors.torch import save_file

from tests.test_head_pool import _outputs

CASES = {"rgb": ("rgb", {}), "rgb_proprio": ("rgb", {"use_proprio": True}), "di2": ("di2", {})}

if __name__ == "__main__":
    golden = {f"{name}.{k}": v.contiguous() for name, (variant, head) in CASES.items()
              for k, v in _outputs(variant, **head).items()}
    save_file(golden, sys.argv[1])
