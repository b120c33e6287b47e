# SPDX-License-Identifier: Apache-2.0
"""The shape of the bindings (issue 14): the named enums, the nested TrackConfig (repr, to_dict,
with_overrides), the bound GaussianSumFilter against the SquareRootUkf, and the array
conversions (copies out, ValueError naming the argument in)."""

import math
import os
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

import kse
from kse import _core
from kse.experiment import ExperimentConfig, track_config

# The names the documentation and the paper's Table I use (independent of kse/names.h).
NAMES = {
    "FilterKind": ["spf", "gsf"],
    "GatingMode": ["none", "chi2", "gm", "mixture_chi2"],
    "MergeCriterion": ["runnalls", "salmond"],
}


# ---- enums ----------------------------------------------------------------------------------


@pytest.mark.parametrize("enum_name", sorted(NAMES))
def test_enum_members_are_the_canonical_names(enum_name: str) -> None:
    enum = getattr(_core, enum_name)
    assert list(enum.__members__) == NAMES[enum_name]
    for name in NAMES[enum_name]:
        member = enum.__members__[name]
        assert enum(name) == member and str(member) == name and f"{member}" == name
        assert member == name and not (member != name) and hash(member) == hash(name)
        assert {name: 1}[member] == 1
        others = [n for n in NAMES[enum_name] if n != name]
        assert all(member != o for o in others)
    with pytest.raises(ValueError, match=r"must be '.*', got 'bogus'"):
        enum("bogus")


def test_config_fields_are_enums_that_compare_as_names() -> None:
    cfg = kse.TrackConfig(
        filter="gsf", gating=kse.GatingMode.mixture_chi2, gsf={"merge": "salmond"}
    )
    assert cfg.filter == "gsf" and cfg.filter == kse.FilterKind.gsf
    assert isinstance(cfg.gating, kse.GatingMode) and str(cfg.gating) == "mixture_chi2"
    assert cfg.gsf.merge == "salmond" and kse.GsfOptions(merge="salmond").merge == "salmond"
    cfg.gating = "chi2"
    assert cfg.gating == kse.GatingMode.chi2
    with pytest.raises(ValueError, match="gating: must be 'none', 'chi2', 'gm' or 'mixture_chi2'"):
        cfg.gating = "maybe"
    with pytest.raises(ValueError, match="filter: must be 'spf' or 'gsf', got 'ekf'"):
        kse.TrackConfig(filter="ekf")


def test_kse_track_app_offers_the_canonical_names() -> None:
    build = os.environ.get("KSE_BUILD_DIR")
    if not build or not (Path(build) / "kse_track").is_file():
        pytest.skip("KSE_BUILD_DIR with apps/kse_track not available")
    exe = str(Path(build) / "kse_track")
    usage = subprocess.run([exe, "--help"], capture_output=True, text=True, check=True).stdout
    assert "--filter spf|gsf" in usage and "--gating none|chi2|gm|mixture_chi2" in usage
    assert "--merge runnalls|salmond" in usage
    bad = subprocess.run(
        [exe, "a.csv", "b.csv", "--gating", "maybe"], capture_output=True, text=True
    )
    assert bad.returncode == 2
    assert "gating: must be 'none', 'chi2', 'gm' or 'mixture_chi2', got 'maybe'" in bad.stderr


def test_cli_choices_come_from_the_enums() -> None:
    import argparse

    from kse.cli.track import register_track

    parser = argparse.ArgumentParser()
    register_track(parser.add_subparsers())
    args = parser.parse_args(["track", "in.csv", "out.csv", "--gating", "mixture_chi2"])
    assert args.gating == "mixture_chi2"
    with pytest.raises(SystemExit):
        parser.parse_args(["track", "in.csv", "out.csv", "--filter", "ekf"])


# ---- TrackConfig ------------------------------------------------------------------------------


def _odd_config() -> kse.TrackConfig:
    """Every field away from its default, with values whose decimal form is not short."""
    return kse.TrackConfig(
        filter="gsf",
        gating="mixture_chi2",
        reject_level=0.025,
        process_noise=kse.CtrvNoise(sigma_accel=1 / 3, sigma_yaw_accel=0.1, yaw_rate_tau=7.5),
        sigma_points={"alpha": 0.3, "beta": 1.5, "kappa": 0.1},
        gsf={"max_components": 4, "prune_weight": 1e-7, "merge": "salmond"},
        initial_state=[1.0, -2.0, math.pi / 7, 9.5, 0.01],
        initial_cov=np.diag([1.0, 2.0, 0.1, 0.5, 1e-3]),
        init_sigma_position=3.0,
        init_sigma_heading=0.25,
        init_sigma_speed=1.5,
        init_sigma_yaw_rate=0.2,
        init_baseline=4.0,
        init_window=9.0,
        max_predict_dt=0.1,
        reinit_gap=math.inf,
        canonical_speed=False,
        error_share=0.4,
        error_tau=math.inf,
        error_max_sigma=2.5,
        lost_rejections=7,
        max_speed=44.0,
    )


def test_repr_is_the_nested_constructor_call_and_round_trips() -> None:
    cfg = _odd_config()
    text = repr(cfg)
    assert text.startswith("TrackConfig(filter='gsf', gating='mixture_chi2', reject_level=0.025,")
    assert "process_noise=CtrvNoise(sigma_accel=0.3333333333333333," in text
    assert "gsf=GsfOptions(max_components=4, prune_weight=1e-07, merge='salmond')" in text
    assert "reinit_gap=float('inf')" in text
    back = eval(text, vars(kse))  # noqa: S307 - the repr is meant to be eval-able
    assert repr(back) == text
    assert back.to_dict() == cfg.to_dict()
    assert back.process_noise.sigma_accel == 1 / 3  # exactly, not to 6 digits
    np.testing.assert_array_equal(back.initial_cov, np.diag([1.0, 2.0, 0.1, 0.5, 1e-3]))
    default = kse.TrackConfig()
    assert eval(repr(default), vars(kse)).to_dict() == default.to_dict()  # noqa: S307


def test_to_dict_mirrors_the_struct() -> None:
    d = _odd_config().to_dict()
    assert d["filter"] == "gsf" and type(d["filter"]) is str
    assert d["sigma_points"] == {"alpha": 0.3, "beta": 1.5, "kappa": 0.1}
    assert d["gsf"] == {"max_components": 4, "prune_weight": 1e-7, "merge": "salmond"}
    assert d["initial_state"][2] == math.pi / 7 and len(d["initial_cov"]) == 5
    assert kse.TrackConfig().to_dict()["initial_state"] is None
    assert kse.TrackConfig(**d).to_dict() == d  # a dict of the constructor's own shape


def test_nested_arguments_take_objects_or_dicts_alike() -> None:
    a = kse.TrackConfig(
        process_noise=kse.CtrvNoise(sigma_accel=0.5), gsf=kse.GsfOptions(max_components=2)
    )
    b = kse.TrackConfig(process_noise={"sigma_accel": 0.5}, gsf={"max_components": 2})
    assert a.to_dict() == b.to_dict()
    assert b.process_noise.sigma_yaw_accel == kse.CtrvNoise().sigma_yaw_accel  # default kept
    b.process_noise.sigma_accel = 0.75  # attributes are the nested struct, not a copy
    assert b.process_noise.sigma_accel == 0.75
    b.sigma_points = {"kappa": 1.0}
    assert (b.sigma_points.alpha, b.sigma_points.kappa) == (0.5, 1.0)


def test_flat_keywords_are_rejected_naming_the_key() -> None:
    with pytest.raises(ValueError, match="sigma_accel: unknown key; expected one of filter, "):
        kse.TrackConfig(sigma_accel=1.0)


def test_with_overrides_sets_nested_fields_on_a_copy() -> None:
    cfg = kse.TrackConfig(filter="gsf")
    new = cfg.with_overrides(
        {
            "sigma_points": {"alpha": 0.3},
            "gsf": {"merge": "salmond"},
            "reinit_gap": 7,
            "gating": "gm",
        }
    )
    assert new.sigma_points.alpha == 0.3 and new.sigma_points.beta == 2.0
    assert new.gsf.merge == "salmond" and new.gsf.max_components == 6
    assert new.reinit_gap == 7.0 and new.gating == "gm" and new.filter == "gsf"
    assert cfg.sigma_points.alpha == 0.5 and cfg.gsf.merge == "runnalls"  # the original stays
    assert cfg.with_overrides({}).to_dict() == cfg.to_dict()


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            {"sigma_points": {"alfa": 0.3}},
            "track.sigma_points.alfa: unknown key; expected one of alpha, beta, kappa",
        ),
        ({"alpha": 0.3}, "track.alpha: unknown key; expected one of filter, gating, "),
        (
            {"sigma_points": {"alpha": "0.3"}},
            "track.sigma_points.alpha: must be a number, got '0.3'",
        ),
        ({"gsf": {"max_components": 2.5}}, "track.gsf.max_components: must be an integer, got 2.5"),
        ({"gsf": {"merge": "nearest"}}, "track.gsf.merge: must be 'runnalls' or 'salmond', got"),
        ({"gsf": 3}, "track.gsf: must be a GsfOptions or a dict, got 3"),
        ({"process_noise": {"sigma_accel": -1.0}}, "track.process_noise.sigma_accel: must be >= 0"),
        ({"filter": 1}, "track.filter: must be a FilterKind or one of spf, gsf, got 1"),
        ({"canonical_speed": "yes"}, "track.canonical_speed: must be True or False"),
        ({"initial_state": [0.0, 1.0]}, "track.initial_state: must have shape (5,), got (2,)"),
    ],
)
def test_with_overrides_errors_name_the_key_path(overrides: dict, message: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(ValueError, match=re.escape(message)):
        kse.TrackConfig().with_overrides(overrides)


def test_experiment_track_overrides_are_nested() -> None:
    spec = {"filter": "gsf", "gating": "gm", "level": 0.01, "mixture": "k3"}
    cfg = ExperimentConfig(track={"sigma_points": {"alpha": 0.3}, "gsf": {"max_components": 3}})
    tc = track_config(spec, cfg)
    assert (tc.filter, tc.gating, tc.reject_level) == ("gsf", "gm", 0.01)
    assert tc.sigma_points.alpha == 0.3 and tc.gsf.max_components == 3
    with pytest.raises(ValueError, match="track.sigma_points.alfa: unknown key"):
        track_config(spec, ExperimentConfig(track={"sigma_points": {"alfa": 0.3}}))


def test_round_tripped_config_filters_identically(rng: np.random.Generator) -> None:
    n = 60
    t = np.arange(n) * 0.1
    truth = np.c_[8.0 * t, 0.5 * t]
    fixes = truth + rng.normal(0.0, 1.0, truth.shape)
    mix = np.tile(np.array([[0.7, 1.0, 1.0, 0.1], [0.3, 3.0, 2.0, -0.2]]), (n, 1, 1))
    cfg = _odd_config().with_overrides({"initial_state": None, "initial_cov": None})
    a = kse.run_track(t, fixes, mix, cfg, ground_truth=truth)
    b = kse.run_track(t, fixes, mix, eval(repr(cfg), vars(kse)), ground_truth=truth)  # noqa: S307
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.covs, b.covs)


# ---- GaussianSumFilter --------------------------------------------------------------------------

S0 = np.array([1.0, 2.0, 0.3, 8.0, 0.05])
P0 = np.diag([4.0, 4.0, 0.1, 1.0, 0.01])
NOISE = kse.CtrvNoise(sigma_accel=0.7, sigma_yaw_accel=0.1)


def test_one_component_gsf_is_the_square_root_ukf(rng: np.random.Generator) -> None:
    params = kse.SigmaPointParams(alpha=0.4)
    ukf = kse.SquareRootUkf(S0, P0, params)
    gsf = kse.GaussianSumFilter(S0, P0, params, kse.GsfOptions(max_components=1))
    for step in range(20):
        ukf.predict(0.1, NOISE)
        gsf.predict(0.1, NOISE)
        if step % 3 == 2:
            continue  # no fix
        r = np.array([[1.5, 0.2], [0.2, 0.9]])
        z = ukf.state[:2] + rng.normal(0.0, 1.0, 2)
        info = ukf.update(z, r)
        log_l = gsf.update(z, kse.Gmm2(weights=[1.0], covs=[r]))
        assert log_l == pytest.approx(info.log_likelihood, abs=1e-12)
    assert len(gsf) == 1 and gsf.size == 1
    np.testing.assert_allclose(gsf.mean, ukf.state, rtol=0, atol=1e-12)
    np.testing.assert_allclose(gsf.cov, ukf.cov, rtol=0, atol=1e-12)
    (comp,) = gsf.components
    assert comp.weight == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(comp.filter.state, ukf.state, rtol=0, atol=1e-12)


def test_gsf_bank_weights_and_moments(rng: np.random.Generator) -> None:
    gsf = kse.GaussianSumFilter(S0, P0, options=kse.GsfOptions(max_components=4, prune_weight=0.0))
    noise = kse.Gmm2(weights=[0.6, 0.3, 0.1], covs=[np.eye(2), 4 * np.eye(2), 25 * np.eye(2)])
    for _ in range(6):
        gsf.predict(0.2, NOISE)
        gsf.update(gsf.mean[:2] + rng.normal(0.0, 2.0, 2), noise)
    comps = gsf.components
    w = np.array([c.weight for c in comps])
    assert 1 < len(comps) <= 4 and gsf.merges > 0
    assert w.sum() == pytest.approx(1.0, abs=1e-12) and np.all(w > 0)
    # Moment matching (eq. 9) from the components (theta well inside (-pi, pi): no wrapping).
    means = np.array([c.filter.state for c in comps])
    mean = w @ means
    d = means - mean
    cov = sum(wi * (c.filter.cov + np.outer(di, di)) for wi, c, di in zip(w, comps, d, strict=True))
    np.testing.assert_allclose(gsf.mean, mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(gsf.cov, cov, rtol=1e-9, atol=1e-12)
    m, p = gsf.moments()
    np.testing.assert_array_equal(m, gsf.mean)
    np.testing.assert_array_equal(p, gsf.cov)
    pos = gsf.position_condensed()
    np.testing.assert_allclose(pos.mean, mean[:2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(pos.cov, cov[:2, :2], rtol=1e-9, atol=1e-12)
    mix = gsf.position_mixture()
    np.testing.assert_allclose(mix.weights, w, rtol=0, atol=1e-15)
    assert gsf.counters.numerical_resets == 0


def test_gsf_restore_components_undoes_an_update() -> None:
    gsf = kse.GaussianSumFilter(S0, P0)
    gsf.predict(0.1, NOISE)
    bank, before = gsf.components, gsf.mean
    gsf.update([30.0, -4.0], kse.Gmm2(weights=[0.5, 0.5], covs=[np.eye(2), 9 * np.eye(2)]))
    assert not np.array_equal(gsf.mean, before)
    gsf.restore_components(bank)
    np.testing.assert_array_equal(gsf.mean, before)


def test_gsf_bad_input_names_the_argument() -> None:
    with pytest.raises(ValueError, match=r"state: must have shape \(5,\), got \(4,\)"):
        kse.GaussianSumFilter(np.zeros(4), P0)
    with pytest.raises(ValueError, match="cov: must be finite"):
        kse.GaussianSumFilter(S0, np.full((5, 5), np.nan))
    gsf = kse.GaussianSumFilter(S0, P0)
    with pytest.raises(ValueError, match=r"z: must have shape \(2,\), got \(3,\)"):
        gsf.update([1.0, 2.0, 3.0], kse.Gmm2(weights=[1.0], covs=[np.eye(2)]))


# ---- array conversions --------------------------------------------------------------------------


def test_outputs_are_c_ordered_float64_copies() -> None:
    ukf = kse.SquareRootUkf(S0, P0)
    s, p = ukf.state, ukf.cov
    assert s.shape == (5,) and p.shape == (5, 5) and s.dtype == np.float64
    assert p.flags.c_contiguous and ukf.factor.flags.c_contiguous
    s[0] = 1e9
    p[0, 0] = -1.0
    assert ukf.state[0] == S0[0] and ukf.cov[0, 0] == P0[0, 0]  # the filter is unchanged
    np.testing.assert_array_equal(ukf.factor @ ukf.factor.T, ukf.cov)
    q = kse.ctrv_process_noise(0.3, 0.1, NOISE)
    assert q.shape == (5, 5) and q.flags.c_contiguous


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda f: f.update([1.0, 2.0, 3.0], np.eye(2)), r"z: must have shape \(2,\), got \(3,\)"),
        (lambda f: f.update([1.0, 2.0], np.eye(3)), r"R: must have shape \(2, 2\), got \(3, 3\)"),
        (lambda f: f.update([1.0, np.inf], np.eye(2)), "z: must be finite"),
        (lambda f: f.update("ab", np.eye(2)), "z: must be an array of numbers"),
        (lambda f: f.predict_linear(np.eye(5), np.eye(4)), r"sqrt_q: must have shape \(5, m\)"),
    ],
)
def test_bad_arrays_are_value_errors_naming_the_argument(call, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=message):
        call(kse.SquareRootUkf(S0, P0))
