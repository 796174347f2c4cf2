"""What a user of ``rvdjax montecarlo`` gets: the command with no engine option (``--engine
auto``) against ``--engine vmap``, run as the command itself (one subprocess each, one after
the other, same machine), on the standard workload (paper, 10 s at 100 Hz, float32) in chunks
of 4096. Rollouts/s of the chunks after the first (which compiles); compile time as the first
chunk's wall time less a later chunk's median; the engine the default chose, from
``summary.json``. Writes ``engine_default.{json,md}``::

    python benchmarks/engine_default.py --out benchmarks/results    # about 2 min on 2 cores
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import common


def sweep(engine: str | None, args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable,
            "-m",
            "rvdjax",
            "montecarlo",
            "--quiet",
            "--out",
            f"{tmp}/mc",
            "--n",
            str(args.chunk * args.chunks),
            "--chunk-size",
            str(args.chunk),
            "--set",
            f"sim.horizon={args.horizon}",
            "--set",
            f"sim.dt={args.dt}",
            "--set",
            'sim.dtype="float32"',
        ]
        if engine is not None:
            cmd += ["--engine", engine]
        common.log(" ".join(cmd[2:]))
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        summary = json.loads(Path(f"{tmp}/mc/summary.json").read_text())
    timing = summary["timing"]
    chunks = timing["chunk_wall_s"]
    median = statistics.median(chunks[1:])
    return {
        "option": "(none)" if engine is None else f"--engine {engine}",
        "engine": timing["engine"],
        "engine_choice": timing["engine_choice"],
        "chunk_wall_s": chunks,
        "median_chunk_s": median,
        "rollouts_per_s": args.chunk / median,
        "compile_s": chunks[0] - median,
        "command_wall_s": wall,
        "load_average_after": common.load_average(),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--chunk", type=int, default=4096, help="chunk size (4096)")
    p.add_argument("--chunks", type=int, default=4, help="chunks per sweep, >= 2 (4)")
    p.add_argument("--horizon", type=float, default=10.0, help="horizon (s; 10)")
    p.add_argument("--dt", type=float, default=0.01, help="control period (s; 0.01)")
    p.add_argument("--out", default=common.DEFAULT_OUT, metavar="DIR")
    args = p.parse_args(argv)
    if args.chunks < 2 or args.chunk < 1:
        p.error("--chunks must be >= 2 (the first compiles) and --chunk >= 1")

    env = common.environment()
    env["load_average_before"] = common.load_average()
    rows = [sweep(None, args), sweep("vmap", args)]
    ratio = rows[0]["rollouts_per_s"] / rows[1]["rollouts_per_s"]
    data = {
        "environment": env,
        "chunk": args.chunk,
        "chunks": args.chunks,
        "horizon_s": args.horizon,
        "dt_s": args.dt,
        "dtype": "float32",
        "preset": "paper",
        "rows": rows,
        "default_over_vmap": ratio,
    }
    md = common.header(
        "rvdjax montecarlo: the default engine against --engine vmap",
        env,
        [
            f"paper, {args.horizon:g} s at dt {args.dt:g} s, float32, {args.chunks} chunks of "
            f"{args.chunk}; rollouts/s of the chunks after the first"
        ],
    )
    cols = [
        ("option", "option", ""),
        ("engine", "engine", ""),
        ("rollouts/s", "rollouts_per_s", ".0f"),
        ("median chunk (s)", "median_chunk_s", ".2f"),
        ("compile (s)", "compile_s", ".1f"),
        ("command wall (s)", "command_wall_s", ".1f"),
    ]
    md += "\n" + common.table(rows, cols) + f"\n\ndefault / vmap: {ratio:.2f}x\n"
    return common.report(args.out, "engine_default", data, md)


if __name__ == "__main__":
    sys.exit(main())
