# SPDX-License-Identifier: Apache-2.0
"""Counts what kse's public bindings do with hostile finite input: ValueError (right), a finite
result (right), or a finding (NaN, an unexpected infinity, another exception type).

The same targets as tests/python/test_properties.py (tests/python/fuzz_targets.py), drawn from a
seeded numpy generator. Usage: python scripts/fuzz_bindings.py [--calls-per-target N] [--seed S]
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "python"))
import fuzz_targets  # noqa: E402


class RngDraw:
    """fuzz_targets.Draw over a numpy generator: hostile magnitudes on a log scale."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def real(self) -> float:
        r = self.rng.integers(8)
        sign = -1.0 if self.rng.integers(2) else 1.0
        if r == 0:
            return 0.0
        if r == 1:
            return sign * 10.0 ** self.rng.uniform(-320, -300)  # denormal
        if r == 2:
            return sign * 10.0 ** self.rng.uniform(150, 308)
        return sign * 10.0 ** self.rng.uniform(-8, 8)

    def small(self) -> float:
        return float(self.rng.uniform(-50, 50))

    def positive(self) -> float:
        return float(self.rng.uniform(1e-3, 50))

    def integer(self) -> int:
        r = self.rng.integers(4)
        if r == 0:
            return int(self.rng.integers(-5, 5))
        if r == 1:
            return int(2 ** int(self.rng.integers(31, 70)))
        return int(self.rng.integers(0, 100))

    def choice(self, n: int) -> int:
        return int(self.rng.integers(n))

    def prob(self) -> float:
        r = self.rng.integers(6)
        edges = [0.0, 1.0, 1 - 1e-16, 1e-310, -0.5, 1.5]
        return edges[int(self.rng.integers(6))] if r == 0 else float(self.rng.uniform(0, 1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls-per-target", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    total: collections.Counter[str] = collections.Counter()
    print("| target | calls | ok | ValueError | findings |\n|---|---|---|---|---|")
    for name, call, allow_inf in fuzz_targets.targets():
        c: collections.Counter[str] = collections.Counter()
        for i in range(args.calls_per_target):
            c[fuzz_targets.outcome(call, RngDraw(rng), i % 2 == 1, allow_inf)] += 1
        total.update(c)
        found = {k: v for k, v in c.items() if k not in ("ok", "ValueError")}
        print(f"| {name} | {sum(c.values())} | {c['ok']} | {c['ValueError']} | {found or '-'} |")
    found = {k: v for k, v in total.items() if k not in ("ok", "ValueError")}
    print(
        f"\ncalls {sum(total.values())}, ok {total['ok']}, ValueError {total['ValueError']}, "
        f"findings {sum(found.values())} {found}"
    )
    return 1 if found else 0


if __name__ == "__main__":
    raise SystemExit(main())
