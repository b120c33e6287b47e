# SPDX-License-Identifier: Apache-2.0
"""The VAPOR baseline (kse.net.vapor, kse.net.mixture_fit): the sample -> K = 3 mixture fit against
a known mixture, the mixture rows about a fix against kse's own rotation, the regressor on toy
problems (a position written into the image; one image seen at two places), its bad input and
its isolation from the global RNGs. The experiment's VAPOR row: tests/python/test_experiment.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

from kse import _core
from kse.net.mixture_fit import fit_gmm, params_about
from kse.net.vapor import VaporConfig, load_vapor, train_vapor

TRUE_W = np.array([0.5, 0.3, 0.2])
TRUE_MU = np.array([[0.0, 0.0], [40.0, 5.0], [-25.0, 30.0]])
TRUE_COV = np.array(
    [
        [[4.0, 1.5], [1.5, 2.0]],
        [[1.0, 0.0], [0.0, 9.0]],
        [[6.0, -2.0], [-2.0, 3.0]],
    ]
)


def _draw(n_sets: int, s: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.empty((n_sets, s, 2))
    for i in range(n_sets):
        k = rng.choice(3, size=s, p=TRUE_W)
        for j in range(3):
            sel = k == j
            out[i, sel] = rng.multivariate_normal(TRUE_MU[j], TRUE_COV[j], sel.sum())
    return out


def test_fit_recovers_a_known_three_component_mixture() -> None:
    x = _draw(4, 6000, seed=1)
    fit = fit_gmm(x, k=3, floor_sigma=0.1, seed=0)
    assert fit.weights.shape == (4, 3) and fit.means.shape == (4, 3, 2)
    np.testing.assert_allclose(fit.weights.sum(axis=1), 1.0, atol=1e-12)
    for i in range(4):
        # match the fitted components to the true ones by their means
        cost = np.linalg.norm(fit.means[i][:, None] - TRUE_MU[None], axis=2)
        rows, cols = linear_sum_assignment(cost)
        order = rows[np.argsort(cols)]
        # standard errors with ~1200-3000 samples per component: weights ~0.007, means ~0.06 m
        np.testing.assert_allclose(fit.weights[i, order], TRUE_W, atol=0.03)
        np.testing.assert_allclose(fit.means[i, order], TRUE_MU, atol=0.3)
        np.testing.assert_allclose(fit.covs[i, order], TRUE_COV, atol=0.1 * TRUE_COV.max())
        for j in range(3):  # each covariance within ~10 % (Frobenius) of the truth
            rel = np.linalg.norm(fit.covs[i, order[j]] - TRUE_COV[j]) / np.linalg.norm(TRUE_COV[j])
            assert rel < 0.1
    # the fitted mixture explains the samples as well as the truth does (mean log-likelihood)
    truth = np.log(sum(TRUE_W[j] * _gauss(x, TRUE_MU[j], TRUE_COV[j]) for j in range(3))).mean(
        axis=1
    )
    assert np.all(fit.loglik >= truth - 1e-9)  # EM maximises the sample likelihood
    assert np.all(fit.loglik - truth < 0.01)


def _gauss(x: np.ndarray, mu: np.ndarray, cov: np.ndarray) -> np.ndarray:
    d = x - mu
    inv = np.linalg.inv(cov)
    m2 = np.einsum("...i,ij,...j->...", d, inv, d)
    return np.exp(-0.5 * m2) / (2 * np.pi * np.sqrt(np.linalg.det(cov)))


def test_fit_is_deterministic_and_floors_the_covariances() -> None:
    x = _draw(2, 500, seed=2)
    a, b = fit_gmm(x, seed=5), fit_gmm(x, seed=5)
    for f in ("weights", "means", "covs", "resp", "loglik"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    # a tight cluster (sigma 0.1 m) is fitted no sharper than the floor (1 m)
    tight = np.random.default_rng(3).normal(0.0, 0.1, (1, 300, 2)) + [100.0, -50.0]
    fit = fit_gmm(tight, k=3, floor_sigma=1.0)
    lam = np.linalg.eigvalsh(fit.covs)
    np.testing.assert_allclose(lam, 1.0, rtol=1e-9)  # every eigenvalue raised to 1 m^2
    # identical samples: floor-sized components on the point, no singular fit
    same = np.tile([[3.0, 4.0]], (1, 64, 1))
    fit = fit_gmm(same, k=3, floor_sigma=2.0)
    np.testing.assert_allclose(fit.means, np.broadcast_to([3.0, 4.0], (1, 3, 2)), atol=1e-12)
    np.testing.assert_allclose(fit.covs, np.broadcast_to(4.0 * np.eye(2), (1, 3, 2, 2)))
    assert np.all(np.isfinite(fit.loglik))


def test_params_about_matches_kse_rotation() -> None:
    """Rows about the fix, turned back into inertial covariances by kse's C++ (car frame ->
    inertial, docs/design.md), equal Sigma_k + (mu_k - fix)(mu_k - fix)^T."""
    rng = np.random.default_rng(4)
    n, k = 5, 3
    w = rng.dirichlet(np.ones(k), n)
    mu = rng.normal(0, 20, (n, k, 2))
    a = rng.normal(0, 2, (n, k, 2, 2))
    cov = a @ np.swapaxes(a, -1, -2) + np.eye(2)
    fix = mu[:, 0] + rng.normal(0, 1, (n, 2))
    heading = rng.uniform(-np.pi, np.pi, n)
    rows = params_about(w, mu, cov, fix, heading)
    assert rows.shape == (n, k, 4)
    np.testing.assert_allclose(rows[..., 0], w / w.sum(1, keepdims=True))
    inertial = np.asarray(_core.car_to_inertial_batch(rows, heading))  # (n, k, 2, 2)
    d = mu - fix[:, None]
    want = cov + d[..., :, None] * d[..., None, :]
    np.testing.assert_allclose(inertial, want, rtol=1e-9, atol=1e-9)
    # heading 0 (east): the car's forward axis y is east, its lateral x is south
    one = params_about(
        np.ones((1, 1)), np.zeros((1, 1, 2)), np.diag([9.0, 1.0])[None, None], np.zeros((1, 2)),
        np.zeros(1),
    )  # fmt: skip
    np.testing.assert_allclose(one[0, 0], [1.0, 1.0, 3.0, 0.0], atol=1e-12)


def _tiny(**kw: object) -> VaporConfig:
    base: dict[str, object] = {
        "image_size": [16, 16],
        "width": 8,
        "feature_dim": 32,
        "latent_dim": 4,
        "hypotheses": 16,
        "batch_size": 32,
        "lr": 3e-3,
        "weight_decay": 0.0,
        "augment": False,
        "samples": 64,
        "epochs": 40,
    }
    base.update(kw)
    return VaporConfig(**base)  # type: ignore[arg-type]


def _grid_images() -> tuple[np.ndarray, np.ndarray]:
    """100 places on a 10 x 10 grid (10 m apart), each image a bright 2 x 2 block at the
    place's grid cell: the position is written into the image."""
    ix, iy = np.meshgrid(np.arange(10), np.arange(10))
    ix, iy = ix.ravel(), iy.ravel()
    imgs = np.full((100, 16, 16, 3), 20, np.uint8)
    for n, (a, b) in enumerate(zip(ix, iy, strict=True)):
        imgs[n, 1 + b : 3 + b, 1 + a : 3 + a] = 230
    return imgs, np.stack([ix * 10.0, iy * 10.0], 1) + [500.0, -200.0]


@pytest.mark.parametrize("objective", ["energy", "wta"])
def test_regressor_learns_a_position_written_in_the_image(objective: str) -> None:
    imgs, pos = _grid_images()
    reps = 3
    imgs_t, pos_t = np.tile(imgs, (reps, 1, 1, 1)), np.tile(pos, (reps, 1))
    reg, hist = train_vapor(imgs_t, pos_t, np.zeros(len(pos_t)), _tiny(objective=objective))
    assert hist[-1] < 0.3 * hist[0]
    samples, _ = reg.sample(imgs, seed=1)
    assert samples.shape == (100, 64, 2)
    chance = np.mean(np.linalg.norm(pos - pos.mean(0), axis=1))  # ~38 m
    best = np.min(np.linalg.norm(samples - pos[:, None], axis=2), axis=1)
    assert np.median(best) < 0.1 * chance
    if objective == "energy":  # samples of the predictive distribution: the fix is good too
        fix = reg.predict(imgs, seed=1).fix_xy
        assert np.median(np.linalg.norm(fix - pos, axis=1)) < 0.25 * chance


@pytest.mark.parametrize("objective", ["energy", "wta"])
def test_one_image_at_two_places_gives_hypotheses_at_both(objective: str) -> None:
    """Image A was seen at P1 and P2 (an aliased place), image B only at P3: A's hypotheses
    cover both places and B's sit at P3; with the energy score (a proper scoring rule, so the
    samples follow the 50 / 50 ambiguity) the fitted K = 3 mixture puts weight on both places.
    (Relaxed WTA's hypotheses cover the modes without following their probabilities.)"""
    a = np.full((16, 16, 3), 30, np.uint8)
    a[4:8, 4:12] = 220
    b = np.full((16, 16, 3), 200, np.uint8)
    b[8:14, 2:6] = 10
    p1, p2, p3 = np.array([0.0, 0.0]), np.array([120.0, 0.0]), np.array([60.0, 90.0])
    imgs = np.stack([a, a, b] * 40)
    pos = np.stack([p1, p2, p3] * 40)
    cfg = _tiny(objective=objective, epochs=120, samples=512)
    reg, _ = train_vapor(imgs, pos, np.zeros(len(pos)), cfg)
    pred = reg.predict(np.stack([a, b]), seed=3)
    s = pred.samples
    near = lambda i, p: np.mean(np.linalg.norm(s[i] - p, axis=1) < 20.0)  # noqa: E731
    assert near(0, p1) > 0.2 and near(0, p2) > 0.2
    assert near(1, p3) > 0.95
    assert np.linalg.norm(pred.fix_xy[1] - p3) < 5.0
    if objective == "energy":
        # a continuous map from z bridges the two places with a few samples, most sit on them
        assert near(0, p1) + near(0, p2) > 0.75
        mu, w = pred.gmm.means[0], pred.gmm.weights[0]
        for p in (p1, p2):
            assert w[np.linalg.norm(mu - p, axis=1) < 5.0].sum() > 0.15
    else:  # the relaxed term pulls the losing hypotheses to the places' mean: many sit there
        assert near(0, p1) + near(0, p2) > 0.4


def test_training_leaves_the_global_rngs_alone(tmp_path) -> None:  # type: ignore[no-untyped-def]
    imgs, pos = _grid_images()
    torch.manual_seed(123)
    np.random.seed(7)
    t_state, n_state = torch.get_rng_state(), np.random.get_state()
    cfg = _tiny(epochs=2)
    reg, hist = train_vapor(imgs, pos, np.zeros(100), cfg, seed=11)
    assert torch.equal(torch.get_rng_state(), t_state)
    assert np.array_equal(np.random.get_state()[1], n_state[1])
    # same seed: the same weights and the same samples; saved and loaded: the same samples
    reg2, hist2 = train_vapor(imgs, pos, np.zeros(100), cfg, seed=11)
    assert hist == hist2
    s1, h1 = reg.sample(imgs[:5], seed=2)
    np.testing.assert_array_equal(s1, reg2.sample(imgs[:5], seed=2)[0])
    reg.save(tmp_path / "v.pt")
    s3, h3 = load_vapor(tmp_path / "v.pt").sample(imgs[:5], seed=2)
    np.testing.assert_array_equal(s1, s3)
    np.testing.assert_array_equal(h1, h3)


def test_bad_input_names_the_argument(tmp_path) -> None:  # type: ignore[no-untyped-def]
    cfg = _tiny(epochs=1)
    imgs, pos = _grid_images()
    with pytest.raises(ValueError, match="images: must hold at least one image"):
        train_vapor(imgs[:0], pos[:0], np.zeros(0), cfg)
    with pytest.raises(ValueError, match=r"positions: must have shape \(100, 2\)"):
        train_vapor(imgs, pos[:99], np.zeros(100), cfg)
    with pytest.raises(ValueError, match=r"headings: must have shape \(100,\)"):
        train_vapor(imgs, pos, np.zeros(3), cfg)
    with pytest.raises(ValueError, match=r"images: must have shape \(N, 16, 16, 3\)"):
        train_vapor(imgs[:, :8], pos, np.zeros(100), cfg)
    with pytest.raises(ValueError, match="images: must be uint8"):
        train_vapor(imgs.astype(np.float32), pos, np.zeros(100), cfg)
    with pytest.raises(ValueError, match="positions, headings: must be finite"):
        train_vapor(imgs, np.where(pos > 560, np.nan, pos), np.zeros(100), cfg)
    with pytest.raises(ValueError, match=r"vapor_options: unknown keys \['epoch'\]"):
        VaporConfig.from_dict({"epoch": 3})
    with pytest.raises(ValueError, match="vapor_options.objective"):
        VaporConfig.from_dict({"objective": "elbo"})
    with pytest.raises(ValueError, match="samples: must hold at least one sample set"):
        fit_gmm(np.zeros((0, 10, 2)))
    with pytest.raises(ValueError, match=r"samples: must have shape \(N, S, 2\)"):
        fit_gmm(np.zeros((4, 10)))
    with pytest.raises(ValueError, match="samples: need at least k = 3"):
        fit_gmm(np.zeros((4, 2, 2)))
    with pytest.raises(ValueError, match="floor_sigma"):
        fit_gmm(np.zeros((1, 10, 2)), floor_sigma=0.0)
    with pytest.raises(ValueError, match=r"fix: must have shape \(1, 2\)"):
        params_about(np.ones((1, 1)), np.zeros((1, 1, 2)), np.eye(2)[None, None],
                     np.zeros(2), np.zeros(1))  # fmt: skip
    with pytest.raises(ValueError, match="not a kse-vapor file"):
        torch.save({"x": 1}, tmp_path / "bad.pt")
        load_vapor(tmp_path / "bad.pt")
