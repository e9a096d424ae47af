"""The constants of METHOD.md that the configs carry as defaults (release values; the CPU sizes aside)."""

from __future__ import annotations

from di2_trl.modules import ModelConfig, release_config


def test_method_constants_are_the_defaults():
    c = ModelConfig()
    assert (c.preprocess.depth_min, c.preprocess.depth_max) == (0.01, 5.0)  # clip [0.01, 5] m, then / 5
    assert (c.dropout_p_rgb, c.dropout_p_depth) == (0.3, 0.3)  # Data Aug / MM Prompt
    assert c.warmup_train_rgb_perceiver is True and c.di2_train_depth == "real"  # the release's stages 1 and 4
    assert (c.dcm.input, c.dcm.detach_input, c.dcm.tokens) == ("proj_rgb", True, None)  # DCM(P, sg(Proj_rgb))
    assert c.fusion.gate_init == 0.0  # Flamingo's closed tanh gates
    assert (c.perceiver.ff_mult, c.dcm.ff_mult, c.fusion.ff_mult) == (4, 4, 4)
    assert (c.head.dropout, c.head.window) == (0.1, 12)
    assert (c.codebook.num_codes, c.codebook.beta, c.codebook.decay) == (512, 0.25, 0.99)


def test_release_sizes():
    r = release_config()
    assert (r.perceiver.layers, r.perceiver.latents, r.perceiver.heads, r.perceiver.dim_head) == (6, 64, 8, 64)
    assert (r.dcm.tokens, r.dcm.layers, r.dcm.heads, r.dcm.dim_head) == (64, 6, 8, 64)
    assert (r.vit.image_size, r.vit.patch, r.vit.width) == (224, 14, 1024)  # ViT-L/14: 256 patch tokens
    assert (r.head.hidden, r.head.layers, r.head.dropout, r.head.window) == (1024, 4, 0.1, 12)
    assert r.codebook.num_codes == 512
