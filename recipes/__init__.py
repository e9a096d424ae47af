"""Training recipes: one readable script per DI² stage and baseline, plus the whole pipeline.

Run one with ``di2 train STAGE --config FILE [key=value ...]`` or ``python -m recipes.STAGE``.
"""
