# SPDX-License-Identifier: Apache-2.0
"""Does a filtered track follow its fixes? The guard figures of a kse.run_track result that
kse localize writes to summary.json and kse track prints (docs/filters.md, "Consistent suspect
fixes win")."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["track_guard"]


def track_guard(track: Any) -> dict[str, Any]:
    """The guard of a kse.run_track result (docs/filters.md, "Consistent suspect fixes win"):
    the share of rejected fixes, the longest run of rejections, the restarts, the track's median
    distance from the fixes and the fixes' from each other (a fix against the interpolation of
    its neighbours), and a ``warning`` when the first exceeds the second; with the online noise
    scale (docs/filters.md, "Noise scale") its last and median value over the fixes."""
    n = int(track.n_fixes)
    out: dict[str, Any] = {
        "rejected_share": float(track.n_rejected) / n if n else 0.0,
        "longest_rejection_run": int(track.longest_rejected_run),
        "n_restarts": int(track.n_restarts),
        "n_consistent_restarts": int(track.n_consistent_restarts),
    }
    scale = [float(v) for v, f in zip(track.noise_scale, track.has_fix, strict=True) if f]
    if any(v != 1.0 for v in scale):  # the online noise scale ran (noise_scale_window > 0)
        out["noise_scale_final"] = scale[-1]
        out["noise_scale_median"] = sorted(scale)[len(scale) // 2]
    far, spread = float(track.track_to_fixes), float(track.fix_to_fix)
    if math.isfinite(far) and math.isfinite(spread):
        out["track_to_fixes_m"], out["fix_to_fix_m"] = far, spread
        if far > spread:
            out["warning"] = (
                f"the filtered track is further from the fixes (median {far:.1f} m) than they "
                f"are from each other ({spread:.1f} m): it does not follow them (try --gating "
                "none or a model calibrated for these images)"
            )
    return out
