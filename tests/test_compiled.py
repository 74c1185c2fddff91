"""--compile on (TrainConfig.compile): the observe loop through torch.compile draws the same noise and learns the
same update up to rounding."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from toy_batches import toy_batch

from world_model.learned.rssm import RSSM, RSSMConfig
from world_model.learned.training import TrainConfig, make_adam, train_step

SMALL = RSSMConfig(deter=16, stoch=4, hidden=16, layers=1, embed=16, value=True)
CONFIG = TrainConfig(batch=4, length=8, free_nats_mode="mean", value_expectile=0.7)


def batch(seed: int) -> dict[str, torch.Tensor]:
    return toy_batch(seed, length=8, action_dim=2)


def model() -> RSSM:
    torch.manual_seed(0)
    return RSSM.from_config(SMALL, "proprio", (5,), 2)


def test_noise_drawn_beforehand_is_the_noise_observe_draws() -> None:
    m, b = model(), batch(0)
    embed = m.encoder(m.preprocess(b["obs"]))
    drawn = m.observe(embed, b["action"], embedded=True, generator=torch.Generator().manual_seed(3))
    noise = m.observe_noise(b["action"], generator=torch.Generator().manual_seed(3))
    given = m.observe(embed, b["action"], embedded=True, noise=noise)
    assert all(torch.equal(x, y) for x, y in zip(drawn.states, given.states, strict=True))
    assert m.observe_noise(b["action"], sample=False) is None
    with pytest.raises(AssertionError, match=r"noise must be \[L, B, stoch\] = \[8, 4, 4\]"):
        m.observe(embed, b["action"], embedded=True, noise=noise[:, :2])


@pytest.mark.slow
def test_a_compiled_update_learns_what_the_eager_one_does() -> None:
    """Five updates each way from the same weights and generator: the losses and weights agree to rounding, and the
    generator ends in the same state (the same random numbers were drawn)."""
    runs = []
    for compiled in (False, True):
        m = model()
        config = dataclasses.replace(CONFIG, compile=compiled)
        opt, g = make_adam(m, config), torch.Generator().manual_seed(1)
        losses = [train_step(m, opt, batch(i), config, g)[0]["loss"] for i in range(5)]
        runs.append((losses, m.state_dict(), g.get_state()))
    (eager, w_eager, g_eager), (comp, w_comp, g_comp) = runs
    assert eager == pytest.approx(comp, rel=1e-4), (eager, comp)
    for k in w_eager:
        assert torch.allclose(w_eager[k], w_comp[k], rtol=1e-3, atol=1e-5), k
    assert torch.equal(g_eager, g_comp)
