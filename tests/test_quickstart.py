"""`di2 quickstart` end to end at a tiny size: real env collection, the DI² stages and the RGB
baseline from a (tiny) pre-trained policy, RGB-only evaluation, the table."""

from __future__ import annotations

import json

from di2_trl.data.synthetic import make_synthetic_dataset
from di2_trl.recipes.train_stage import run_stage
from tests.test_recipes import tiny_run


def test_quickstart_tiny(tmp_path, capsys):
    from di2_trl.cli import main

    data = make_synthetic_dataset(tmp_path / "syn", episodes_per_task=3, tasks=1, size=16)
    pre = run_stage(tiny_run(data, tmp_path / "pre", train={"steps": 2}))
    out = tmp_path / "qs"
    argv = ["quickstart", "--out", str(out), "--init-from", str(pre), "--task", "object/red_can_in_basket",
            "--demos", "2", "--size", "32", "--steps", "2", "--batch-size", "2", "--trials", "1",
            "--max-steps", "4", "--workers", "1", "--no-progress"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "| RGB-RF (rgb fine-tune) |" in text and "| DI² (ours) |" in text
    # the two lines under the table: this run's paired trials, and the published study beside them
    assert "**What 1 paired trials can show:**" in text and "no gap can be significant" in text
    assert "**What they cannot:**" in text and "docs/RESULTS.md" in text
    summary = json.loads((out / "quickstart.json").read_text())
    assert set(summary["checkpoints"]) == {"warmup", "align", "codebook", "finetune", "rgb"}
    assert all(r["trials"] == 1 for r in summary["results"].values())
    # rerunning resumes: nothing is trained or evaluated again
    assert main(argv) == 0
