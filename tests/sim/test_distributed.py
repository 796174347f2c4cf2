"""Multi-process runs (``rvdjax.sim.distributed``): the options' checks, the cluster
detection, and real 2-process jobs on 127.0.0.1 (JAX's gloo CPU collectives), each process
with one CPU device:

- a 2-process Monte Carlo sweep writes the same ``results.npz`` and ``summary.json``
  statistics as a 1-process sweep of the same seed;
- a 2-process tuning gradient equals the 1-process one to 1e-12 (float64);
- a 2-process sweep with one process killed mid-sweep is completed by a 1-process resume,
  to the same results.

Every job runs under a time limit and all its processes are killed on any failure.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rvdjax.sim import distributed

HERE = Path(__file__).resolve().parent
LIMIT_S = 240
SWEEP = [
    "montecarlo",
    "--preset",
    "paper",
    "--set",
    "sim.horizon=2",
    "--set",
    "sim.solver=euler",
    "--n",
    "256",
    "--seed",
    "3",
    "--chunk-size",
    "16",
    "--quiet",
    "--cpu-devices",
    "1",
]


# ----------------------------------------------------------------------- option checks


@pytest.mark.parametrize(
    "args, match",
    [
        (("127.0.0.1:1234", None, None), "go together"),
        ((None, 2, 0), "go together"),
        (("127.0.0.1", 2, 0), "HOST:PORT"),
        (("127.0.0.1:70000", 2, 0), "HOST:PORT"),
        (("host:12:34", 2, 0), "HOST:PORT"),
        (("127.0.0.1:1234", 0, 0), "--num-processes 0"),
        (("127.0.0.1:1234", 2, 2), r"0 <= process id < --num-processes 2"),
        (("127.0.0.1:1234", 2, -1), "--process-id -1"),
    ],
)
def test_bad_process_options_are_named(args, match):
    with pytest.raises(distributed.DistributedError, match=match):
        distributed.initialize(*args)


def test_bad_timeout_is_named():
    with pytest.raises(distributed.DistributedError, match="--init-timeout 0"):
        distributed.initialize(timeout=0)


def test_one_process_starts_nothing(monkeypatch):
    """No options and no cluster, or an explicit count of 1: no runtime (jax.distributed
    would fail the test if it were called)."""
    for k in [*distributed._SLURM, *distributed._OMPI]:
        monkeypatch.delenv(k, raising=False)

    def boom(**kw):
        raise AssertionError("jax.distributed.initialize called")

    monkeypatch.setattr(distributed.jax.distributed, "initialize", boom)
    assert distributed.initialize() == 1
    assert distributed.initialize("[::1]:1234", 1, 0) == 1


def test_cluster_detection(monkeypatch):
    """Slurm and Open MPI steps of more than one task, from the variables JAX reads."""
    for k in [*distributed._SLURM, *distributed._OMPI]:
        monkeypatch.delenv(k, raising=False)
    assert distributed.cluster_detected() is None
    slurm = dict(SLURM_JOB_ID="42", SLURM_STEP_NODELIST="n[1-4]", SLURM_PROCID="0")
    for k, v in {**slurm, "SLURM_LOCALID": "0", "SLURM_NTASKS": "1"}.items():
        monkeypatch.setenv(k, v)
    assert distributed.cluster_detected() is None  # a one-task step runs as one process
    monkeypatch.setenv("SLURM_NTASKS", "4")
    assert distributed.cluster_detected() == "slurm"
    monkeypatch.delenv("SLURM_STEP_NODELIST")  # an allocation, not a job step (no srun)
    assert distributed.cluster_detected() is None
    ompi = dict(OMPI_MCA_orte_hnp_uri="1.0;tcp://10.0.0.1:5000", OMPI_COMM_WORLD_RANK="1")
    for k, v in {**ompi, "OMPI_COMM_WORLD_SIZE": "2"}.items():
        monkeypatch.setenv(k, v)
    assert distributed.cluster_detected() == "ompi"


# ----------------------------------------------------------------------- real jobs


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "").split()
    env["XLA_FLAGS"] = " ".join(f for f in flags if "host_platform_device_count" not in f)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")])
    return env


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "rvdjax", *args]


def _start(cmds: list[list[str]], log: Path) -> list[subprocess.Popen]:
    procs = []
    for i, cmd in enumerate(cmds):
        f = open(log.with_suffix(f".{i}.log"), "w")  # noqa: SIM115 - closed by _stop
        procs.append(subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=_env()))
        procs[-1].log = f
    return procs


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()
        p.log.close()


def _logs(log: Path, k: int) -> str:
    return "\n".join(log.with_suffix(f".{i}.log").read_text()[-3000:] for i in range(k))


def _job(cmds: list[list[str]], log: Path) -> None:
    """Run the processes to the end (all killed on a failure or after LIMIT_S)."""
    procs = _start(cmds, log)
    try:
        deadline = time.monotonic() + LIMIT_S
        for p in procs:
            p.wait(timeout=max(1.0, deadline - time.monotonic()))
        codes = [p.returncode for p in procs]
    except subprocess.TimeoutExpired:
        codes = None
    finally:
        _stop(procs)
    assert codes == [0] * len(cmds), f"exit statuses {codes}:\n{_logs(log, len(cmds))}"


def _two_processes(args: list[str], port: int) -> list[list[str]]:
    co = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--init-timeout", "60"]
    return [_cli(*args, *co, "--process-id", str(i)) for i in range(2)]


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory) -> tuple[Path, Path]:
    """The sweep on one process (the reference) and on two, run at once."""
    d = tmp_path_factory.mktemp("mc")
    one, two = d / "one", d / "two"
    cmds = _two_processes([*SWEEP, "--out", str(two)], _free_port())
    _job([*cmds, _cli(*SWEEP, "--out", str(one))], d / "job")
    return one, two


def _results(out: Path) -> dict[str, np.ndarray]:
    with np.load(out / "results.npz") as z:
        return {k: z[k] for k in z.files}


def _statistics(out: Path) -> dict:
    s = json.loads((out / "summary.json").read_text())
    s.pop("timing")
    return s


def _assert_same_sweep(a: Path, b: Path) -> None:
    ra, rb = _results(a), _results(b)
    assert sorted(ra) == sorted(rb)
    for k in ra:
        np.testing.assert_array_equal(ra[k], rb[k], err_msg=k)
    assert _statistics(a) == _statistics(b)


def test_two_process_sweep_equals_one_process_sweep(sweeps):
    one, two = sweeps
    _assert_same_sweep(one, two)
    man = json.loads((two / "manifest.json").read_text())
    assert man["status"] == "complete" and man["chunks_done"] == 16
    timing = json.loads((two / "summary.json").read_text())["timing"]
    assert timing["process_count"] == 2
    assert len(timing["devices"]) == 1  # each process ran its chunks on its own device


def test_two_process_gradient_equals_one_process_gradient(tmp_path):
    """One batch of 7 rollouts (padded to 8 on 2 processes): the gradient, loss and
    per-rollout objectives to 1e-12. The two jobs run at once."""
    worker = str(HERE / "distributed_worker.py")
    one, two = tmp_path / "one.npz", tmp_path / "two.npz"
    port = _free_port()
    cmds = [[sys.executable, worker, str(two), "2", str(i), str(port)] for i in range(2)]
    _job([*cmds, [sys.executable, worker, str(one), "1", "0", "0"]], tmp_path / "g")
    a, b = np.load(one), np.load(two)
    assert a["grad"].dtype == np.float64 and np.all(np.isfinite(a["grad"]))
    assert np.linalg.norm(a["grad"]) > 0 and a["J"].shape == (7,)
    np.testing.assert_allclose(b["grad"], a["grad"], rtol=1e-12, atol=0)
    np.testing.assert_allclose(b["loss"], a["loss"], rtol=1e-12)
    np.testing.assert_allclose(b["J"], a["J"], rtol=1e-12)


def test_killed_process_then_one_process_resume_completes(sweeps, tmp_path):
    out = tmp_path / "killed"
    procs = _start(_two_processes([*SWEEP, "--out", str(out)], _free_port()), tmp_path / "k")
    try:
        deadline = time.monotonic() + LIMIT_S
        # process 1 owns the odd chunks: stop it as soon as its first one is stored
        while not (out / "chunk_00001.npz").exists():
            assert time.monotonic() < deadline, _logs(tmp_path / "k", 2)
            assert procs[1].poll() is None, _logs(tmp_path / "k", 2)
            time.sleep(0.005)
        procs[1].send_signal(signal.SIGSTOP)
        procs[1].kill()
        procs[0].kill()
    finally:
        _stop(procs)
    stored = sorted(p.name for p in out.glob("chunk_*.npz"))
    assert 1 <= len(stored) < 16 and not (out / "results.npz").exists()
    _job([_cli(*SWEEP, "--out", str(out))], tmp_path / "resume")
    _assert_same_sweep(sweeps[0], out)


def test_a_job_that_cannot_start_ends_in_one_line(tmp_path):
    """Three faults at once, each a process on its own (JAX: a C++ fatal log, SIGABRT after
    ~13 s, a segfault for a held port): process 0 whose peer never comes, process 1 whose
    coordinator is not there (both within --init-timeout 3 s plus start-up), process 0 whose
    port another program holds (at once). Each: exit 2, one line, nothing written."""

    held = socket.socket()
    held.bind(("127.0.0.1", 0))
    held.listen()
    busy = held.getsockname()[1]
    cases = {
        "no peer": (_free_port(), "0", "could not join the multi-process job"),
        "no coordinator": (_free_port(), "1", "could not join the multi-process job"),
        "port held": (busy, "0", f"port {busy} is already in use on this host"),
    }
    procs = {}
    for name, (port, pid, _) in cases.items():
        out = tmp_path / name.replace(" ", "_")
        co = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", pid]
        cmd = _cli(*SWEEP, "--out", str(out), *co, "--init-timeout", "3")
        procs[name] = (subprocess.Popen(cmd, env=_env(), stderr=subprocess.PIPE, text=True), out)
    t0 = time.monotonic()
    try:
        for name, (p, out) in procs.items():
            err = p.communicate(timeout=120)[1]
            assert p.returncode == 2, (name, p.returncode, err[-3000:])
            assert err.count("\n") == 1 and cases[name][2] in err, (name, err[-3000:])
            assert err.startswith("rvdjax montecarlo: error: "), err
            assert not out.exists(), name
    finally:
        held.close()
        for p, _ in procs.values():
            if p.poll() is None:
                p.kill()
    print(f"3 faults ended in {time.monotonic() - t0:.1f} s")
