"""The front camera's framing (EnvConfig.front_view): what it shows at 64 px, that datasets and checkpoints
record it, and that mixing framings is refused."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from di2_trl import checkpoint, keys
from di2_trl.data.collect import CollectConfig, collect
from di2_trl.data.combine import combine_datasets
from di2_trl.data.storage import episode_to_steps, open_dataset, write_dataset
from di2_trl.data.synthetic import synthetic_cameras, synthetic_rollout
from di2_trl.envs import EnvConfig
from di2_trl.envs.cameras import AGENTVIEW, FRONT_VIEWS
from di2_trl.envs.framing import measure_front_view
from di2_trl.evaluation.loading import make_env_config
from di2_trl.views import FrontViewMismatch, check_same_front_view, recorded_front_view

TASK = "base/orange_cube_on_green_plate"


@pytest.fixture(scope="module")
def framings():
    return {v: measure_front_view(TASK, v, size=64) for v in ("v1", "agentview")}


def test_agentview_shows_the_cube_wider_with_less_background(framings):
    v1, agent = framings["v1"], framings["agentview"]
    # v1: the 4 cm cube is about 2 px wide, a third of the image is floor or beyond the table
    assert v1.object_px["orange_cube"] <= 3 and v1.background > 0.25
    assert agent.object_px["orange_cube"] >= 2 * v1.object_px["orange_cube"]
    for name, px in v1.object_px.items():  # every object of the scene is larger
        assert agent.object_px[name] > px, name
    assert agent.background < v1.background / 4
    assert agent.rgb.shape == (64, 64, 3)


def test_env_config_setting():
    assert EnvConfig().front_view == "v1"  # every existing dataset, checkpoint and test renders as before
    assert EnvConfig(front_view="agentview").to_dict()["front_view"] == "agentview"
    with pytest.raises(ValueError, match=r"front_view must be one of \['agentview', 'v1'\], got 'wide'"):
        EnvConfig(front_view="wide")
    assert FRONT_VIEWS["agentview"] == AGENTVIEW


def test_env_places_the_camera():
    from di2_trl.envs.env import TabletopEnv

    env = TabletopEnv(TASK, EnvConfig(height=16, width=16, front_view="agentview", render=False))
    try:
        pos = env.camera_info()["front"]["extrinsics"][:3, 3]
        assert pos.tolist() == pytest.approx(list(AGENTVIEW[0]))
        assert float(env.model.cam_fovy[0]) == pytest.approx(AGENTVIEW[2])
    finally:
        env.close()


def test_collected_dataset_records_its_framing(tmp_path):
    cfg = CollectConfig(suite="base", tasks=[TASK], demos=1, size=16, env={"front_view": "agentview"})
    ds = open_dataset(collect(cfg, tmp_path / "agent", workers=1, progress=False))
    assert ds.manifest["env"]["front_view"] == "agentview"
    # what a checkpoint records (extra["env"] = the manifest's env) is what evaluation renders with
    assert make_env_config(ds.manifest["env"], max_steps=None, cameras=("front",), source="ckpt").front_view == \
        "agentview"


def test_cli_exposes_it(monkeypatch, tmp_path):
    from di2_trl.commands import collect as cmd
    from di2_trl.data import collect as data_collect

    seen = {}

    def fake(cfg, out, **kw):
        seen["cfg"] = cfg
        raise SystemExit(0)

    monkeypatch.setattr(data_collect, "collect", fake)
    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    base = ["--suite", "base", "--demos", "1", "--out", str(tmp_path / "x")]
    for argv, env in ((base + ["--front-view", "agentview"], {"front_view": "agentview"}), (base, {})):
        with pytest.raises(SystemExit):
            cmd.run(p.parse_args(argv))
        assert seen["cfg"].env == env  # the default leaves the collect config (and its resumes) as before


def test_old_records_are_v1():
    assert recorded_front_view(None) == recorded_front_view({}) == recorded_front_view({"height": 64}) == "v1"
    assert check_same_front_view({"a": {}, "b": {"front_view": "v1"}}, "x") == "v1"


def test_evaluation_refuses_another_framing_unless_allowed():
    recorded = {"height": 16, "width": 16}  # a checkpoint made before the setting: v1
    with pytest.raises(FrontViewMismatch, match=r"ckpt: .*front_view='v1'.*front_view='agentview'"):
        make_env_config(recorded, max_steps=None, cameras=("front",), source="ckpt", front_view="agentview")
    cfg = make_env_config(recorded, max_steps=None, cameras=("front",), source="ckpt", front_view="agentview",
                          allow_front_view_change=True)
    assert cfg.front_view == "agentview"
    assert make_env_config(recorded, max_steps=None, cameras=("front",), source="ckpt", front_view="v1").front_view \
        == "v1"


def _dataset(root: Path, env: dict) -> Path:
    ro = synthetic_rollout(6, size=8, seed=1)
    steps, final = episode_to_steps(ro, keys.CAMERAS, task_index=0)
    write_dataset(root, [(steps, final, {"task_index": 0, "attempt": 0, "init_seed": 1, "success": True})],
                  tasks=[{"index": 0, "name": "synthetic/task0", "instruction": "do", "discarded": 0}],
                  cameras=synthetic_cameras(8), extra={"seed": 0, "suite": "synthetic", "env": env})
    return root


def test_combining_framings_is_refused(tmp_path):
    a = _dataset(tmp_path / "a", {"front_view": "v1"})
    b = _dataset(tmp_path / "b", {"front_view": "agentview"})
    with pytest.raises(FrontViewMismatch, match=r"a: front_view='v1'.*b: front_view='agentview'"):
        combine_datasets([a, b], tmp_path / "ab")
    assert not (tmp_path / "ab").exists()


def test_training_refuses_a_mix(tmp_path):
    from di2_trl.recipes.common import load_run_config
    from di2_trl.recipes.train_stage import check_front_views

    a = _dataset(tmp_path / "a", {})
    b = _dataset(tmp_path / "b", {"front_view": "agentview"})
    cfg = load_run_config(None, [f"datasets=[{a},{b}]", f"out_dir={tmp_path / 'run'}"], stage="pretrain")
    with pytest.raises(FrontViewMismatch, match=r"'pretrain' run mixes .*dataset .*a: front_view='v1'.*"
                                                r"dataset .*b: front_view='agentview'"):
        check_front_views(cfg, None)
    one = cfg.replace(datasets=[str(b)])
    assert check_front_views(one, None) == "agentview"
    # an init checkpoint of another framing than the data (extra["env"])
    ck = tmp_path / "ck"
    ck.mkdir()
    header = {"format_version": checkpoint.FORMAT_VERSION, "variant": "rgb_rf", "config": {}, "tensors": {},
              "extra": {"env": {}}}  # a checkpoint trained on v1 data (no front_view key)
    (ck / checkpoint.HEADER).write_text(json.dumps(header))
    with pytest.raises(FrontViewMismatch, match=r"init_from .*ck: front_view='v1'"):
        check_front_views(one, ck)
