# SPDX-License-Identifier: Apache-2.0
"""Tracking: the filters' Python face (``kse.track.filters``, re-exported as ``kse.*``), the
Tracker's swappable gate, initiator and restart policy (``kse.track.components``), the time
correlation of fix errors and whole-drive filter consistency. Layer 3."""
