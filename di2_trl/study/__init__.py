"""The paper's study (``di2 reproduce``), one module per floor; each imports only those above it in this list:

- :mod:`~di2_trl.study.config`: the study's config, its scales and the methods it runs (read from
  :data:`di2_trl.policies.VARIANTS`);
- :mod:`~di2_trl.study.report` (one study's claims and ``RESULTS.md``), then
  :mod:`~di2_trl.study.seeds_report` (the claims pooled over fine-tuning seeds);
- :mod:`~di2_trl.study.runs`: each piece of work (a task's demonstrations, a training, an evaluation, an
  analysis, the budget probe, the reports);
- :mod:`~di2_trl.study.phases`: the one sequence of phases, each after those it needs, and how to do one;
- :mod:`~di2_trl.study.reproduce` (the local run: every phase in order), :mod:`~di2_trl.study.ray_backend` (the
  same phases as Ray tasks), :mod:`~di2_trl.study.plan` (their price from the measured rates) and
  :mod:`~di2_trl.study.presets` (the training config a preset runs for one stage, ``di2 train STAGE --preset``).
"""
