"""The frozen latent encoders: token layout, the autoencoder's training, standardisation and freezing."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from prowam_model.wam.joint_wam import WAMConfig
from prowam_model.wam.latents import (
    AutoencoderConfig,
    ConvAutoencoder,
    PooledPixelLatents,
    cell_statistics,
    load_autoencoder,
    reconstruction_mse,
    save_autoencoder,
    train_autoencoder,
)

TINY = AutoencoderConfig(width=4, latent_channels=3, downsample=4, token_patch=2, steps=30, batch_size=4)


def _frames(n: int = 12, size: int = 16, seed: int = 0) -> torch.Tensor:
    """uint8 (n, 3, size, size): a bright square on a dark background at a different place in each frame."""
    g = torch.Generator().manual_seed(seed)
    x = torch.full((n, 3, size, size), 30, dtype=torch.uint8)
    for i in range(n):
        r, c = torch.randint(0, size - 4, (2,), generator=g).tolist()
        x[i, :, r : r + 4, c : c + 4] = torch.tensor([220, 60, 40], dtype=torch.uint8)[:, None, None]
    return x


def test_tokens_are_patchified_cells_and_decode_inverts_the_patchify() -> None:
    ae = ConvAutoencoder(TINY, (16, 16))
    ae.set_standardisation(torch.zeros(3), torch.ones(3))
    assert ae.grid == (4, 4) and ae.tokens_per_frame == 4 and ae.channels == 12
    cells = torch.randn(5, 3, 4, 4)
    tokens = ae._patchify(cells)  # (5, 4, 12)
    assert tokens.shape == (5, 4, 12)
    # token 1 is the top-right 2 x 2 block of cells; its values are channel-major then row, column
    assert torch.equal(tokens[0, 1].reshape(3, 2, 2), cells[0, :, 0:2, 2:4])
    assert torch.equal(ae._unpatchify(tokens), cells)
    x = _frames(2).float()[:, None] / 255.0  # (2, 1, 3, 16, 16)
    assert ae.encode(x).shape == (2, 1, 4, 12)
    assert ae.decode(ae.encode(x)).shape == (2, 1, 3, 16, 16)


def test_untrained_autoencoder_refuses_to_encode() -> None:
    ae = ConvAutoencoder(TINY, (16, 16))
    with pytest.raises(RuntimeError, match="not trained"):
        ae.encode(torch.zeros(1, 1, 3, 16, 16))


def test_training_reduces_the_error_standardises_and_freezes() -> None:
    frames = _frames(24)
    cfg = AutoencoderConfig(**{**TINY.__dict__, "steps": 200, "width": 8})
    untrained = ConvAutoencoder(cfg, (16, 16))
    untrained.set_standardisation(*cell_statistics(untrained, frames))
    ae, losses = train_autoencoder(frames, cfg, (16, 16), log_every=100)
    assert [r["step"] for r in losses] == [1, 100, 200]
    assert reconstruction_mse(ae, frames) < 0.5 * reconstruction_mse(untrained, frames)
    assert all(not p.requires_grad for p in ae.parameters()) and not ae.training
    ae.train()  # a frozen autoencoder stays in eval mode
    assert not ae.training
    with torch.no_grad():
        tokens = ae.encode(frames.float()[:, None] / 255.0)  # (24, 1, S, C) standardised per channel
    per_channel = tokens.reshape(-1, 3, 2, 2).transpose(0, 1).reshape(3, -1)
    assert torch.allclose(per_channel.mean(1), torch.zeros(3), atol=1e-4)
    assert torch.allclose(per_channel.std(1), torch.ones(3), atol=1e-2)


def test_training_is_deterministic_and_leaves_the_global_rng_alone() -> None:
    frames = _frames(16)
    torch.manual_seed(123)
    before = torch.rand(3)
    torch.manual_seed(123)
    a, _ = train_autoencoder(frames, TINY, (16, 16))
    after = torch.rand(3)
    b, _ = train_autoencoder(frames, TINY, (16, 16))
    assert torch.equal(before, after)  # the global RNG is where it was
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), name


def test_save_and_load_round_trip_and_a_changed_config_is_not_reused(tmp_path: Path) -> None:
    frames = _frames(8)
    ae, losses = train_autoencoder(frames, TINY, (16, 16))
    save_autoencoder(tmp_path / "ae", ae, losses, {"train_episodes": [0]})
    back = load_autoencoder(tmp_path / "ae", TINY, (16, 16))
    assert back is not None and bool(back.fitted)
    x = frames.float()[:, None] / 255.0
    assert torch.equal(back.encode(x), ae.encode(x))
    other = AutoencoderConfig(**{**TINY.__dict__, "steps": 31})
    assert load_autoencoder(tmp_path / "ae", other, (16, 16)) is None
    assert load_autoencoder(tmp_path / "ae", TINY, (32, 32)) is None
    assert load_autoencoder(tmp_path / "missing", TINY, (16, 16)) is None


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"downsample": 3}, "power of 2"),
        ({"downsample": 1}, "power of 2"),
        ({"width": 0}, "autoencoder.width must be >= 1"),
        ({"lr": 0.0}, "autoencoder.lr must be > 0"),
    ],
)
def test_bad_autoencoder_configs_are_refused(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        AutoencoderConfig(**kwargs)


def test_wam_config_checks_that_cells_and_tokens_tile_the_image() -> None:
    with pytest.raises(ValueError, match=r"image_size \(60, 60\) must be divisible by .* = 4 x 2 = 8"):
        WAMConfig(image_size=(60, 60), autoencoder=AutoencoderConfig(downsample=4, token_patch=2))
    WAMConfig(image_size=(60, 60), latent="pooled_pixels", latent_resolution=15, latent_patch=5)  # pooling: fine


def test_pooled_pixels_are_patch_means() -> None:
    x = torch.rand(1, 1, 3, 8, 8)
    tokens = PooledPixelLatents(4, 2).encode(x)  # (1, 1, 4, 12)
    pooled = torch.nn.functional.avg_pool2d(x[0], 2)[0]  # (3, 4, 4)
    assert torch.allclose(tokens[0, 0, 0].reshape(3, 2, 2), (pooled[:, :2, :2] - 0.5) * 2.0)
