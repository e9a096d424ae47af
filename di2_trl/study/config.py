"""The study's config (:class:`ReproduceConfig`), its scales (``small``, ``paper``) and the methods it runs,
each read from its VARIANTS entry (:data:`di2_trl.policies.VARIANTS`): the bottom of :mod:`di2_trl.study`."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Literal

from di2_trl.config import Config, load_yaml, save_yaml
from di2_trl.policies import BASELINE_VARIANTS, DEPTH_CONTROLS, VARIANTS

# one task per suite for `small`: chosen so that every skill family appears (pick-place into a
# container, relational pick-place, the drawer, a two-stage task)
SMALL_TASKS = (
    "object/red_can_in_basket",
    "spatial/bowl_behind_plate",
    "goal/open_drawer",
    "goal/red_cube_in_bowl",
    "long/open_drawer_push_can",
)
BASELINES = BASELINE_VARIANTS  # the one list: di2_trl.policies
# Table III's rows besides DI² (no DCM & no DAC, DCM only), then MLP + DAC (an extra row, not in the paper)
ABLATIONS = tuple(v for v, spec in VARIANTS.items() if "III" in spec.tables and v != "di2")
# the baselines of Table I (RGB-D input), besides DI² with real depth (Ours*)
DEPTH_INPUT = tuple(v for v in BASELINES if "I" in VARIANTS[v].tables)
OURS_STAR = VARIANTS["di2"].rgbd_label
CONTROLS = DEPTH_CONTROLS  # trained through DI²'s stages; rows of their own section (di2_trl.study.controls_report)
DEFAULT_METHODS = ("di2", *ABLATIONS, *BASELINES)  # the paper's: what ``methods: []`` runs
METHODS = (*DEFAULT_METHODS, *CONTROLS)  # every method a study can run (the controls when named)
# the headline pair and the depth controls: with headline_trials / headline_seeds they get more trials and seeds
HEADLINE = ("rgb", "di2", *CONTROLS)
SCALES = ("small", "paper")
INIT_POLICY = "init_policy.json"  # in every study directory: the policy it fine-tunes from


@dataclasses.dataclass
class ReproduceConfig(Config):
    scale: Literal["small", "paper"] = "small"
    out_dir: str = "runs/reproduce"
    tasks: list[str] = dataclasses.field(default_factory=lambda: list(SMALL_TASKS))
    demos: int = 20  # per task
    trials: int = 20  # evaluation initial states per task (the first N of the fixed 50)
    size: int = 0  # image size; 0 = the pre-trained policy's
    init_from: str = "shipped"
    workers: int = 2
    envs_per_worker: int = 4  # evaluation: environments stepped together in each worker (a batched policy call)
    # evaluation backend (di2_trl.evaluation.runner.EvalConfig.backend): parallel_env batches the policy over
    # every worker's envs in this process; process gives each worker its own policy over its envs (the small
    # preset's choice; see preset())
    eval_backend: Literal["parallel_env", "process"] = "parallel_env"
    # the stages' training (recipes/configs/<stage>.yaml, the one source of every other hyperparameter): these
    # override the YAMLs' step budgets, batch and learning rates
    batch_size: int = 16
    warmup_steps: int = 600
    align_steps: int = 600
    codebook_steps: int = 300
    finetune_steps: int = 600
    lr: float = 3e-4  # warm-up, codebook and fine-tune (and the baselines, on the warm-up's training)
    align_lr: float | None = None  # None: align.yaml's
    codebook_codes: int = 512  # the DAC's N (paper and release); the pre-trained RGB policy has no codebook
    # the release's joint RGB + depth random shift for every method ({front: 3, wrist: 1} is its 10 / 4 px at
    # 224² scaled to 64 px); the ViT then runs on images every step (use_cache=false: ~4x slower). {}: none
    random_shift: dict[str, int] = dataclasses.field(default_factory=dict)
    seed: int = 0
    max_steps: int | None = None  # evaluation step limit; None: each task's own
    videos: int = 2  # rollouts written as MP4 for DI² and RGB-RF (RGB only)
    analysis_episodes: int = 10  # held-out demonstrations replayed by the analyses
    closed_loop_trials: int = 2  # per task: RGB-only rollouts of the closed-loop action error (first N states)
    noise_tasks: int = 2  # the first N tasks go into the depth-noise sweep
    noise_trials: int = 10
    noise_severities: list[float] = dataclasses.field(default_factory=lambda: [0.0, 1.0, 3.0])
    seeds: int = 1  # fine-tuning seeds: seed, seed+1, ... (> 1: one seed<k>/ study each, pooled at the top)
    # the methods trained and evaluated; [] = the paper's (DEFAULT_METHODS); the depth controls when named
    methods: list[str] = dataclasses.field(default_factory=list)
    # the reports only (changing them rewrites no result): the "loses little" claims' equivalence margin (a rate
    # difference: 0.05 = 5 points), and the initial states reported apart as the confirmatory set ("20-49":
    # states 20 to 49 of each task, inclusive; "": none), those not looked at while the method was developed
    equivalence_margin: float = 0.05
    confirmatory_states: str = "20-49"
    # power (issue 31 item 3): the headline methods (HEADLINE: RGB-RF, DI² and the depth controls) evaluated at
    # headline_trials initial states per task and trained at headline_seeds seeds, the others at trials × seeds
    # (0: the same as the others). A comparison across the groups then pairs different trials: cross_group says
    # what the claims do with it — "refuse" (a config whose groups differ and that runs methods of both is
    # refused here, before any work) or "shared" (such a claim uses the trials both ran, the first `trials`
    # states at the seeds both ran, and says so); within a group every claim uses all of its trials
    headline_trials: int = 0
    headline_seeds: int = 0
    cross_group: Literal["refuse", "shared"] = "refuse"

    def __post_init__(self) -> None:
        super().__post_init__()
        from di2_trl import envs
        if not self.tasks:
            raise ValueError("reproduce: tasks is empty")
        for t in self.tasks:
            envs.get_task(t)  # an unknown name lists the valid ones
            if t.split("/", 1)[0] == "base":
                raise ValueError(f"reproduce: {t} is a pre-training (base) task; choose target-suite tasks")
        for name in ("demos", "trials", "workers", "envs_per_worker", "batch_size", "warmup_steps", "align_steps",
                     "codebook_steps", "finetune_steps", "noise_trials", "closed_loop_trials"):
            if getattr(self, name) < 1:
                raise ValueError(f"reproduce: {name} must be >= 1, got {getattr(self, name)}")
        if self.trials > 50 or self.noise_trials > 50 or self.closed_loop_trials > 50:
            raise ValueError("reproduce: trials must be <= 50 (the fixed evaluation initial states)")
        if self.seeds < 1:
            raise ValueError(f"reproduce: seeds must be >= 1, got {self.seeds}")
        if self.noise_tasks < 0:
            raise ValueError(f"reproduce: noise_tasks must be >= 0 (0: no depth-noise sweep), got {self.noise_tasks}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad or len(set(self.methods)) != len(self.methods):
            raise ValueError(f"reproduce: methods {self.methods} (unknown or repeated: {bad or 'repeated'}); "
                             f"choose among {list(METHODS)}")
        if not 0.0 < self.equivalence_margin < 1.0:
            raise ValueError(f"reproduce: equivalence_margin must be in (0, 1) (a rate difference: 0.05 = 5 "
                             f"points), got {self.equivalence_margin}")
        confirmatory_states(self)  # a malformed range is refused here, not at report time
        if not (self.headline_trials == 0 or self.trials <= self.headline_trials <= 50):
            raise ValueError(f"reproduce: headline_trials must be 0 (= trials) or in [trials = {self.trials}, 50], "
                             f"got {self.headline_trials}")
        if not (self.headline_seeds == 0 or self.headline_seeds >= self.seeds):
            raise ValueError(f"reproduce: headline_seeds must be 0 (= seeds) or >= seeds = {self.seeds}, got "
                             f"{self.headline_seeds}")
        chosen = set(self.methods or DEFAULT_METHODS)
        if self.random_shift and any(VARIANTS[m].depth_control == "mean" for m in chosen):
            raise ValueError(f"reproduce: random_shift {self.random_shift} trains on images (no feature cache), but "
                             "di2_mean_depth's constant is the mean cached depth feature; drop one of them")
        others = sorted(chosen - set(HEADLINE))
        split = trials_of(self, "di2") != self.trials or all_seeds(self) != self.seeds
        if split and others and self.cross_group == "refuse":
            raise ValueError(f"reproduce: the headline methods run {trials_of(self, 'di2')} trials × "
                             f"{all_seeds(self)} seeds and {others} {self.trials} × {self.seeds}: a claim across the "
                             "groups would pair different trials. Set cross_group=shared (those claims then use the "
                             "trials both ran, and say so) or run one group")
        if self.methods and "di2" not in self.methods:
            raise ValueError(f"reproduce: methods {self.methods} lacks di2, the method under study "
                             "(its pipeline also trains the baselines' teacher)")


REPORT_KEYS = ("equivalence_margin", "confirmatory_states")  # what only the reports read


def confirmatory_states(cfg: ReproduceConfig) -> list[int]:
    """The initial states of ``cfg.confirmatory_states`` (``"20-49"``: 20 … 49; ``""``: none)."""
    spec = cfg.confirmatory_states.strip()
    if not spec:
        return []
    first, sep, last = spec.partition("-")
    try:
        lo, hi = int(first), int(last if sep else first)
    except ValueError:
        raise ValueError(f"reproduce: confirmatory_states must be 'FIRST-LAST' (e.g. '20-49') or '', got "
                         f"{cfg.confirmatory_states!r}") from None
    if not 0 <= lo <= hi < 50:
        raise ValueError(f"reproduce: confirmatory_states {spec!r} must lie within the 50 fixed initial states "
                         "(0-49), first <= last")
    return list(range(lo, hi + 1))


def preset(scale: str) -> dict[str, Any]:
    """The fields a scale sets (the rest: :class:`ReproduceConfig`'s defaults, then the stages' YAMLs); the
    command line can still override each of them."""
    if scale == "small":
        # on CPU each worker's own policy beats one batched policy (1.2-1.3x, the same episodes; BENCHMARKS.md);
        # envs_per_worker stays 4: 8 ran DI²'s evaluation 1.17x faster and RGB-RF's 0.90x (the same episodes);
        # "paper" keeps parallel_env: one batched policy on one GPU
        return {"scale": "small", "eval_backend": "process"}
    if scale == "paper":
        from di2_trl import envs
        tasks = [t for s in ("spatial", "object", "goal", "long") for t in envs.list_tasks(s)]
        return {"scale": "paper", "tasks": tasks, "demos": 50, "trials": 50, "out_dir": "runs/reproduce_paper",
                "warmup_steps": 20000, "align_steps": 20000, "codebook_steps": 5000, "finetune_steps": 20000,
                "batch_size": 32, "lr": 1e-4, "align_lr": 1e-4, "noise_tasks": 40, "noise_trials": 20,
                "noise_severities": [0.0, 0.5, 1.0, 2.0, 4.0], "videos": 8, "analysis_episodes": 50}
    raise ValueError(f"scale must be 'small' or 'paper', got {scale!r}")


def load_config(scale: str, overrides: list[str]) -> ReproduceConfig:
    return ReproduceConfig.from_dict(preset(scale), source=f"--scale {scale}").with_overrides(overrides)


def study_methods(cfg: ReproduceConfig) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(DI², the ablations and the depth controls: the DI² pipelines; the baselines) that the study trains: all of
    them, or ``cfg.methods``'."""
    chosen = set(cfg.methods or DEFAULT_METHODS)
    return (tuple(v for v in ("di2", *ABLATIONS, *CONTROLS) if v in chosen),
            tuple(b for b in BASELINES if b in chosen))


def trials_of(cfg: ReproduceConfig, method: str) -> int:
    """The initial states per task that ``method`` is evaluated at: ``headline_trials`` for a headline method
    (:data:`HEADLINE`) where set, else ``trials``."""
    return cfg.headline_trials if method in HEADLINE and cfg.headline_trials else cfg.trials


def all_seeds(cfg: ReproduceConfig) -> int:
    """How many fine-tuning seeds the study runs: ``headline_seeds`` where set (the headline methods'), else
    ``seeds``."""
    return max(cfg.seeds, cfg.headline_seeds)


def seed_configs(cfg: ReproduceConfig) -> list[ReproduceConfig]:
    """The study of each fine-tuning seed: ``cfg`` itself for one seed, else one per seed under
    ``<out_dir>/seed<k>`` (its training, evaluations, analyses and report; the data stays at the top). The seeds
    past ``seeds`` (up to ``headline_seeds``) run the headline methods alone."""
    if all_seeds(cfg) == 1:
        return [cfg]
    chosen = list(cfg.methods or DEFAULT_METHODS)
    headline = [m for m in chosen if m in HEADLINE]
    return [cfg.replace(seed=k, seeds=1, headline_seeds=0, out_dir=str(Path(cfg.out_dir) / f"seed{k}"),
                        methods=cfg.methods if k < cfg.seed + cfg.seeds else headline)
            for k in range(cfg.seed, cfg.seed + all_seeds(cfg))]


def seed_config(cfg: ReproduceConfig, seed: int) -> ReproduceConfig:
    return next(s for s in seed_configs(cfg) if s.seed == seed)


def by_suite(tasks: list[str]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for t in tasks:
        out.setdefault(t.split("/", 1)[0], []).append(t)
    return out


def data_dir(cfg: ReproduceConfig) -> Path:
    """The study's training dataset: the one suite's, or all suites' combined."""
    suites = list(by_suite(cfg.tasks))
    return Path(cfg.out_dir) / "data" / (suites[0] if len(suites) == 1 else "all")


def task_data_dir(cfg: ReproduceConfig, task: str) -> Path:
    """One task's demonstrations, combined into :func:`data_dir`."""
    return Path(cfg.out_dir) / "data" / "tasks" / task


def study_size(cfg: ReproduceConfig) -> int:
    """The study's image size: ``cfg.size``, else the pre-trained policy's."""
    from di2_trl.checkpoint import resolve_checkpoint
    from di2_trl.recipes import pipeline

    return cfg.size or pipeline.init_policy_shape(resolve_checkpoint(cfg.init_from))[0]


def _resolved(cfg: ReproduceConfig) -> ReproduceConfig:
    """``cfg`` with its YAML-given values filled in: a study written when the config stated them is the same
    study (a ``reproduce.yaml`` with ``align_lr: 0.001`` and one with ``align_lr: null``)."""
    from di2_trl.recipes.common import load_run_config

    if cfg.align_lr is not None:
        return cfg
    return cfg.replace(align_lr=load_run_config(None, stage="align").train.optim.lr)


def check_study_dir(cfg: ReproduceConfig) -> Path:
    """``out_dir``, with the study's ``reproduce.yaml`` (written on the first run; another config is refused,
    except more ``methods``: a study may grow, what it ran stays valid)."""
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "reproduce.yaml"
    check_init_policy(cfg, out, fresh=not cfg_path.is_file())
    if cfg_path.is_file():
        prev = load_yaml(ReproduceConfig, cfg_path)
        # the reports' keys change no result: a study reported with another margin is the same study
        same = prev.replace(**{k: getattr(cfg, k) for k in REPORT_KEYS})
        if _resolved(same) == _resolved(cfg):
            if same != prev:
                save_yaml(cfg, cfg_path)  # the yaml states the margin and states the reports used
            return out
        prev = same
        if not _grows(_resolved(prev), _resolved(cfg)):
            raise ValueError(f"{out}: holds a study with another config (differs in: {'; '.join(prev.diff(cfg))}); "
                             "rerun with the same settings to resume (or with more methods), or choose another "
                             "out_dir")
    save_yaml(cfg, cfg_path)
    return out


def init_policy(cfg: ReproduceConfig) -> dict[str, str]:
    """The pre-trained policy a study fine-tunes from: ``init_from`` as given, its checkpoint and weights' sha256."""
    from di2_trl.checkpoint import HEADER, read_header, resolve_checkpoint

    path = resolve_checkpoint(cfg.init_from)
    sha = read_header(path).get("weights_sha256")
    if not isinstance(sha, str):
        raise ValueError(f"{path / HEADER}: no weights_sha256; the study records which policy it starts from")
    return {"init_from": cfg.init_from, "checkpoint": str(path), "weights_sha256": sha}


def check_init_policy(cfg: ReproduceConfig, out: Path, *, fresh: bool) -> None:
    """``out/init_policy.json`` names the policy the study started from; resuming from another one (e.g.
    ``shipped`` re-shipped in between) is refused, or the seeds would mix policies. A study that predates the
    file gets none: nothing says which policy its finished phases used."""
    from di2_trl.io import atomic_write_json, read_json

    path = out / INIT_POLICY
    now = init_policy(cfg)
    if path.is_file():
        was = read_json(path, "the study's pre-trained policy")
        if was.get("weights_sha256") != now["weights_sha256"]:
            raise ValueError(
                f"{path}: this study started from the pre-trained policy {was.get('init_from')!r} with weights "
                f"sha256 {str(was.get('weights_sha256'))[:12]}…, but init_from={cfg.init_from!r} is now "
                f"{now['checkpoint']} ({now['weights_sha256'][:12]}…); resume with init_from= that checkpoint, "
                "or choose another out_dir")
    elif fresh:
        atomic_write_json(path, now)


def _grows(prev: ReproduceConfig, cfg: ReproduceConfig) -> bool:
    """``cfg`` is ``prev`` with methods added."""
    every = set(DEFAULT_METHODS)
    return prev.replace(methods=cfg.methods) == cfg and set(prev.methods or every) < set(cfg.methods or every)
