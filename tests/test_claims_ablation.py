"""The claims built from paired comparisons: Table III's steps (each row against the one before it) and the
baselines' claim when only some baselines were run."""

from __future__ import annotations

from typing import Any

from di2_trl.study.report import _claims_md, claims_from


def _cmp(effects: dict[tuple[str, str], tuple[float, float]]):
    def cmp(a: str, b: str) -> dict[str, Any] | None:
        if (a, b) not in effects:
            return None
        diff, p = effects[(a, b)]
        return {"difference": diff, "p": p, "only_a": 0, "only_b": 0, "n": 100}

    return cmp


DCM = ("rgb:di2_no_dac", "rgb:di2_mlp_no_dac")
DAC = ("rgb:di2", "rgb:di2_no_dac")


def _claim(effects: dict[tuple[str, str], tuple[float, float]]) -> dict[str, Any]:
    return claims_from(_cmp(effects), {}, {})["each_component_adds_success"]


def test_each_step_compares_a_row_with_the_row_before_it() -> None:
    got = _claim({DCM: (0.20, 0.001), DAC: (0.03, 0.5)})
    assert got["steps"]["dcm"]["difference"] == 0.20 and got["steps"]["dcm"]["verdict"] == "holds"
    assert got["steps"]["dac"]["verdict"] == "same direction, not significant"
    assert got["verdict"] == "partly"


def test_verdicts() -> None:
    assert _claim({DCM: (0.2, 0.001), DAC: (0.1, 0.01)})["verdict"] == "holds"
    assert _claim({DCM: (0.2, 0.001)})["verdict"] == "partly"  # the codebook's row not run
    assert _claim({DCM: (0.05, 0.3), DAC: (0.02, 0.6)})["verdict"] == "same direction, not significant"
    assert _claim({DCM: (0.05, 0.3), DAC: (-0.02, 0.6)})["verdict"] == "mixed"
    assert _claim({DCM: (-0.05, 0.3), DAC: (0.0, 1.0)})["verdict"] == "does not hold"
    assert _claim({})["verdict"] == "not measured"
    # the reversed pair (the MLP row against the DCM row) is not what the claim compares
    assert _claim({(DCM[1], DCM[0]): (0.2, 0.001)})["verdict"] == "not measured"


def test_the_claims_table_names_both_steps() -> None:
    base = {("rgb:di2", "rgb:rgb"): (0.1, 0.01), DCM: (0.2, 0.001), DAC: (0.03, 0.5)}
    text = "\n".join(_claims_md(claims_from(_cmp(base), {}, {})))
    assert "each component adds success" in text
    assert "DI² w/o DAC − no DCM, no DAC = +20.0 pts" in text and "DI² − DI² w/o DAC = +3.0 pts" in text
    assert "**partly**" in text


def test_a_verdict_on_some_baselines_names_those_not_run() -> None:
    effects = {("rgb:di2", "rgb:cmkd"): (0.3, 1e-9)}
    got = claims_from(_cmp(effects), {}, {})["di2_beats_distillation_and_dropout"]
    assert got["verdict"] == "holds against CMKD (CRD, Data Aug, MM Prompt not run)"
    effects.update({("rgb:di2", f"rgb:{v}"): (0.1, 0.01) for v in ("crd", "data_aug", "mm_prompt")})
    assert claims_from(_cmp(effects), {}, {})["di2_beats_distillation_and_dropout"]["verdict"] == "holds"
