"""Compile time of the programs a run wrote to JAX's persistent compilation cache.

JAX stores with every cached executable the seconds its compilation took
(whole seconds; programs under jax_persistent_cache_min_compile_time_secs are
not cached).  After a `dvc repro` on a clean clone, the cache under
`.cache/jax/<N>-cores/` (pidt.parallel: one folder per worker core count)
holds each program the stages compiled once, so this reads what a clean run
spends compiling, per program name and per stage window, without timing
anything again.

    python benchmarks/compile_times.py [.cache/jax] [--since HH:MM:SS] [--until HH:MM:SS] [--list]

--since / --until (UTC, the entries' file times) pick one stage's window.
Last line: JSON {"programs", "compile_s", "by_name": {name: {"count", "compile_s"}}}.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path

from jax._src import compilation_cache as cc


def entries(root: Path):
    """(mtime, compile seconds, core folder, program name) of every cache entry."""
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        for f in sorted(folder.glob("*-cache")):
            _, seconds = cc.extract_executable_and_time(cc.decompress_executable(f.read_bytes()))
            yield f.stat().st_mtime, seconds, folder.name, f.name.rsplit("-", 2)[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", nargs="?", type=Path, default=Path(".cache/jax"))
    ap.add_argument("--since", help="HH:MM:SS (UTC): entries written at or after")
    ap.add_argument("--until", help="HH:MM:SS (UTC): entries written before")
    ap.add_argument("--list", action="store_true", help="print every entry, oldest first")
    args = ap.parse_args(argv)
    if not args.root.is_dir():
        raise SystemExit(f"compile_times: {args.root}: no such cache folder")
    clock = lambda m: time.strftime("%H:%M:%S", time.gmtime(m))
    rows = sorted(e for e in entries(args.root)
                  if (args.since is None or clock(e[0]) >= args.since)
                  and (args.until is None or clock(e[0]) < args.until))
    by_name: dict = defaultdict(lambda: {"count": 0, "compile_s": 0})
    for mtime, seconds, cores, name in rows:
        if args.list:
            print(f"{clock(mtime)} {seconds:4d} s  {cores:8s} {name}")
        by_name[f"{cores}/{name}"]["count"] += 1
        by_name[f"{cores}/{name}"]["compile_s"] += seconds
    for key, v in sorted(by_name.items(), key=lambda kv: -kv[1]["compile_s"]):
        print(f"{v['compile_s']:6d} s  {v['count']:3d} programs  {key}")
    print(json.dumps({"programs": len(rows), "compile_s": sum(r[1] for r in rows), "by_name": dict(by_name)}))


if __name__ == "__main__":
    main()
