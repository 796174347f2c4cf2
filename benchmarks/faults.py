"""Fault injection: the slow checks of issue 34, run on the command itself (subprocesses).

1. ``sigterm``: a small sweep stopped by SIGTERM (or SIGINT) at random moments, start-up
   included, resumed each time in the same folder; every stop must exit 143 / 130 with one
   line, and the finished folder must equal an uninterrupted sweep byte for byte.
2. ``race``: two sweeps of different seeds started into one folder at the same moment, on
   the local disk and with every rename delayed (a slow file system): exactly one runs.
3. ``inputs``: hostile inputs (huge seeds and counts, TOML 5000 deep, 80 000 unknown keys,
   an unavailable platform, an edited finished run): exit 2, one line, no traceback.
4. ``multiprocess``: a peer that never comes, a missing coordinator, a held port, a peer
   killed mid-sweep, the coordinator killed mid-sweep: what each survivor prints and exits.

Writes ``faults.json`` (every case, its exit status, time and stderr) and prints a table::

    python benchmarks/faults.py --out benchmarks/results       # about 5 min on 2 cores
    python benchmarks/faults.py --only sigterm --stops 10
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SWEEP = ["--n", "24", "--chunk-size", "4", "--seed", "5", "--quiet"]
SWEEP += ["--set", "sim.horizon=2", "--set", "sim.solver=euler", "--cpu-devices", "1"]
SLOW = """
import os, sys, time
real = os.replace
def slow(src, dst):
    time.sleep(float(os.environ["SLOW_RENAME_S"]))
    return real(src, dst)
os.replace = slow
from rvdjax import cli
sys.exit(cli.main(sys.argv[1:]))
"""
BAD_MARKS = ("Traceback", "Check failure", "terminate called", "Fatal Python", "core dumped")


def env(**extra) -> dict:
    e = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO), **extra}
    e.setdefault(
        "JAX_COMPILATION_CACHE_DIR", str(REPO / ".pytest_cache" / "jax-compilation-cache-locked")
    )
    return e


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "rvdjax", *args]


def popen(cmd, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        cmd, env=kw.pop("env", env()), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def clean(err: str) -> bool:
    """One line, no traceback or C++ abort (gloo's start-up line aside)."""
    lines = [x for x in err.splitlines() if x.strip() and not x.startswith("[Gloo]")]
    return len(lines) == 1 and not any(m in err for m in BAD_MARKS)


def sigterm(tmp: Path, stops: int, seed: int) -> dict:
    """``stops`` sweeps, each in a fresh folder, stopped once (the first at 0.3 s, in start-up
    while JAX is imported; the others at uniform random moments of an uninterrupted sweep's
    wall time; every fifth by SIGINT) and resumed: each resume must equal the uninterrupted
    sweep byte for byte."""
    rng = random.Random(seed)
    ref = tmp / "ref"
    t0 = time.monotonic()
    p = subprocess.run(cli("montecarlo", *SWEEP, "--out", str(ref)), env=env(), capture_output=True)
    wall = time.monotonic() - t0
    assert p.returncode == 0, p.stderr
    names = [
        "results.npz",
        "envelope.npz",
        "rollouts.csv",
        *(f"chunk_{c:05d}.npz" for c in range(6)),
    ]
    runs = []
    for k in range(stops):
        out = tmp / f"stopped_{k}"
        sig = signal.SIGINT if k % 5 == 4 else signal.SIGTERM
        delay = 0.3 if k == 0 else rng.uniform(0.1, wall)
        proc = popen(cli("montecarlo", *SWEEP, "--out", str(out)))
        time.sleep(delay)
        t1 = time.monotonic()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
        waited = time.monotonic() - t1
        chunks = len(list(out.glob("chunk_*.npz"))) if out.exists() else 0
        r = subprocess.run(
            cli("montecarlo", *SWEEP, "--out", str(out)), env=env(), capture_output=True, text=True
        )
        same = r.returncode == 0 and all(sha(out / n) == sha(ref / n) for n in names)
        runs.append(
            {
                "signal": signal.Signals(sig).name,
                "after_s": round(delay, 3),
                "exit": proc.returncode,
                "exit_wait_s": round(waited, 3),
                "one_line": clean(err) if proc.returncode else err == "",
                "chunks_kept": chunks,
                "resume_identical": same,
                "stderr": err.strip()[-300:],
            }
        )
    # exit 0: the sweep was done before the signal came (and printed nothing)
    ok = all(r["one_line"] and r["exit"] in (0, 130, 143) and r["resume_identical"] for r in runs)
    return {"ok": ok, "sweep_wall_s": round(wall, 2), "stops": runs}


def race(tmp: Path, trials: int) -> dict:
    cases = []
    for slow in (0.0, 0.3):
        for t in range(trials):
            out = tmp / f"race_{slow}_{t}"
            procs = [
                popen(
                    [
                        sys.executable,
                        "-c",
                        SLOW,
                        "montecarlo",
                        *SWEEP[:4],
                        "--seed",
                        str(s),
                        *SWEEP[6:],
                        "--out",
                        str(out),
                    ],
                    env=env(SLOW_RENAME_S=str(slow)),
                )
                for s in (1, 2)
            ]
            res = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
            codes = sorted(c for c, _ in res)
            loser = next((e for c, e in res if c == 2), "")
            man = json.loads((out / "manifest.json").read_text()) if out.exists() else {}
            cases.append(
                {
                    "rename_delay_s": slow,
                    "exits": codes,
                    "loser": loser.strip()[:300],
                    "ok": codes == [0, 2]
                    and "is in use by pid" in loser
                    and clean(loser)
                    and man.get("status") == "complete",
                }
            )
    return {"ok": all(c["ok"] for c in cases), "trials": cases}


def inputs(tmp: Path) -> dict:
    deep = tmp / "deep.toml"
    deep.write_text("[sim]\ndt = " + "[" * 5000 + "]" * 5000 + "\n")
    tables = tmp / "tables.toml"
    tables.write_text("[" + ".".join(["a"] * 5000) + "]\nx = 1\n")
    many = tmp / "many.toml"
    many.write_text("[sim]\n" + "".join(f"k{i} = 1\n" for i in range(80_000)))
    out = str(tmp / "inputs_out")
    mc = ["montecarlo", "--n", "4", "--out", out]
    cases = {
        "--seed 2^64": cli(*mc, "--seed", str(2**64)),
        "sim.seed 2^64": cli("simulate", "--set", f"sim.seed={2**64}", "--out", out),
        "--n 10^30": cli("montecarlo", "--n", "1" + "0" * 30, "--out", out),
        "--chunk-size -1": cli(*mc, "--chunk-size", "-1"),
        "--cpu-devices 10^9": cli(*mc, "--cpu-devices", str(10**9)),
        "--init-timeout 10^12": cli(*mc, "--init-timeout", str(10**12)),
        "--max-steps 2^64": cli("tune", "--max-steps", str(2**64), "--out", out),
        "TOML arrays 5000 deep": cli("simulate", "--config", str(deep), "--out", out),
        "TOML tables 5000 deep": cli("simulate", "--config", str(tables), "--out", out),
        "80000 unknown keys": cli("simulate", "--config", str(many), "--out", out),
        "--set 5000 deep": cli("simulate", "--set", "sim.dt=" + "[" * 5000, "--out", out),
        "--set 10^5 characters": cli(
            "simulate", "--set", "sim.dt=[" + "1," * 50_000 + "]", "--out", out
        ),
        "JAX_PLATFORMS=cuda": cli("simulate", "--out", out),
    }
    rows = []
    for name, cmd in cases.items():
        e = env(JAX_PLATFORMS="cuda") if "JAX_PLATFORMS" in name else env()
        t0 = time.monotonic()
        p = subprocess.run(cmd, env=e, capture_output=True, text=True, timeout=300)
        rows.append(
            {
                "case": name,
                "exit": p.returncode,
                "s": round(time.monotonic() - t0, 2),
                "chars": len(p.stderr),
                "ok": p.returncode == 2 and clean(p.stderr) and not Path(out).exists(),
                "stderr": p.stderr.strip()[:300],
            }
        )
    # a finished sweep whose scenario.toml was edited by hand: refused on rerun, naming it
    done = tmp / "edited"
    subprocess.run(cli("montecarlo", *SWEEP, "--out", str(done)), env=env(), check=True)
    toml = (done / "scenario.toml").read_text().replace("\nhorizon = 2.0\n", "\nhorizon = 5.0\n")
    (done / "scenario.toml").write_text(toml)
    p = subprocess.run(
        cli("montecarlo", *SWEEP, "--out", str(done)), env=env(), capture_output=True, text=True
    )
    rows.append(
        {
            "case": "edited scenario.toml, rerun",
            "exit": p.returncode,
            "ok": p.returncode == 2 and clean(p.stderr) and "scenario.toml" in p.stderr,
            "stderr": p.stderr.strip()[:300],
        }
    )
    return {"ok": all(r["ok"] for r in rows), "cases": rows}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def multiprocess(tmp: Path) -> dict:
    long = [a.replace("sim.horizon=2", "sim.horizon=40") for a in SWEEP]
    long[1] = "600"

    def job(args, port, pid, out, timeout=8):
        co = [
            "--coordinator",
            f"127.0.0.1:{port}",
            "--num-processes",
            "2",
            "--process-id",
            str(pid),
            "--init-timeout",
            str(timeout),
        ]
        return popen(cli("montecarlo", *args, *co, "--out", str(out)))

    rows = []

    def record(name, proc, t0, want):
        _, err = proc.communicate(timeout=300)
        rows.append(
            {
                "case": name,
                "exit": proc.returncode,
                "s": round(time.monotonic() - t0, 1),
                "ok": proc.returncode == want and clean(err),
                "stderr": err.strip()[-300:],
            }
        )

    t0 = time.monotonic()
    record("peer never arrives (--init-timeout 8)", job(SWEEP, _port(), 0, tmp / "mp1"), t0, 2)
    t0 = time.monotonic()
    record("no coordinator (--init-timeout 8)", job(SWEEP, _port(), 1, tmp / "mp2"), t0, 2)
    held = socket.socket()
    held.bind(("127.0.0.1", 0))
    held.listen()
    t0 = time.monotonic()
    record("port held", job(SWEEP, held.getsockname()[1], 0, tmp / "mp3"), t0, 2)
    held.close()
    for victim in (1, 0):
        out, port = tmp / f"mp_kill{victim}", _port()
        procs = [job(long, port, i, out) for i in range(2)]
        deadline = time.monotonic() + 300
        while not (out / "chunk_00001.npz").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        procs[victim].kill()
        t0 = time.monotonic()
        record(f"process {victim} killed mid-sweep: process {1 - victim}", procs[1 - victim], t0, 1)
        procs[victim].wait()
    return {"ok": all(r["ok"] for r in rows), "cases": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--only", choices=["sigterm", "race", "inputs", "multiprocess"])
    ap.add_argument("--stops", type=int, default=10, help="random stops of the sweep")
    ap.add_argument("--trials", type=int, default=2, help="races per file system speed")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random stop times")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="rvdjax-faults-"))
    result = {"machine": {"cores": os.cpu_count(), "load": os.getloadavg()}}
    try:
        for name in ("sigterm", "race", "inputs", "multiprocess"):
            if args.only in (None, name):
                t0 = time.monotonic()
                if name == "sigterm":
                    result[name] = sigterm(tmp, args.stops, args.seed)
                elif name == "race":
                    result[name] = race(tmp, args.trials)
                else:
                    result[name] = globals()[name](tmp)
                result[name]["wall_s"] = round(time.monotonic() - t0, 1)
                print(
                    f"{name}: {'ok' if result[name]['ok'] else 'FAILED'} "
                    f"({result[name]['wall_s']} s)",
                    flush=True,
                )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "faults.json").write_text(json.dumps(result, indent=2) + "\n")
    for name, r in result.items():
        for row in r.get("stops", []) + r.get("cases", []) + r.get("trials", []):
            print(f"  {name}: {json.dumps({k: v for k, v in row.items() if k != 'stderr'})}")
    print(f"wrote {Path(args.out) / 'faults.json'}")


if __name__ == "__main__":
    main()
