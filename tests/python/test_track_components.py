# SPDX-License-Identifier: Apache-2.0
"""The Tracker's components from Python (kse.track.components; docs/filters.md "Components"): a
chi2 gate written in Python with scipy gives the rows of gating="chi2" bit for bit; a gate that
rejects everything leaves the prediction alone; an initiator's start is the first initialised
row and its CTRV prediction the next; a policy that never restarts never restarts; the built-ins
given as objects are the default Tracker bit for bit; an exception in a component propagates; a
bad answer, or a checkpoint of a Tracker with a Python component, is a ValueError naming it; a
Tracker keeps its Python components alive."""

from __future__ import annotations

import copy
import gc
import pickle
import re
import weakref
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

import kse
from kse.track import components as comp
from kse.track.components import (
    BuiltinGate,
    BuiltinInitiator,
    BuiltinRestartPolicy,
    Gate,
    GateDecision,
    Initiator,
    InitiatorStart,
    RestartDecision,
    RestartPolicy,
)
from test_tracker import DENSE, GATINGS

DOCS = Path(__file__).resolve().parents[2] / "docs" / "filters.md"


class Chi2Gate(Gate):
    """gating="chi2" in Python: reject when the NIS is not below the chi2_2 quantile."""

    def __init__(self, level: float) -> None:
        super().__init__()
        self.threshold = float(chi2.ppf(1.0 - level, 2))
        self.calls = 0

    def check(self, inp):  # type: ignore[no-untyped-def]
        self.calls += 1
        return GateDecision(not inp.nis <= self.threshold, inp.nis, self.threshold)


class RejectAll(Gate):
    def check(self, inp):  # type: ignore[no-untyped-def]
        return GateDecision(True, inp.nis, 0.0)


class NeverRestart(RestartPolicy):
    def after_gap(self, inp):  # type: ignore[no-untyped-def]
        return False

    def after_fix(self, inp):  # type: ignore[no-untyped-def]
        return RestartDecision()


def drive_rows(tr: kse.Tracker, drive, no_fixes: bool = False):  # type: ignore[no-untyped-def]
    """Every final row of drive (test_tracker's dense drive) through tr, in order."""
    t, fixes, mix = drive[0], drive[1], drive[2]
    for i in range(len(t)):
        fix = None if no_fixes or np.isnan(fixes[i, 0]) else fixes[i]
        tr.step(t[i], fix, mix[i])
    tr.finish()
    rows = tr.pop_final()
    assert [r.index for r in rows] == list(range(len(t)))
    return rows


def assert_same_rows(a, b, thresholds: bool = True) -> None:  # type: ignore[no-untyped-def]
    """States, covariances, NIS, gate statistics bit for bit; every flag equal."""
    for name in ("state", "cov", "nis", "gate_statistic") + (
        ("gate_threshold",) if thresholds else ()
    ):
        got = np.array([getattr(r, name) for r in a])
        np.testing.assert_array_equal(got, np.array([getattr(r, name) for r in b]), strict=True)
    for name in (
        "rejected",
        "initialized",
        "reinit",
        "restarted",
        "restarted_consistent",
        "coasted",
    ):
        assert [getattr(r, name) for r in a] == [getattr(r, name) for r in b], name


@pytest.mark.parametrize("filt", ["spf", "gsf"])
def test_a_python_chi2_gate_is_gating_chi2(filt: str) -> None:
    cfg = kse.TrackConfig(filter=filt, gating="chi2", reject_level=0.01)
    gate = Chi2Gate(0.01)
    for drive in DENSE:
        want = drive_rows(kse.Tracker(cfg), drive)
        got = drive_rows(kse.Tracker(kse.TrackConfig(filter=filt), gate=gate), drive)
        # scipy's quantile may differ from libkse's closed form in the last bit: thresholds apart.
        assert_same_rows(got, want, thresholds=False)
        assert sum(r.rejected for r in want) > 0
    assert gate.calls > 0


@pytest.mark.parametrize("filt", ["spf", "gsf"])
def test_a_gate_that_rejects_everything_leaves_the_prediction(filt: str) -> None:
    t, fixes, mix = DENSE[0][:3]
    s0 = np.array([fixes[0, 0], fixes[0, 1], 0.3, 8.0, 0.0])
    cfg = kse.TrackConfig(filter=filt, initial_state=s0)
    tr = kse.Tracker(cfg, gate=RejectAll(), restart=NeverRestart())
    rows = drive_rows(tr, DENSE[0])
    offered = [r.has_fix for r in rows]  # the start is step 0 (initial_state): every fix
    assert [r.rejected for r in rows] == offered and sum(offered) > 200
    assert tr.counters.n_rejected == tr.counters.n_fixes == sum(offered)
    # The same drive without a fix: the prediction alone, bit for bit.
    alone = drive_rows(kse.Tracker(cfg, restart=NeverRestart()), DENSE[0], no_fixes=True)
    for name in ("state", "cov"):
        got = np.array([getattr(r, name) for r in rows])
        np.testing.assert_array_equal(got, np.array([getattr(r, name) for r in alone]))


class FixedStart(Initiator):
    """Starts at the first fix of the input from N(state, cov)."""

    def __init__(self, state, cov) -> None:  # type: ignore[no-untyped-def]
        super().__init__()
        self.state, self.cov, self.inputs = state, cov, []

    def start(self, inp):  # type: ignore[no-untyped-def]
        self.inputs.append((inp.first_index, inp.end, inp.restart, inp.mixtures.shape))
        first = np.flatnonzero(inp.has_fix)
        if first.size == 0:
            return None  # not yet
        return InitiatorStart(inp.first_index + int(first[0]), self.state, self.cov)


def test_the_initiators_start_is_the_first_row_and_its_prediction_the_next() -> None:
    n = 40
    t = np.arange(n) * 0.1
    fixes = np.c_[8.0 * t, 0.5 * t]
    fixes[[0, 1, 2]] = np.nan  # the start is at step 3; steps 4 and 5 have no fix
    fixes[[4, 5]] = np.nan
    mix = np.array([[1.0, 2.0, 2.0, 0.0]])
    s0 = np.array([2.4, 0.15, 0.06, 8.0, 0.02])
    init = FixedStart(s0, np.diag([1e-12] * 5))
    tr = kse.Tracker(kse.TrackConfig(), initiator=init)
    for i in range(n):
        tr.step(t[i], None if np.isnan(fixes[i, 0]) else fixes[i], mix)
    rows = tr.pop_final()
    assert tr.start_index == 3 and init.inputs[0] == (0, False, False, (1, 1, 4))
    assert [r.initialized for r in rows[:4]] == [False, False, False, True]
    np.testing.assert_array_equal(rows[3].state, s0)
    # Before the start: the start's row (no line fit to bridge with).
    np.testing.assert_array_equal(rows[0].state, s0)
    # Step 4, no fix: the CTRV prediction of the start (its covariance is tiny, so the unscented
    # mean is f(mean) to ~1e-12; a step later the process noise has widened it).
    want = kse.ctrv_transition(s0, t[4] - t[3])
    np.testing.assert_allclose(rows[4].state, want, rtol=0, atol=1e-9)
    assert not np.allclose(rows[4].state, s0)


def test_a_policy_that_never_restarts_never_does() -> None:
    cfg = kse.TrackConfig(lost_rejections=4)
    builtin = kse.Tracker(cfg)
    drive_rows(builtin, DENSE[0])
    assert builtin.counters.n_restarts > 0 and builtin.counters.n_reinit > 0
    tr = kse.Tracker(cfg, restart=NeverRestart())
    rows = drive_rows(tr, DENSE[0])
    assert (tr.counters.n_restarts, tr.counters.n_reinit) == (0, 0)
    assert not any(r.restarted or r.reinit for r in rows)


@pytest.mark.parametrize("filt", ["spf", "gsf"])
@pytest.mark.parametrize(("gating", "level"), GATINGS)
def test_the_builtins_as_objects_are_the_default_tracker(
    filt: str, gating: str, level: float
) -> None:
    cfg = kse.TrackConfig(filter=filt, gating=gating, reject_level=level, lost_rejections=4)
    plain = kse.Tracker(cfg)
    want = drive_rows(plain, DENSE[1])
    objs = {
        "gate": BuiltinGate(),
        "initiator": BuiltinInitiator(),
        "restart": BuiltinRestartPolicy(),
    }
    given = kse.Tracker(cfg, **objs)  # type: ignore[arg-type]
    assert_same_rows(drive_rows(given, DENSE[1]), want)
    assert given.to_bytes() == plain.to_bytes()  # the built-ins are checkpointed as absent
    assert (plain.counters.n_restarts + plain.counters.n_reinit) > 0

    class Wrapped(BuiltinGate):  # a subclass that asks the built-in
        def check(self, inp):  # type: ignore[no-untyped-def]
            return super().check(inp)

    assert_same_rows(drive_rows(kse.Tracker(cfg, gate=Wrapped()), DENSE[1]), want)


class Boom(Exception):
    pass


class BadGate(Gate):
    def check(self, inp):  # type: ignore[no-untyped-def]
        raise Boom(f"the gate failed at step {inp.index}")


class BadInitiator(Initiator):
    def start(self, inp):  # type: ignore[no-untyped-def]
        raise ZeroDivisionError("no start")


class BadPolicy(RestartPolicy):
    def after_gap(self, inp):  # type: ignore[no-untyped-def]
        raise KeyError("no gap today")

    def after_fix(self, inp):  # type: ignore[no-untyped-def]
        return RestartDecision()


@pytest.mark.parametrize(
    ("kw", "exc", "message"),
    [
        ({"gate": BadGate()}, Boom, r"the gate failed at step \d+"),
        ({"initiator": BadInitiator()}, ZeroDivisionError, "no start"),
        ({"restart": BadPolicy()}, KeyError, "no gap today"),
    ],
)
def test_an_exception_in_a_component_propagates(kw, exc, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(exc, match=message):
        drive_rows(kse.Tracker(kse.TrackConfig(), **kw), DENSE[0])


class Returns(Gate):
    """A gate, an initiator or a policy answering `value`."""

    def __init__(self, value) -> None:  # type: ignore[no-untyped-def]
        super().__init__()
        self.value = value

    def check(self, inp):  # type: ignore[no-untyped-def]
        return self.value


class StartReturns(Initiator):
    """At the first fix: value, or value(the fix's step index)."""

    def __init__(self, value) -> None:  # type: ignore[no-untyped-def]
        super().__init__()
        self.value = value

    def start(self, inp):  # type: ignore[no-untyped-def]
        first = np.flatnonzero(inp.has_fix)
        if first.size == 0:
            return None
        i = inp.first_index + int(first[0])
        return self.value(i) if callable(self.value) else self.value


class GapReturns(NeverRestart):
    def __init__(self, value) -> None:  # type: ignore[no-untyped-def]
        super().__init__()
        self.value = value

    def after_gap(self, inp):  # type: ignore[no-untyped-def]
        return self.value


NAN5 = np.full(5, np.nan)
BAD = [
    ({"gate": Returns(True)}, "gate: check() must return a GateDecision, got True"),
    ({"initiator": StartReturns((3, NAN5, np.eye(5)))}, "initiator: start() must return None or"),
    (
        {"initiator": StartReturns(lambda i: InitiatorStart(i, NAN5, np.eye(5)))},
        "initiator: the start's state must be finite",
    ),
    (
        {"initiator": StartReturns(lambda i: InitiatorStart(i, np.ones(5), -np.eye(5)))},
        "initiator: the start's cov must be",
    ),
    (
        {"initiator": StartReturns(lambda i: InitiatorStart(i, np.ones(4), np.eye(5)))},
        r"initiator: state must have shape \(5,\)",
    ),
    (
        {"initiator": StartReturns(lambda i: InitiatorStart(10**6, np.ones(5), np.eye(5)))},
        "initiator: the start's index must be",
    ),
    ({"restart": GapReturns("yes")}, "restart policy: after_gap() must return a bool"),
    ({"gate": 3}, "gate: must be None or a kse.track.components.Gate"),
]


@pytest.mark.parametrize(("kw", "message"), BAD)
def test_a_bad_answer_is_a_value_error_naming_the_component(kw, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=re.escape(message) if "\\" not in message else message):
        drive_rows(kse.Tracker(kse.TrackConfig(), **kw), DENSE[0])


def test_a_base_without_its_method_is_not_implemented() -> None:
    with pytest.raises(NotImplementedError, match="Gate.check"):
        drive_rows(kse.Tracker(kse.TrackConfig(), gate=Gate()), DENSE[0])


@pytest.mark.parametrize(
    ("kw", "name"),
    [
        ({"gate": Chi2Gate(0.01)}, "gate"),
        ({"initiator": FixedStart(np.ones(5), np.eye(5))}, "initiator"),
        ({"restart": NeverRestart()}, "restart policy"),
    ],
)
def test_a_checkpoint_with_a_python_component_is_a_value_error(kw, name: str) -> None:  # type: ignore[no-untyped-def]
    tr = kse.Tracker(kse.TrackConfig(), **kw)
    message = f"to_bytes: a Tracker with a custom {name} cannot be checkpointed"
    for call in (tr.to_bytes, lambda: pickle.dumps(tr)):
        with pytest.raises(ValueError, match=re.escape(message)):
            call()
    twin = copy.copy(tr)  # a copy shares the component
    key = next(iter(kw))
    assert getattr(twin, key) is getattr(tr, key) is kw[key]


def test_the_tracker_keeps_its_python_component_alive() -> None:
    gate = Chi2Gate(0.01)
    ref = weakref.ref(gate)
    tr = kse.Tracker(kse.TrackConfig(), gate=gate)
    del gate
    gc.collect()
    assert ref() is not None
    drive_rows(tr, DENSE[0])
    assert ref().calls > 0  # type: ignore[union-attr]
    del tr
    gc.collect()
    assert ref() is None


def test_the_docs_example_runs() -> None:
    text = DOCS.read_text()
    section = text[text.index("\n## Components") :]
    code = section[
        section.index("```python\n") + 10 : section.index("\n```", section.index("```python"))
    ]
    scope: dict[str, object] = {}
    exec(compile(code, str(DOCS), "exec"), scope)  # noqa: S102 - the docs' own example
    assert scope["rows"][120].rejected  # type: ignore[index]


def test_the_module_exports_the_bound_names() -> None:
    assert set(comp.__all__) == {
        "BuiltinGate",
        "BuiltinInitiator",
        "BuiltinRestartPolicy",
        "GapInput",
        "Gate",
        "GateDecision",
        "GateInput",
        "Initiator",
        "InitiatorInput",
        "InitiatorStart",
        "RestartDecision",
        "RestartInput",
        "RestartPolicy",
    }
    assert all(getattr(comp, n) is getattr(kse._core, n) for n in comp.__all__)
    assert issubclass(BuiltinGate, Gate) and issubclass(BuiltinInitiator, Initiator)
    assert (
        repr(GateDecision(True, 1.0, 2.0)) == "GateDecision(reject=True, statistic=1, threshold=2)"
    )
