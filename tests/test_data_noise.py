"""The D435-style depth-noise model: function and torchrl Transform."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from di2_trl import keys
from di2_trl.data.noise import DepthNoise, depth_noise


def _scene() -> torch.Tensor:
    z = torch.full((4, 1, 64, 64), 1.0)
    z[..., :, 32:] = 2.0  # a depth edge at column 32
    z[..., :4, :] = 0.05  # closer than the minimum range
    return z


def test_severity_zero_is_exact_and_negative_is_rejected() -> None:
    z = _scene()
    assert torch.equal(depth_noise(z, 0.0), z)
    with pytest.raises(ValueError, match="severity"):
        depth_noise(z, -1.0)


def test_noise_grows_with_z_squared_and_with_severity() -> None:
    z = _scene()
    g = torch.Generator().manual_seed(0)
    out = depth_noise(z, 1.0, generator=g)
    ok = out > 0
    err1 = (out - z)[ok & (z == 1.0)].std()
    err2 = (out - z)[ok & (z == 2.0)].std()
    assert 3.0 < float(err2 / err1) < 5.5  # ~4x from 1 m to 2 m
    out2 = depth_noise(z, 2.0, generator=torch.Generator().manual_seed(0))
    assert (out2 - z)[(out2 > 0) & (z == 2.0)].std() > 1.5 * err2


def test_holes_at_edges_and_below_min_range_and_quantisation() -> None:
    z = _scene()
    out = depth_noise(z, 1.0, generator=torch.Generator().manual_seed(1))
    assert bool((out[..., :4, :] == 0).all())  # below the minimum range
    edge_holes = (out[..., 8:, 30:34] == 0).float().mean()
    flat_holes = (out[..., 8:, 8:24] == 0).float().mean()
    assert edge_holes > 0.3 and flat_holes < 0.05
    # quantised in disparity: few distinct values on a flat surface
    flat = out[..., 8:, 8:24]
    assert torch.unique(flat[flat > 0]).numel() < flat.numel() / 4


def test_transform_on_env_outputs_and_is_seeded() -> None:
    td = TensorDict({"depth": {c: _scene()[0] for c in keys.CAMERAS}, "next": {"depth": {"front": _scene()[0]}}}, [])
    t = DepthNoise(severity=1.0, seed=3)
    a = t._call(td.clone())
    b = DepthNoise(severity=1.0, seed=3)._call(td.clone())
    assert torch.equal(a.get(keys.depth("front")), b.get(keys.depth("front")))
    assert not torch.equal(a.get(keys.depth("front")), td.get(keys.depth("front")))
    # reset outputs are noised too
    reset = t._reset(td.clone(), td.clone())
    assert not torch.equal(reset.get(keys.depth("wrist")), td.get(keys.depth("wrist")))
    assert torch.equal(DepthNoise(severity=0.0)._call(td.clone()).get(keys.depth("front")), td.get(keys.depth("front")))


def test_transform_in_the_real_env_keeps_specs_valid() -> None:
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import check_env_specs

    from di2_trl import envs
    base = envs.make_env("goal/red_cube_on_plate", envs.EnvConfig(height=16, width=16), seed=0)
    env = TransformedEnv(base, DepthNoise(severity=2.0, seed=0))
    check_env_specs(env)  # holes (0 m) are below the near plane: the spec is widened accordingly
    td = env.rollout(2)
    assert bool((td.get(keys.depth("front")) == 0).any())
    far = float(base.observation_spec[keys.depth("wrist")].space.high.max())
    assert float(td.get(("next", *keys.depth("wrist"))).max()) <= far
