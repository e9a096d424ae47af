"""The whole DI² sequence from the pre-trained RGB policy: warm-up → align → codebook → fine-tune
(the stages the variant has), then optionally the baselines on the same data, each from the same
pre-trained policy. Each stage writes ``<out_dir>/<stage>/`` and starts from the previous one's
``model/``; with ``--resume`` finished stages are skipped and an interrupted one continues. ``reuse`` takes
leading stages from another variant's pipeline that trains them alike (:func:`same_stage_training`), as the
study's DCM alone takes DI²'s warm-up and align.

    di2 train pipeline datasets=[runs/data/target] out_dir=runs/di2 baselines=[rgb]
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from di2_trl.config import Config
from di2_trl.data.windows import WindowConfig
from di2_trl.io import read_json
from di2_trl.policies import BASELINE_VARIANTS, DI2_VARIANTS, VARIANTS
from di2_trl.recipes.common import MODEL_DIR, SHIPPED, LossConfig, RunConfig, load_run_config
from di2_trl.recipes.train_stage import run_stage
from di2_trl.stages import variant_stages
from di2_trl.train import TrainConfig

TrainOverrides = dict[str, Any]


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def stage_train(stage: str, overrides: TrainOverrides | None = None) -> TrainConfig:
    """The ``train`` section of the stage's own config (``recipes/configs/<stage>.yaml``, the one source of
    its hyperparameters) with ``overrides`` merged in (nested: ``{"optim": {"lr": 3e-4}}`` keeps the rest)."""
    base = load_run_config(None, stage=stage).train.to_dict()
    return TrainConfig.from_dict(_merge(base, overrides or {}), source=f"pipeline: {stage} (over {stage}.yaml)")


@dataclasses.dataclass
class PipelineConfig(Config):
    # di2, or an ablation: di2_mlp_no_dac (the release's MLP instead of the DCM, no codebook), di2_no_dac (DCM,
    # no codebook), di2_mlp (MLP + codebook, not in the paper), di2_gt; the depth controls di2_shuffled_depth,
    # di2_mean_depth (DI² with its real depth shuffled or replaced by the mean) and rgb_di2_schedule (RGB-RF
    # through DI²'s warm-up and fine-tuning)
    variant: str = "di2"
    datasets: list[str] = dataclasses.field(default_factory=list)
    window: WindowConfig = dataclasses.field(default_factory=WindowConfig)
    model_overrides: list[str] = dataclasses.field(default_factory=list)
    # the codebook size of every stage (the paper's and the release's N = 512; the pre-trained RGB policy has no
    # codebook, so its config's size means nothing); None: the init checkpoint's (+ model_overrides)
    codebook_codes: int | None = 512
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    init_from: str = SHIPPED
    use_cache: bool = True
    out_dir: str = "runs/di2"
    # each stage's training: its own config's ``train`` (recipes/configs/<stage>.yaml) with these overrides
    warmup: TrainOverrides = dataclasses.field(default_factory=dict)
    align: TrainOverrides = dataclasses.field(default_factory=dict)
    codebook: TrainOverrides = dataclasses.field(default_factory=dict)
    finetune: TrainOverrides = dataclasses.field(default_factory=dict)
    # baselines fine-tuned on the same data, from the same init; by default (None) with the action-loss
    # budget of DI² (the warm-up's training for warm-up + fine-tune steps), else baseline.yaml's + these
    baselines: list[str] = dataclasses.field(default_factory=list)
    baseline: TrainOverrides | None = None
    # leading stages not trained here but taken from another pipeline's finished run of the same training
    # (stage → that run's directory, e.g. {"warmup": "runs/di2/warmup"}); checked against its run.yaml
    reuse: dict[str, str] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.variant not in DI2_VARIANTS:
            raise ValueError(f"pipeline variant must be one of {list(DI2_VARIANTS)}, got '{self.variant}'")
        stages = stages_of(self.variant)
        if list(self.reuse) != stages[: len(self.reuse)] or "finetune" in self.reuse:
            raise ValueError(f"pipeline reuse: {sorted(self.reuse)} are not leading stages of '{self.variant}' "
                             f"before its fine-tuning ({stages}); a stage after a trained one starts elsewhere")
        bad = [b for b in self.baselines if b not in BASELINE_VARIANTS]
        if bad:
            raise ValueError(f"baselines {bad} are not baseline variants {list(BASELINE_VARIANTS)}")
        for stage in (*stages_of(self.variant), *(["baseline"] if self.baselines else [])):
            self.train_of(stage)  # a bad override is an error now, not after the first stages have run

    def train_of(self, stage: str) -> TrainConfig:
        """The resolved training config of ``stage`` (or ``"baseline"``) in this pipeline."""
        if stage == "baseline" and self.baseline is None:
            warm, fine = self.train_of("warmup"), self.train_of("finetune")
            return warm.replace(steps=warm.steps + fine.steps)
        return stage_train(stage, getattr(self, stage))


def init_policy_shape(init: str | Path) -> tuple[int, int]:
    """``(image size, history window)`` of the pre-trained policy a study starts from (its checkpoint header):
    the size of the images it was trained on (else its ViT's) and its head's window."""
    from di2_trl.checkpoint import read_header

    header = read_header(init)
    size = int((header.get("extra") or {}).get("image_size") or header["config"]["vit"]["image_size"])
    return size, int(header["config"]["head"]["window"])


def release_windows(window: int) -> dict[str, int]:
    """The ``window`` config of a history of ``window`` steps, sampled as the release does: a window every
    ``window // 2`` steps, with episode-start padding of up to ``window - 1`` steps."""
    return {"window": window, "stride": max(1, window // 2), "pad": window - 1}


def stages_of(variant: str) -> list[str]:
    """The DI² stages ``variant`` runs, in order (the stage table's, less those it has no part for)."""
    return variant_stages(VARIANTS[variant])


def same_stage_training(a: str, b: str, stage: str) -> bool:
    """Whether DI² variants ``a`` and ``b`` train ``stage`` alike, from the same start (so one run serves both):
    every stage up to it is one of both and their components agree (the warm-up fuses real depth and the
    align does not quantise, so a codebook that one of them lacks takes no part). The MLP in the DCM's slot
    is another module even where it is not trained (a checkpoint's ``dcm`` must be the model's), and
    fine-tuning fuses each variant's own depth source: neither is shared."""
    stages = stages_of(a)
    if stage == "finetune" or stage not in stages:
        return False
    upto = stages.index(stage) + 1
    sa, sb = VARIANTS[a], VARIANTS[b]
    # a depth control reads other depth at every stage: it shares no stage with a variant that reads real depth
    return stages[:upto] == stages_of(b)[:upto] and dict(sa.components) == dict(sb.components) and \
        sa.depth_control == sb.depth_control and sa.di2_schedule == sb.di2_schedule


def _finished(out: Path, steps: int) -> bool:
    summary = out / "summary.json"
    return (out / MODEL_DIR / "checkpoint.json").is_file() and summary.is_file() and \
        read_json(summary, "summary").get("steps") == steps


def stage_config(p: PipelineConfig, stage: str, variant: str, train: TrainConfig, init: str, out: Path,
                 teacher: str = "") -> RunConfig:
    codes = [f"codebook.num_codes={p.codebook_codes}"] if p.codebook_codes is not None else []
    return RunConfig(stage=stage, variant=variant, datasets=list(p.datasets), window=p.window,  # type: ignore[arg-type]
                     model_overrides=codes + list(p.model_overrides), train=train, loss=p.loss, init_from=init,
                     teacher_from=teacher, use_cache=p.use_cache, out_dir=str(out))


@dataclasses.dataclass(frozen=True)
class StageRun:
    """One training run of a pipeline: ``name`` (``<stage>`` or ``baselines/<variant>``, its directory under
    ``out_dir``), its config, and the names of the runs whose ``model/`` it starts from. ``reused``: the
    pipeline's ``reuse`` names another pipeline's run (``config.out_dir``) for it; nothing is trained here."""

    name: str
    config: RunConfig
    after: tuple[str, ...]
    reused: bool = False

    @property
    def out(self) -> Path:
        return Path(self.config.out_dir)

    @property
    def model(self) -> Path:
        return self.out / MODEL_DIR


def stage_runs(p: PipelineConfig) -> list[StageRun]:
    """The pipeline's training runs in the order :func:`main` runs them: the variant's stages, each from the
    previous one's model, then the baselines from ``init_from`` (a distilling one with the warm-up as teacher)."""
    root = Path(p.out_dir)
    runs: list[StageRun] = []
    init, after = p.init_from, ()
    for stage in stages_of(p.variant):
        out = Path(p.reuse[stage]) if stage in p.reuse else root / stage
        runs.append(StageRun(stage, stage_config(p, stage, p.variant, p.train_of(stage), init, out), after,
                             reused=stage in p.reuse))
        init, after = str(out / MODEL_DIR), (stage,)
    budget = p.train_of("baseline")
    for name in p.baselines:
        teacher = str(root / "warmup" / MODEL_DIR) if VARIANTS[name].teacher else ""
        runs.append(StageRun(f"baselines/{name}", stage_config(p, "baseline", name, budget, p.init_from,
                                                               root / "baselines" / name, teacher),
                             ("warmup",) if teacher else ()))
    return runs


def run_one(run: StageRun, resume: bool = False, overwrite: bool = False, *, trust_code: bool = False) -> Path:
    """Train ``run`` (with ``resume``: skipped when finished, continued when interrupted); its final checkpoint.
    A reused run is never trained: it must be finished, and be the training this pipeline would run."""
    if run.reused:
        check_reusable(run)
    elif not (resume and _finished(run.out, run.config.train.steps)):
        run_stage(run.config, resume=resume and run.out.exists(), overwrite=overwrite, trust_code=trust_code)
    return run.model


def check_reusable(run: StageRun) -> None:
    """Refuse to start from another pipeline's ``run.out`` unless it is finished and its ``run.yaml`` is this
    run's config but for the variant and the directory (the same data, window, training, loss and start)."""
    from di2_trl.checkpoint import read_header
    from di2_trl.recipes.common import resolve_checkpoint

    where = f"pipeline reuse of {run.name!r} from {run.out}"
    if not (run.out / "run.yaml").is_file():
        raise ValueError(f"{where}: no run there (no run.yaml); train the pipeline that owns it first")
    saved = load_run_config(run.out / "run.yaml").to_dict()
    want = run.config.to_dict()
    for d in (saved, want):
        del d["variant"], d["out_dir"]
    inits = [d.pop("init_from") for d in (saved, want)]
    same_start = inits[0] == inits[1] or (all(inits) and len(  # the same start under two paths: the same weights
        {read_header(resolve_checkpoint(i))["weights_sha256"] for i in inits}) == 1)
    diff = sorted(k for k in want if saved.get(k) != want[k]) + ([] if same_start else ["init_from"])
    if diff:
        raise ValueError(f"{where}: that run trained differently ({', '.join(diff)} differ from this pipeline's)")
    if not _finished(run.out, run.config.train.steps):
        raise ValueError(f"{where}: that run is not finished ({run.config.train.steps} steps); train the pipeline "
                         "that owns it first")


def main(p: PipelineConfig, resume: bool = False, overwrite: bool = False, *,
         trust_code: bool = False) -> dict[str, Path]:
    """Returns {stage or baseline name: final checkpoint dir}. ``trust_code``: import the components that
    ``init_from``'s config names by import path (see :func:`recipes.common.stage_model`)."""
    return {run.name.removeprefix("baselines/"): run_one(run, resume, overwrite, trust_code=trust_code)
            for run in stage_runs(p)}


def cli(argv: list[str] | None = None) -> dict[str, Path]:
    import argparse

    from di2_trl.config import load_yaml
    from di2_trl.recipes.common import CONFIG_DIR

    ap = argparse.ArgumentParser(prog="recipes/pipeline.py", description="run the whole DI² sequence")
    ap.add_argument("--config", default=str(CONFIG_DIR / "pipeline.yaml"))
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--trust-code", action="store_true",
                    help="import the components that the init_from checkpoint's config names by import path")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args(argv)
    return main(load_yaml(PipelineConfig, args.config, args.overrides), resume=args.resume,
                overwrite=args.overwrite, trust_code=args.trust_code)


if __name__ == "__main__":
    for k, v in cli().items():
        print(f"{k}: {v}")
