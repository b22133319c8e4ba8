"""The small-backbone WAM: sampling with the context's keys and values cached equals sampling without."""

from __future__ import annotations

import pytest
import torch
from wam_helpers import random_batch, random_wam


@pytest.mark.parametrize(
    "variant,path",
    [("prowam", "action_future"), ("prowam", "action_visual"), ("prowam", "all_future"), ("joint", "action_future"),
     ("action_only", "action_future"), ("no_hpim", "action_future")],
)  # fmt: skip
def test_kv_cached_sampling_equals_uncached(variant: str, path: str) -> None:
    model = random_wam(variant, path=path).eval()
    batch = random_batch()
    with torch.inference_mode():
        a1, v1, d1 = model.sample(batch, torch.Generator().manual_seed(7), kv_cache=True)
        a2, v2, d2 = model.sample(batch, torch.Generator().manual_seed(7), kv_cache=False)
        a3, _, _ = model.sample(batch, torch.Generator().manual_seed(8), kv_cache=True)
    torch.testing.assert_close(a1, a2, rtol=0, atol=1e-5)
    torch.testing.assert_close(v1, v2, rtol=0, atol=1e-5)
    torch.testing.assert_close(d1, d2)
    assert (a1 - a3).abs().max() > 1e-3  # other noise, another chunk: the comparison can fail


def test_the_cache_records_omega_as_the_uncached_pass() -> None:
    model = random_wam().eval()
    batch = random_batch()
    rec_cached: dict[str, list[torch.Tensor]] = {}
    rec_plain: dict[str, list[torch.Tensor]] = {}
    with torch.inference_mode():
        model.sample(batch, torch.Generator().manual_seed(1), record=rec_cached, kv_cache=True)
        model.sample(batch, torch.Generator().manual_seed(1), record=rec_plain, kv_cache=False)
    assert len(rec_cached["omega"]) == len(rec_plain["omega"]) == model.cfg.layers * model.cfg.flow.infer_steps
    for a, b in zip(rec_cached["omega"], rec_plain["omega"], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
