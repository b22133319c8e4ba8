"""Spatial-softmax keypoints: coordinates follow a bright spot, and the WAM takes them as context tokens."""

from __future__ import annotations

import torch

from prowam_model.wam.joint_wam import JointWAM, WAMConfig
from prowam_model.wam.keypoints import SpatialSoftmaxKeypoints
from prowam_model.wam.latents import AutoencoderConfig, PooledPixelLatents


def test_expected_coordinates_follow_the_peak_of_the_score_map() -> None:
    net = SpatialSoftmaxKeypoints(in_channels=1, keypoints=1, width=1)
    with torch.no_grad():  # identity features and scores: the keypoint is the soft-argmax of the input
        for conv in (net.features[0], net.features[2]):
            conv.weight.zero_()
            conv.weight[0, 0, 1, 1] = 1.0
            conv.bias.zero_()
        net.scores.weight.fill_(1.0)
        net.scores.bias.zero_()
        net.log_temperature.fill_(-3.0)  # sharp
    cells = torch.zeros(2, 1, 9, 9)
    cells[0, 0, 2, 6] = 5.0  # row 2, column 6
    cells[1, 0, 8, 0] = 5.0  # bottom-left corner
    xy = net(cells)[:, 0, :2]
    grid = torch.linspace(-1, 1, 9)
    assert torch.allclose(xy[0], torch.stack([grid[6], grid[2]]), atol=1e-2)
    assert torch.allclose(xy[1], torch.stack([grid[0], grid[8]]), atol=1e-2)


def test_wam_layout_counts_keypoint_tokens_before_the_current_frame() -> None:
    cfg = WAMConfig(
        dim=32, heads=2, layers=3, keypoints=5, keypoint_width=4, autoencoder=AutoencoderConfig(token_patch=4)
    )
    wam = JointWAM(cfg, action_dim=3, state_dim=2, text_dim=6, progress_dim=8, progress_tokens=2)
    layout = wam.layout(text_len=4)
    assert layout.context == 4 + 1 + 5 + wam.tokens_per_frame  # text, state, keypoints, O_t (no Z_t: routing "hpim")
    assert layout.current_cols == slice(layout.context - wam.tokens_per_frame, layout.context)
    off = JointWAM(WAMConfig(dim=32, heads=2, layers=3, autoencoder=AutoencoderConfig(token_patch=4)), 3, 2, 6, 8, 2)
    assert off.layout(4).context == layout.context - 5 and off.keypoint_net is None


def test_pooled_pixel_cells_are_the_pooled_image() -> None:
    enc = PooledPixelLatents(8, 4)
    frames = torch.rand(3, 1, 3, 16, 16)
    tokens = enc.encode(frames)[:, 0]  # (3, 4, 48)
    cells = enc.token_cells(tokens)  # (3, 3, 8, 8)
    pooled = torch.nn.functional.avg_pool2d(frames[:, 0], 2)
    assert torch.allclose(cells, (pooled - 0.5) * 2.0, atol=1e-6)


def test_progress_routing_hpim_keeps_progress_out_of_the_context() -> None:
    kw = dict(dim=32, heads=2, layers=3, autoencoder=AutoencoderConfig(token_patch=4))
    paper = JointWAM(WAMConfig(progress_routing="hpim", **kw), 3, 2, 6, 8, 2)
    both = JointWAM(WAMConfig(progress_routing="hpim+context", **kw), 3, 2, 6, 8, 2)
    assert paper.progress_in is None and paper.hpim is not None
    assert both.layout(4).context == paper.layout(4).context + 2
    ss_only = JointWAM(WAMConfig(variant="no_hpim", progress_routing="hpim", **kw), 3, 2, 6, 8, 2)
    assert ss_only.progress_in is not None  # "SS-DTPE only": the context is its one pathway
