# SPDX-License-Identifier: Apache-2.0
"""`make bench`: runs every bench/bench_<topic>.py, each comparing kse against its named peer in
the same run, prints the tables and writes them to build/bench-results.md.

Each module defines ``run(quick: bool) -> str`` returning a Markdown section (heading + table);
a module with ``OPTIONAL = True`` (slow: largemap) runs only when named in --only.
Usage: python bench/run.py [--quick] [--only gmm,filters]
"""

from __future__ import annotations

import argparse
import importlib.util
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    ap.add_argument("--only", default="", help="comma-separated topics, e.g. gmm,filters")
    ap.add_argument("--out", default=str(HERE.parent / "build" / "bench-results.md"))
    args = ap.parse_args()
    only = {s for s in args.only.split(",") if s}
    sections = [
        f"# kse benchmarks\n\n{platform.platform()}, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}\n"
    ]
    failed = 0
    for path in sorted(HERE.glob("bench_*.py")):
        topic = path.stem[len("bench_") :]
        if only and topic not in only:
            continue
        spec = importlib.util.spec_from_file_location(path.stem, path)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[path.stem] = mod
        try:
            spec.loader.exec_module(mod)
            if getattr(mod, "OPTIONAL", False) and topic not in only:
                print(f"[bench] {topic}: optional, skipped (--only {topic} runs it)")
                continue
            text = mod.run(quick=args.quick)
        except Exception as exc:  # a failing benchmark must not hide the others
            failed += 1
            text = f"## {topic}\n\nFAILED: {type(exc).__name__}: {exc}\n"
        print(text, flush=True)
        sections.append(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(sections))
    print(f"[bench] tables written to {out}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
