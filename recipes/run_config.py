"""The run config of one training run of one stage (``run.yaml`` beside every checkpoint), and where each stage's
packaged YAML lives. The bottom floor of the recipes: it imports none of them."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from di2_trl.checkpoint import SHIPPED
from di2_trl.config import Config, ConfigError, load_yaml
from di2_trl.data.windows import WindowConfig
from di2_trl.modules.config import ModelConfig
from di2_trl.objectives import LossConfig
from di2_trl.policies import VARIANTS, VARIANTS_OF, canonical_variant
from di2_trl.stages import get_stage, stage_names
from di2_trl.train import TrainConfig

Stage = Literal[stage_names()]  # type: ignore[valid-type] # the stage table's names (di2_trl.stages)
CONFIG_DIR = Path(__file__).parent / "configs"
RUN_YAML = "run.yaml"  # the full RunConfig, beside every checkpoint


@dataclasses.dataclass
class RunConfig(Config):
    """One training run of one stage. Saved as ``run.yaml`` beside every checkpoint."""

    stage: Stage = "pretrain"
    variant: str = "rgb"
    datasets: list[str] = dataclasses.field(default_factory=list)  # dataset directories
    window: WindowConfig = dataclasses.field(default_factory=WindowConfig)
    # used as is when init_from is empty; otherwise the init checkpoint's config + model_overrides
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    model_overrides: list[str] = dataclasses.field(default_factory=list)  # "codebook.num_codes=64", ...
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    # checkpoint (dir with checkpoint.json, or a run dir) to start from; "shipped" = the packaged
    # pre-trained RGB policy; "" = random init (pretraining)
    init_from: str = SHIPPED
    teacher_from: str = ""  # cmkd / crd: checkpoint whose trained depth branch is the teacher (a warmup run)
    use_cache: bool = True  # read frozen-ViT features from the dataset's cache (built on first use)
    cache_batch_size: int = 64
    out_dir: str = "runs/train"

    def __post_init__(self) -> None:
        super().__post_init__()
        self.variant = canonical_variant(self.variant)  # the paper's rgb_rf / rgbd_rf
        if self.variant not in VARIANTS:
            raise ValueError(f"variant '{self.variant}' is not one of {sorted(VARIANTS)}")
        family = get_stage(self.stage).family
        if self.variant not in VARIANTS_OF[family]:
            raise ValueError(_FAMILY_ERRORS[family].format(stage=self.stage, variant=self.variant,
                                                           allowed=list(VARIANTS_OF[family])))


# a stage's variant outside its family (the stage table's ``family``)
_FAMILY_ERRORS = {
    "rgb": "stage '{stage}' trains the RGB policy: variant must be 'rgb', got '{variant}'",
    "di2": "stage '{stage}' is a DI² stage: variant must be one of {allowed}, got '{variant}' (baselines use stage "
           "'baseline')",
    "baseline": "stage '{stage}' trains one of {allowed}, got '{variant}'",
}


def load_run_config(path: str | Path | None, overrides: list[str] | tuple[str, ...] = (),
                    stage: str | None = None) -> RunConfig:
    """``path`` (default: the stage's packaged YAML) + ``key=value`` overrides. The stage given on the
    command line wins over the file's."""
    if path is None:
        if stage is None:
            raise ConfigError("no config file and no stage given")
        path = default_config_path(stage)
    over = list(overrides)
    if stage is not None:
        over = [f"stage={stage}", *over]
    return load_yaml(RunConfig, path, over)


def default_config_path(stage: str) -> Path:
    path = CONFIG_DIR / f"{stage}.yaml"
    if not path.is_file():
        have = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
        raise ConfigError(f"no packaged config for '{stage}' ({path}); packaged: {have}")
    return path
