# SPDX-License-Identifier: Apache-2.0
"""Tracking: the filters' Python face (``kse.track.filters``, re-exported as ``kse.*``), the time
correlation of fix errors and whole-drive filter consistency. Layer 3."""
