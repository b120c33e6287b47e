# SPDX-License-Identifier: Apache-2.0
"""KSE-Net: output contract, masked pooling, loss (eq. 16) against scipy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from kse.net.model import (
    KseNet,
    ModelConfig,
    count_flops,
    count_parameters,
    l2_penalty,
    mixture_log_prob,
    mixture_nll,
)


def random_input(b: int, length: int, rng: np.random.Generator):
    x = rng.uniform(0, 1, (b, length, 7)).astype(np.float32)
    x[..., 5:] = rng.choice(np.r_[np.arange(19), 255], (b, length, 2))
    n = rng.integers(0, length + 1, b)
    mask = np.arange(length)[None] < n[:, None]
    x[~mask] = 0
    return torch.from_numpy(x), torch.from_numpy(mask)


def test_output_contract(rng: np.random.Generator) -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(k=3, len=32, point_widths=(16, 32), head_widths=(16,), sigma_floor=0.1)
    net = KseNet(cfg).eval()
    x, m = random_input(20, 32, rng)
    out = net(x, m).detach().numpy()
    assert out.shape == (20, 3, 4)
    np.testing.assert_allclose(out[..., 0].sum(-1), 1.0, rtol=1e-6)
    assert np.all(out[..., 0] > 0)
    assert np.all(out[..., 1:3] > 0.1)
    assert np.all(np.abs(out[..., 3]) < 1)
    # A batch larger than the internal chunk (16 pairs) gives the per-pair results.
    for i in (0, 17, 19):
        one = net(x[i : i + 1], m[i : i + 1]).detach().numpy()[0]
        np.testing.assert_allclose(out[i], one, rtol=1e-5, atol=1e-6)


def test_padding_rows_never_matter_and_rows_are_a_set(rng: np.random.Generator) -> None:
    torch.manual_seed(1)
    net = KseNet(ModelConfig(k=2, len=24, point_widths=(8, 16), head_widths=(8,))).eval()
    x, m = random_input(16, 24, rng)
    m[0] = False  # n_kpm = 0
    base = net(x, m)
    garbage = x.clone()
    garbage[~m] = torch.from_numpy(rng.uniform(-50, 50, (int((~m).sum()), 7)).astype(np.float32))
    torch.testing.assert_close(net(garbage, m), base, rtol=0, atol=0)
    perm = torch.from_numpy(rng.permutation(24))
    torch.testing.assert_close(net(x[:, perm], m[:, perm]), base, rtol=1e-6, atol=1e-6)
    # n_kpm = 0: a defined, finite output (the learned empty embedding), the same for any pad.
    assert torch.isfinite(base[0]).all()
    torch.testing.assert_close(net(garbage[:1] * 3, m[:1]), base[:1], rtol=1e-6, atol=1e-6)


def test_loss_equals_scipy_mixture_log_density(rng: np.random.Generator) -> None:
    b, k = 50, 3
    w = rng.dirichlet(np.ones(k), b)
    sx, sy = rng.uniform(0.2, 5, (b, k)), rng.uniform(0.2, 5, (b, k))
    rho = rng.uniform(-0.95, 0.95, (b, k))
    err = rng.normal(0, 3, (b, 2))
    params = torch.from_numpy(np.stack([w, sx, sy, rho], -1))
    got = mixture_log_prob(params, torch.from_numpy(err)).numpy()
    want = np.empty(b)
    for i in range(b):
        comps = []
        for j in range(k):
            c = sx[i, j] * sy[i, j] * rho[i, j]
            cov = [[sx[i, j] ** 2, c], [c, sy[i, j] ** 2]]
            comps.append(np.log(w[i, j]) + multivariate_normal(np.zeros(2), cov).logpdf(err[i]))
        want[i] = logsumexp(comps)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert float(mixture_nll(params, torch.from_numpy(err))) == pytest.approx(-want.mean())


def test_l2_penalty_is_phi_kse_without_the_encoding_table() -> None:
    net = KseNet(ModelConfig(k=1, len=8, point_widths=(4,), head_widths=()))
    want = sum(float((p.detach() ** 2).sum()) for n, p in net.named_parameters() if n != "se")
    assert float(l2_penalty(net).detach()) == pytest.approx(want, rel=1e-6)
    with torch.no_grad():
        net.se.add_(100.0)
    assert float(l2_penalty(net).detach()) == pytest.approx(want, rel=1e-6)


def test_semantic_table_gets_gradients(rng: np.random.Generator) -> None:
    net = KseNet(ModelConfig(k=1, len=16, point_widths=(8,), head_widths=(8,)))
    x, m = random_input(8, 16, rng)
    m[:, 0] = True
    mixture_nll(net(x, m), torch.ones(8, 2)).backward()
    assert net.se.grad is not None and float(net.se.grad.abs().sum()) > 0


def test_default_size_matches_closed_form() -> None:
    cfg = ModelConfig()
    dims = [7, 64, 128, 256]
    point = sum((a + 1) * b for a, b in zip(dims, dims[1:], strict=False))
    head_dims = [2 * 256 + 1, 128, 64, 4 * 3]
    head = sum((a + 1) * b for a, b in zip(head_dims, head_dims[1:], strict=False))
    assert count_parameters(KseNet(cfg)) == point + head + 20 + 2 * 256
    macs = 256 * (7 * 64 + 64 * 128 + 128 * 256) + (513 * 128 + 128 * 64 + 64 * 12)
    assert count_flops(cfg) == 2 * macs


def test_bad_config_raises() -> None:
    with pytest.raises(ValueError, match="k must be"):
        ModelConfig(k=0)
    with pytest.raises(ValueError, match="sigma_floor"):
        ModelConfig(sigma_floor=0)
    with pytest.raises(ValueError, match="rho_max"):
        ModelConfig(rho_max=1.0)
