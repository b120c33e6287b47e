# SPDX-License-Identifier: Apache-2.0
"""The swappable parts of ``kse.Tracker`` (kse/track_components.h, docs/filters.md
"Components"): the gate that rejects fixes, the initiator that (re)starts the filter from the
fixes, and the restart policy that says when it restarts. Subclass a base in Python and give the
object to the Tracker; an absent one is the built-in of the TrackConfig::

    from scipy.stats import chi2
    import kse
    from kse.track.components import Gate, GateDecision

    class Chi2Gate(Gate):
        def __init__(self, level: float) -> None:
            super().__init__()  # required: it makes the C++ half of the object
            self.threshold = float(chi2.ppf(1.0 - level, 2))

        def check(self, inp):  # inp: GateInput (fix, innovation, nis, predicted, noise, ...)
            return GateDecision(not inp.nis <= self.threshold, inp.nis, self.threshold)

    tr = kse.Tracker(kse.TrackConfig(), gate=Chi2Gate(0.01))

``Gate.check(inp: GateInput) -> GateDecision``: the fix, its innovation ``nu``, its NIS, the
predicted measurement (``Gaussian2`` for the SPF, ``Gmm2`` for the GSF), the fix's zero-mean
noise mixture in the inertial frame (``Gmm2``), the step's time and index and the Tracker's
config. The speed bound (``max_speed``) still applies to an accepted fix.

``Initiator.start(inp: InitiatorInput) -> InitiatorStart | None``: the steps of a pending start
(``first_index``, ``t``, ``fixes`` (NaN rows without a fix), ``has_fix``, ``mixtures`` (n, K, 4)
car-frame rows, ``end``, ``restart``); None = not yet (asked again at the next step; at the end
of the drive: no start). ``InitiatorStart(index, state, cov)`` starts the filter at step
``index`` (a step with a fix; its fix counts as used) from N(state, cov). Not asked with
``TrackConfig.initial_state``, nor for the restart from consistent suspect fixes.

``RestartPolicy.after_gap(inp: GapInput) -> bool`` (asked at every step after the start while no
restart is pending, ``inp.dt`` the time since the previous step: True = a new start from the
fixes at and after it; the built-in: ``dt > reinit_gap``) and
``RestartPolicy.after_fix(inp: RestartInput) -> RestartDecision`` (``from_run``: try the restart
from the line through the run of suspect fixes; ``search``: a lost-track restart from the next
fixes).

``BuiltinGate``, ``BuiltinInitiator`` and ``BuiltinRestartPolicy`` are today's behaviour of the
TrackConfig as objects: a Tracker given them gives the default Tracker's rows bit for bit, and a
subclass may call ``super().check(inp)`` etc. and change the answer.

Rules: a Python component's exception propagates out of ``Tracker.step`` / ``finish`` unchanged
(then ``reset()`` the Tracker); a wrong return type, or a start that is not finite, symmetric
positive definite or not at a step with a fix, is a ValueError naming the component. A copy of
the Tracker shares its components; ``to_bytes`` (and pickling) raises ValueError with any
component that is not exactly a built-in.
"""

from __future__ import annotations

from kse._core import (
    BuiltinGate,
    BuiltinInitiator,
    BuiltinRestartPolicy,
    GapInput,
    Gate,
    GateDecision,
    GateInput,
    Initiator,
    InitiatorInput,
    InitiatorStart,
    RestartDecision,
    RestartInput,
    RestartPolicy,
)

__all__ = [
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
]
