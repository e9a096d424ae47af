"""A study records the pre-trained policy it fine-tunes from and refuses to resume from another one: a
re-shipped ``shipped`` between two runs would otherwise mix seeds trained from different policies."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from di2_trl.checkpoint import HEADER, SHIPPED_DIR
from di2_trl.config import save_yaml
from di2_trl.study.config import INIT_POLICY, ReproduceConfig, check_study_dir, seed_config


def _policy(tmp_path: Path) -> Path:
    ckpt = tmp_path / "policy"
    shutil.copytree(SHIPPED_DIR, ckpt, ignore=shutil.ignore_patterns("*.md"))
    return ckpt


def _reship(ckpt: Path, sha: str) -> None:
    head = json.loads((ckpt / HEADER).read_text())
    (ckpt / HEADER).write_text(json.dumps({**head, "weights_sha256": sha}))


def test_the_study_records_its_policy_and_refuses_another_on_resume(tmp_path):
    ckpt = _policy(tmp_path)
    cfg = ReproduceConfig(out_dir=str(tmp_path / "study"), init_from=str(ckpt), seeds=2)
    out = check_study_dir(cfg)
    sub = check_study_dir(seed_config(cfg, 1))
    rec = json.loads((out / INIT_POLICY).read_text())
    sha = json.loads((ckpt / HEADER).read_text())["weights_sha256"]
    assert rec == {"init_from": str(ckpt), "checkpoint": str(ckpt), "weights_sha256": sha}
    assert json.loads((sub / INIT_POLICY).read_text()) == rec  # each seed directory holds its own record
    assert check_study_dir(cfg) == out  # the same policy: it resumes
    _reship(ckpt, "f" * 64)
    with pytest.raises(ValueError, match=rf"{INIT_POLICY}: this study started from .* sha256 {sha[:12]}…, "
                                         rf"but init_from=.* is now .* \(ffffffffffff…\)"):
        check_study_dir(cfg)
    with pytest.raises(ValueError, match="this study started from"):
        check_study_dir(seed_config(cfg, 1))


def test_a_study_older_than_the_record_resumes_without_one(tmp_path):
    ckpt = _policy(tmp_path)
    cfg = ReproduceConfig(out_dir=str(tmp_path / "old"), init_from=str(ckpt))
    Path(cfg.out_dir).mkdir()
    save_yaml(cfg, Path(cfg.out_dir) / "reproduce.yaml")  # finished phases of unknown policy
    assert check_study_dir(cfg) == Path(cfg.out_dir)
    assert not (Path(cfg.out_dir) / INIT_POLICY).exists()  # nothing vouches for what its phases used


def test_a_policy_without_a_checksum_is_refused(tmp_path):
    ckpt = _policy(tmp_path)
    head = json.loads((ckpt / HEADER).read_text())
    del head["weights_sha256"]
    (ckpt / HEADER).write_text(json.dumps(head))
    with pytest.raises(ValueError, match=r"checkpoint\.json: no weights_sha256"):
        check_study_dir(ReproduceConfig(out_dir=str(tmp_path / "s"), init_from=str(ckpt)))
