#!/usr/bin/env python3
"""Run every benchmark (``scripts/bench_*.py``, each with ``run() -> dict``) and write JSON.

Usage: python scripts/bench.py [--out bench.json] [--only control,sitl]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="bench.json")
    ap.add_argument("--only", default="", help="comma-separated names, e.g. control,sitl")
    args = ap.parse_args()
    wanted = {w for w in args.only.split(",") if w}
    results = {"machine": {"python": sys.version.split()[0], "platform": platform.platform()},
               "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    for path in sorted(HERE.glob("bench_*.py")):
        name = path.stem[len("bench_"):]
        if wanted and name not in wanted:
            continue
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        print(f"bench {name} ...", file=sys.stderr, flush=True)
        results[name] = module.run()
    Path(args.out).write_text(json.dumps(results, indent=2), encoding="utf-8")
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
