# SPDX-License-Identifier: Apache-2.0
"""Numerics at the limits (issue 11): finite input of any magnitude gives a finite documented
answer or a ValueError naming the argument, never NaN, a crash or a silent accept. Oracles:
closed forms and scipy.special."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.special as sc

import kse

G2 = kse.Gmm2.from_params(np.array([[0.7, 1.0, 2.0, 0.3], [0.3, 3.0, 5.0, -0.2]]))


@pytest.mark.parametrize("big", [1e154, 1e200, 1e300, 1.7e308])
def test_huge_points_give_limits_not_nan(big: float) -> None:
    x = np.array([big, -big])
    assert G2.log_pdf(x) < -1e300 or G2.log_pdf(x) == -np.inf
    lp = kse.log_pdf_batch(np.array([[[1.0, 1.0, 2.0, 0.5]]]), x[None])
    assert lp[0] < -1e300 or lp[0] == -np.inf
    d2 = kse.mahalanobis2_batch(np.array([[[1.0, 1.0, 2.0, 0.5]]]), x[None])
    assert d2[0] > 1e300
    assert kse.probability_level(kse.Gaussian2(cov=np.eye(2)), x) == 1.0
    assert kse.probability_level(G2, x) == 1.0
    assert kse.probability_level_batch(np.array([[[1.0, 1.0, 2.0, 0.5]]]), x[None])[0] == 1.0


@pytest.mark.parametrize("big", [1e154, 1e200, 1.7e308])
def test_gates_reject_an_absurd_innovation(big: float) -> None:
    nu = np.array([big, big])
    r = kse.chi2_gate(nu, np.eye(2), 0.01)
    assert not np.isnan(r.d2) and r.d2 > 1e300 and r.reject
    g = kse.gm_gate(nu, G2, G2, 0.01)
    assert g.reject and np.isfinite(g.beta_meas) and np.isfinite(g.beta_pred)
    m = kse.mixture_chi2_gate(nu, G2, G2, 0.01)
    assert m.reject and not np.isnan(m.d2)


@pytest.mark.parametrize("gating", ["chi2", "gm", "mixture_chi2"])
@pytest.mark.parametrize("filt", ["spf", "gsf"])
def test_run_track_rejects_one_absurd_fix_instead_of_failing(filt: str, gating: str) -> None:
    n = 60
    t = np.arange(n) * 0.5
    gt = np.c_[np.arange(n) * 5.0, np.zeros(n)]
    fixes = gt + np.random.default_rng(0).normal(0, 1.0, (n, 2))
    fixes[30] = [1e200, -1e200]
    mix = np.tile([[0.8, 1.0, 1.0, 0.0], [0.2, 3.0, 3.0, 0.0]], (n, 1, 1))
    res = kse.run_track(
        t, fixes, mix, kse.TrackConfig(filter=filt, gating=gating, reject_level=0.01), gt
    )
    assert res.rejected[30]
    assert np.isfinite(res.states).all() and res.error[-1] < 5.0


@pytest.mark.parametrize("p", [5e-324, 1e-320, 2.2e-308, 1e-300, 1e-100])
def test_normal_quantile_at_denormal_tails(p: float) -> None:
    z = kse.normal_quantile(p)
    assert np.isfinite(z)
    assert z == pytest.approx(sc.ndtri(p), rel=1e-14)
    g = kse.Gmm1(weights=[1.0], means=[0.0], sigmas=[2.0])
    # Below the smallest normal double the tail mass itself is a denormal with few significant
    # bits, so the threshold (a root of sf(x) = p) holds to ~1e-8 there.
    rel = 1e-8 if p < np.finfo(float).tiny else 1e-12
    assert kse.tail_threshold(g, p) == pytest.approx(-2.0 * sc.ndtri(p), rel=rel)


def test_ctrv_at_the_limits() -> None:
    s = np.array([1.0, 2.0, 0.3, 5.0, 0.2])
    np.testing.assert_array_equal(kse.ctrv_transition(s, 0.0, yaw_rate_tau=3.0), s)
    np.testing.assert_array_equal(kse.ctrv_transition(s, 0.0), s)
    with pytest.raises(ValueError, match="dt: must be finite and >= 0"):
        kse.ctrv_transition(s, -0.1)
    with pytest.raises(ValueError, match="dt: too long"):
        kse.ctrv_transition(s, 1e308)
    noise = kse.CtrvNoise()
    with pytest.raises(ValueError, match="dt: must be finite and >= 0"):
        kse.ctrv_process_noise(0.3, -1.0, noise)
    with pytest.raises(ValueError, match="dt: too long"):
        kse.ctrv_process_noise(0.3, 1e200, noise)
    assert np.isfinite(kse.ctrv_process_noise(0.3, 1e60, noise)).all()


def test_rho_near_one_is_refused_where_it_is_passed() -> None:
    with pytest.raises(ValueError, match=r"params: rho must satisfy \|rho\| <= 1 - 1e-12"):
        kse.Gmm2.from_params(np.array([[1.0, 1.0, 1.0, -(1 - 1e-16)]]))
    n = 10
    mix = np.tile([[1.0, 1.0, 1.0, -(1 - 1e-16)]], (n, 1, 1))
    with pytest.raises(ValueError, match=r"mixtures\[0\]: rho"):
        kse.run_track(np.arange(n) * 1.0, np.c_[np.arange(n), np.zeros(n)], mix)
    mix = np.tile([[1.0, 1e-20, 1.0, 0.0]], (n, 1, 1))
    with pytest.raises(ValueError, match=r"mixtures\[0\]: sigma_x and sigma_y must be >= 1e-06 m"):
        kse.run_track(np.arange(n) * 1.0, np.c_[np.arange(n), np.zeros(n)], mix)
    for sig in (1e-60, 1e60):
        mix = np.tile([[1.0, sig, 1.0, 0.0]], (n, 1, 1))
        with pytest.raises(ValueError, match=r"mixtures\[0\]: sigma_x must lie in"):
            kse.run_track(np.arange(n) * 1.0, np.c_[np.arange(n), np.zeros(n)], mix)


@pytest.mark.parametrize(
    ("call", "pattern"),
    [
        (lambda: G2.sample(10, seed=-1), r"seed: must be an integer in \[0, 2\*\*64 - 1\]"),
        (lambda: G2.sample(10, seed=2**64), r"seed: must be an integer"),
        (lambda: G2.sample(2**31), r"n: must be an integer in"),
        (lambda: G2.sample(1.5), r"n: must be an integer, got 1.5"),
        (
            lambda: kse.GsfOptions(max_components=2**31),
            r"max_components: must be an integer in \[1, 1000\]",
        ),
        (lambda: kse.TrackConfig(gsf={"max_components": 2**31}), r"gsf.max_components"),
        (lambda: kse.TrackConfig(lost_rejections=2**40), r"lost_rejections: must be an integer"),
        (lambda: kse.LookupOptions(window=2**40), r"window: must be an integer"),
        (lambda: kse.chi2_quantile(0.5, nu=2**40), r"nu: must be an integer"),
        (lambda: kse._core.is_dynamic_class(2**40), r"label: must be an integer"),
        (
            lambda: kse.run_track(
                np.arange(3.0),
                np.zeros((3, 2)),
                np.tile([[1.0, 1.0, 1.0, 0.0]], (3, 1, 1)),
                kse.TrackConfig(max_predict_dt=1e-300),
            ),
            r"max_predict_dt: must be >= 1e-4",
        ),
    ],
)
def test_bad_values_are_value_errors_not_type_errors(call, pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        call()


def test_option_fields_set_after_construction_are_checked_where_used() -> None:
    noise = kse.CtrvNoise()
    with pytest.raises(ValueError, match="yaw_rate_tau"):
        noise.yaw_rate_tau = -1.0
        kse.ctrv_process_noise(0.0, 0.1, noise)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        (
            {"image_size_q": (2**32 + 64, 48)},
            r"image_size_q: must hold integers in \[1, 2147483647\]",
        ),
        ({"image_size_q": (64.5, 48)}, r"image_size_q: must hold integers, got dtype float64"),
        (
            {"image_size_q": np.array([True, True])},
            r"image_size_q: must hold integers, got dtype bool",
        ),
        ({"len": 2**40}, r"len: must be an integer in"),
        ({"kp_q": np.zeros((2, 2), complex)}, r"kp_q: must hold real numbers"),
        ({"kp_q": np.full((2, 2), 1e300)}, r"kp_q: must fit in float32"),
    ],
)
def test_build_dkpm_does_not_coerce_silently(kwargs: dict, pattern: str) -> None:
    args = {
        "kp_q": np.zeros((2, 2)),
        "kp_r": np.zeros((2, 2)),
        "scores": np.array([0.5, 0.5]),
        "image_size_q": (64, 48),
        "image_size_r": (64, 48),
        "class_q": np.zeros(2, np.uint8),
        "class_r": np.zeros(2, np.uint8),
        "len": 8,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=pattern):
        kse.build_dkpm(
            args["kp_q"],
            args["kp_r"],
            args["scores"],
            args["image_size_q"],
            args["image_size_r"],
            class_q=args["class_q"],
            class_r=args["class_r"],
            len=args["len"],
        )


def test_build_dkpm_batch_offsets_must_be_integers() -> None:
    with pytest.raises(ValueError, match="match_offsets: must hold integers, got dtype float64"):
        kse.build_dkpm_batch(
            [0, 1.5],
            np.zeros((2, 2)),
            np.zeros((2, 2)),
            np.ones(2) * 0.5,
            np.zeros(2, np.uint8),
            np.zeros(2, np.uint8),
            (64, 48),
            (64, 48),
            len=8,
        )


def test_training_leaves_the_denormal_flag_as_it_found_it() -> None:
    """Training flushes float denormals to zero (speed) but must not leave the process-wide flag
    on: afterwards 5e-324 is still a positive double for numpy and kse._core."""
    from kse.net.model import flush_denormals

    tiny = np.nextafter(0.0, 1.0)
    assert tiny * np.float64(1.0) > 0.0
    with flush_denormals():
        assert tiny * np.float64(1.0) == 0.0
    assert tiny * np.float64(1.0) > 0.0
    assert np.isfinite(kse.normal_quantile(5e-324))


def test_option_rules_are_the_structs_own_on_every_path() -> None:
    """The constructor, the nested overrides and run_track apply the same C++ check() rules."""
    with pytest.raises(ValueError, match=r"^prune_weight: must lie in \[0, 1\), got 1"):
        kse.GsfOptions(prune_weight=1.0)
    with pytest.raises(ValueError, match=r"^track\.gsf\.max_components: must lie in \[1, 1000\]"):
        kse.TrackConfig().with_overrides({"gsf": {"max_components": 5000}}, prefix="track")
    with pytest.raises(ValueError, match=r"^sigma_accel: must be >= 0, got -1"):
        kse.CtrvNoise(sigma_accel=-1.0)
