"""Rectified flow: the noising path, the velocity target and the Euler sampler."""

from __future__ import annotations

import pytest
import torch

from prowam_model.wam.flow import FlowConfig, RectifiedFlow, local_masked_mean, squared_error


def test_noise_is_the_straight_path_and_the_target_its_velocity() -> None:
    flow = RectifiedFlow(FlowConfig())
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.randn(3, 5, 2, generator=g), torch.randn(3, 5, 2, generator=g)
    sigma = torch.tensor([0.0, 0.25, 1.0])
    x = flow.noise(x0, eps, sigma)
    torch.testing.assert_close(x, (1 - sigma)[:, None, None] * x0 + sigma[:, None, None] * eps)
    torch.testing.assert_close(flow.target(x0, eps), eps - x0)


@pytest.mark.parametrize("steps,shift", [(1, 1.0), (4, 1.0), (10, 3.0)])
def test_euler_with_the_true_velocity_lands_on_x0(steps: int, shift: float) -> None:
    """On a straight path the velocity is constant, so any Euler grid from sigma = 1 to 0 is exact."""
    flow = RectifiedFlow(FlowConfig(infer_steps=steps, infer_shift=shift))
    sigmas, deltas = flow.grid(torch.device("cpu"))
    assert sigmas.shape == deltas.shape == (steps,)
    assert float(sigmas[0]) == pytest.approx(1.0) and (sigmas[1:] < sigmas[:-1]).all()
    assert float(deltas.sum()) == pytest.approx(-1.0)
    g = torch.Generator().manual_seed(1)
    x0, eps = torch.randn(2, 4, generator=g), torch.randn(2, 4, generator=g)
    x = eps.clone()
    for delta in deltas:
        x = flow.step(x, flow.target(x0, eps), delta)
    torch.testing.assert_close(x, x0)


def test_training_sigmas_are_seeded_and_in_range() -> None:
    flow = RectifiedFlow(FlowConfig(train_shift=2.0))
    a = flow.sample_sigma(64, torch.device("cpu"), torch.Generator().manual_seed(3))
    b = flow.sample_sigma(64, torch.device("cpu"), torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b)
    assert ((a > 0) & (a <= 1)).all()


def test_masked_mean_and_squared_error() -> None:
    values, keep = torch.tensor([1.0, 2.0, 100.0]), torch.tensor([True, True, False])
    assert float(local_masked_mean(values, keep)) == 1.5
    assert float(local_masked_mean(values, torch.zeros(3, dtype=torch.bool))) == 0.0
    pred, target = torch.ones(1, 2, 4), torch.zeros(1, 2, 4)
    torch.testing.assert_close(squared_error(pred, target), torch.ones(1, 2))


@pytest.mark.parametrize(
    "kwargs,match",
    [({"train_shift": 0.0}, "flow shifts must be > 0"), ({"infer_steps": 0}, "infer_steps must be >= 1")],
)
def test_bad_config(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FlowConfig(**kwargs)
