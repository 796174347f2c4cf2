"""Monte Carlo sweeps: vmapped, chunked, sharded, resumable, with statistics and plots.

A sweep runs ``n`` closed-loop rollouts of a scenario, each with its own draw of the
``[dispersion]`` section (initial pose and twist, controller model mismatch, disturbance
amplitude and phase) and its own measurement noise (``[noise]``), and summarises them as
distributions::

    from rvdjax import config, montecarlo
    scn = config.Scenario.paper()
    res = montecarlo.run_montecarlo(scn, 1000, seed=0, out="runs/paper")   # or out=None
    res.summary["success_rate"], res.metrics["settling_time"]

or ``rvdjax montecarlo --n 1000 --out runs/paper [--config F] [--set sec.key=value ...]``.

Randomness. Rollout ``i`` draws everything from ``key_i = fold_in(key(seed), i)`` alone::

    k_init, k_mismatch, k_disturbance, k_noise = split(key_i, 4)
    k_pose, k_twist = split(k_init);  k_mass, k_inertia = split(k_mismatch)
    k_scale, k_phase, k_random = split(k_disturbance, 3)

(``k_noise`` is the key of ``closed_loop.simulate``), so a rollout's result does not depend on
the chunk size, the number of devices or processes, or on which other rollouts run.

Dispersions (``rvdjax.config.DispersionConfig``): ``h_0 = h_nom exp(hat(xi))`` (a right,
chaser-body-frame perturbation; ``xi = [rotation (rad); translation (m)]`` Gaussian with
``pose_std`` or ``pose_cov``, or uniform in ``+-pose_half_width``); ``sigma_0 = sigma_nom + n``,
``n ~ N(0, diag(twist_std^2))``; the controller's nominal chaser is the true chaser with mass
and inertia times ``mismatch.*_factor * U(1 - spread, 1 + spread)``; the disturbance amplitude
is multiplied by ``U(disturbance_scale)``, ``U(disturbance_phase)`` is added to its phase and
the ``random`` kind gets its own key. The draws are stored with the results (``draw_*``).

Execution. ``jax.jit(shard_map(vmap(rollout)))`` runs one chunk of rollout indices; its batch
axis is split over a ``jax.sharding.Mesh`` of all local devices (``NamedSharding(mesh,
P("batch"))``; every chunk is padded to a multiple of the device count and the padding is
dropped). The jitted function is cached per (scenario, controller, devices), so the chunks of
a sweep compile once. XLA runs one CPU device on about one core: on a multi-core CPU, expose
the cores as devices before JAX's first operation (``jax.config.update("jax_num_cpu_devices",
k)`` or ``XLA_FLAGS=--xla_force_host_platform_device_count=k``; the CLI does it, one device
per core, see ``--cpu-devices``). Results do not depend on it (see the tests: bit-identical
for 1 vs 4 devices, and 1e-16 relative differences in a few recorded outputs between batch
sizes 8 and 32).

Storage (``out`` given). ``out/chunk_NNNNN.npz`` per chunk (per rollout: metrics, final state
errors, dispersion draws and, if ``dispersion.trajectory``, a decimated trajectory of the port
position error, attitude error and sliding variable), each written atomically (temporary file
in the same directory, fsync, ``os.replace``) and stamped with the config hash;
``manifest.json`` (config hash = sha256 of the resolved scenario TOML, ``n``, ``seed``, chunk
size, controller name and :func:`controller_fingerprint`; the chunk list and status) and
``scenario.toml``. A rerun with the same
arguments resumes: finished chunks are verified and skipped. A directory made with another
configuration (or a non-empty directory that is not a sweep) is an error, never overwritten.
An interruption (SIGINT, kill) loses at most the chunk in flight; temporary files are never
read (stale ones are removed on the next single-process run). When every chunk is done:
``results.npz`` (every per-rollout array, rollout order), ``envelope.npz``, ``summary.json``
(see :func:`summarize`) and the plots ``envelope.png``, ``hist_settling_time.png``,
``hist_delta_v.png``. Files are byte-reproducible (fixed zip timestamps).

Multi-host. Run the same script in every process, with ``out`` on a shared file system::

    jax.distributed.initialize(coordinator_address="host0:1234", num_processes=P,
                               process_id=p)          # (or the cluster's auto-detection)
    montecarlo.run_montecarlo(scn, n, seed=s, chunk_size=c, out="/shared/run")

Process ``p`` of ``P`` owns the chunks ``k`` with ``k % P == p`` and runs them on its own
local devices (``jax.local_devices()``: no cross-host collectives inside a chunk), writing its
own chunk files; process 0 creates the directory and the manifest and keeps it up to date;
all processes meet at barriers (``multihost_utils.sync_global_devices``) before and after the
sweep, then process 0 writes the results and the others read them back. The chunk layout
depends on ``chunk_size`` only, so a rerun resumes from whatever chunks exist, whatever the
process or device count. (Checked by hand with 2 CPU processes on one host and gloo: files
byte-identical to a single-process run; not in the test suite.)

Statistics (:func:`summarize`). A rollout is *non-finite* if any array of its trajectory
(``rvdjax.metrics.Metrics.finite``) or any final state error or integral is not finite,
*diverged* if finite but its final position or attitude error exceeds
``dispersion.diverged_*``; both are *failed*: counted, listed, and excluded from every
statistic (never averaged in). *Docked*: final position error < ``dock_position`` and attitude
error < ``dock_attitude``; ``success_rate = n_docked / n`` over all rollouts. Percentiles
5/50/95, max and mean are over the rollouts that did not fail (``n`` of each entry); for the
times, rollouts that never settle or reach (``inf``) are counted in ``n_not_settled``.

Per-rollout metrics are ``rvdjax.metrics.metrics`` of the trajectory with the thresholds
``dispersion.settle_position``, ``settle_attitude`` and ``reach_threshold`` (settling: first
recorded time after which the error stays below the threshold, the final state included;
reach: max over the components of the first recorded time ``|s_i|`` is below it; resolution
``sim.dt * sim.save_every``), plus ``settling_time`` = the later of the position and attitude
settling times.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import math
import os
import re
import sys
import time
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from rvdjax import build, closed_loop, lie
from rvdjax import metrics as _metrics
from rvdjax._io import atomic_write as _atomic_write
from rvdjax.config import ConfigError, DispersionConfig, Scenario
from rvdjax.dynamics import RelativeState, RigidBody
from rvdjax.smc import FixedTimeSMC, reaching_time_bound, sliding_time_bound

__all__ = [
    "ControllerSpec",
    "CONTROLLERS",
    "register_controller",
    "MonteCarloError",
    "MonteCarloResult",
    "make_draws",
    "make_rollout",
    "rollout_key",
    "config_hash",
    "controller_fingerprint",
    "run_montecarlo",
    "summarize",
    "classify",
    "envelope",
    "plot",
    "load_results",
    "load_trajectories",
    "register_cli",
    "run_cli",
    "main",
    "SCALAR_METRICS",
    "STAT_METRICS",
    "PERCENTILES",
]

FORMAT = "rvdjax-montecarlo"
FORMAT_VERSION = 1
PERCENTILES = (5, 50, 95)

#: Per-rollout scalar metrics (``rvdjax.metrics.Metrics`` plus ``settling_time``).
SCALAR_METRICS = (
    "final_position_error",
    "final_attitude_error",
    "settling_time",
    "position_settling_time",
    "attitude_settling_time",
    "reach_time",
    "delta_v",
    "torque_impulse",
    "chattering",
    "max_force",
    "max_torque",
)
#: Per-rollout final state errors (vectors).
FINAL_STATE = ("final_rel_position", "final_rho", "final_sigma")
#: Arrays that must be finite (with ``finite``, every trajectory array) for a finite rollout.
FINITE_KEYS = (
    "final_position_error",
    "final_attitude_error",
    "final_rel_position",
    "final_rho",
    "final_sigma",
    "delta_v",
    "torque_impulse",
    "chattering",
)
#: Metrics summarised in summary.json.
STAT_METRICS = SCALAR_METRICS
#: Times that are ``inf`` when never settled / reached.
TIME_METRICS = ("settling_time", "position_settling_time", "attitude_settling_time", "reach_time")
TRAJECTORY_KEYS = ("traj_rel_position", "traj_attitude_error", "traj_s")

_CHUNK_RE = re.compile(r"^chunk_(\d{5,})\.npz$")
_HASH_KEY = "__config_hash__"
_CHUNK_KEY = "__chunk__"


class MonteCarloError(RuntimeError):
    """A sweep that cannot run as asked (e.g. an output directory of another configuration)."""


# ------------------------------------------------------------------------------ controllers


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """How a sweep builds a controller and gives it a dispersed nominal chaser.

    ``make(scn, dtype) -> (controller, params)``; ``with_nominal_chaser(params, body) ->
    params`` with the controller's model of the chaser replaced by the ``RigidBody`` ``body``.
    """

    make: Callable[[Scenario, Any], tuple[Any, Any]]
    with_nominal_chaser: Callable[[Any, RigidBody], Any]
    description: str = ""


def _smc_make(scn: Scenario, dtype) -> tuple[Any, Any]:
    return FixedTimeSMC(), build.smc_params(scn, dtype)


def _smc_nominal(params, body: RigidBody):
    return eqx.tree_at(lambda p: p.model.chaser, params, body)


#: Controllers by name (``--controller``); add one with :func:`register_controller`.
CONTROLLERS: dict[str, ControllerSpec] = {
    "smc": ControllerSpec(_smc_make, _smc_nominal, "fixed-time sliding mode controller"),
}


def register_controller(name: str, spec: ControllerSpec) -> None:
    """Make ``name`` available to :func:`run_montecarlo` and ``--controller``."""
    CONTROLLERS[name] = spec
    _RUNNERS.clear()


def _spec(name: str) -> ControllerSpec:
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise MonteCarloError(
            f"unknown controller {name!r}: need one of {', '.join(sorted(CONTROLLERS))}"
        ) from None


# ---------------------------------------------------------------------------------- rollout


def rollout_key(seed: int, index) -> Any:
    """The key from which rollout ``index`` draws everything: ``fold_in(key(seed), index)``."""
    return jax.random.fold_in(jax.random.key(seed), index)


def _factor(cov) -> np.ndarray:
    lam, V = np.linalg.eigh(np.asarray(cov, dtype=float))
    return V * np.sqrt(np.clip(lam, 0.0, None))


def make_draws(scn: Scenario) -> Callable[[Any], dict]:
    """``draws(key_i) -> dict``: the dispersion draws of the rollout with key ``key_i``.

    ``pose_xi`` [6] (rad, m; 0 for ``pose = "none"``), ``twist`` [6] (added to sigma),
    ``mass_factor`` and ``inertia_factor`` (nominal / true, mismatch factors included),
    ``disturbance_scale``, ``disturbance_phase``, ``disturbance_key`` and ``noise_key``
    (the key of ``closed_loop.simulate``). Key schedule: see the module docstring.
    """
    dtype = build.resolve_dtype(scn.sim.dtype)
    d: DispersionConfig = scn.dispersion
    mm = scn.mismatch
    c = lambda x: jnp.asarray(np.asarray(x, dtype=float), dtype)
    if d.pose == "gaussian":
        pose_factor = c(np.diag(d.pose_std))
    elif d.pose == "gaussian_cov":
        pose_factor = c(_factor(d.pose_cov))
    else:
        pose_factor = None
    half_width = c(d.pose_half_width)
    twist_std = c(d.twist_std)

    def uniform(k, lo, hi):
        return jax.random.uniform(k, (), dtype, c(lo), c(hi))

    def draws(key) -> dict:
        k_init, k_mis, k_dist, k_noise = jax.random.split(key, 4)
        k_pose, k_twist = jax.random.split(k_init)
        k_mass, k_inertia = jax.random.split(k_mis)
        k_scale, k_phase, k_random = jax.random.split(k_dist, 3)
        if d.pose == "none":
            xi = jnp.zeros(6, dtype)
        elif pose_factor is not None:
            xi = pose_factor @ jax.random.normal(k_pose, (6,), dtype)
        else:
            xi = half_width * jax.random.uniform(k_pose, (6,), dtype, -1.0, 1.0)
        return {
            "pose_xi": xi,
            "twist": twist_std * jax.random.normal(k_twist, (6,), dtype),
            "mass_factor": mm.mass_factor
            * uniform(k_mass, 1.0 - d.mass_spread, 1.0 + d.mass_spread),
            "inertia_factor": mm.inertia_factor
            * uniform(k_inertia, 1.0 - d.inertia_spread, 1.0 + d.inertia_spread),
            "disturbance_scale": uniform(k_scale, *d.disturbance_scale),
            "disturbance_phase": uniform(k_phase, *d.disturbance_phase),
            "disturbance_key": k_random,
            "noise_key": k_noise,
        }

    return draws


def make_rollout(scn: Scenario, controller: str = "smc") -> Callable[[Any, Any], dict]:
    """``rollout(base_key, index) -> dict`` of per-rollout outputs (pure, jit/vmap-able).

    ``base_key = jax.random.key(seed)``; see the module docstring for the key schedule and
    the outputs. Trajectory arrays (``traj_*``) are present iff ``dispersion.trajectory``.
    """
    spec = _spec(controller)
    dtype = build.resolve_dtype(scn.sim.dtype)
    ctrl, params = spec.make(scn, dtype)
    sim = build.simulation(scn, ctrl, params, warn=False)
    d: DispersionConfig = scn.dispersion
    draw_fn = make_draws(scn)
    twist_on = any(x > 0 for x in d.twist_std)
    true_chaser = sim.plant.chaser
    every = d.trajectory_every

    def rollout(base_key, index) -> dict:
        dr = draw_fn(jax.random.fold_in(base_key, index))
        rel = sim.x0.rel
        if d.pose == "none":
            R0, p0 = rel.R, rel.p
        else:
            h0 = lie.from_rotation_translation(rel.R, rel.p) @ lie.exp(dr["pose_xi"])
            R0, p0 = h0[:3, :3], h0[:3, 3]
        dsigma = dr["twist"] if twist_on else jnp.zeros(6, dtype)
        sigma0 = rel.sigma + dsigma if twist_on else rel.sigma
        mass_f, inertia_f = dr["mass_factor"], dr["inertia_factor"]
        params_i = spec.with_nominal_chaser(sim.params, true_chaser.scaled(mass_f, inertia_f))
        scale, dphase = dr["disturbance_scale"], dr["disturbance_phase"]
        dist = sim.disturbance
        dist_i = eqx.tree_at(
            lambda q: (q.amplitude, q.phase, q.key),
            dist,
            (dist.amplitude * scale, dist.phase + dphase, dr["disturbance_key"]),
        )
        sim_i = eqx.tree_at(
            lambda s: (s.x0.rel, s.params, s.disturbance),
            sim,
            (RelativeState(R0, p0, sigma0), params_i, dist_i),
        )
        tr = closed_loop.simulate(sim_i, dr["noise_key"])

        m = _metrics.metrics(
            tr,
            position_threshold=d.settle_position,
            attitude_threshold=d.settle_attitude,
            reach_threshold=d.reach_threshold,
        )
        out = {k: getattr(m, k) for k in SCALAR_METRICS if k != "settling_time"}
        out["settling_time"] = jnp.maximum(m.position_settling_time, m.attitude_settling_time)
        out.update(
            {
                "finite": m.finite,
                "final_rel_position": tr.final_rel_position,
                "final_rho": tr.final_rho,
                "final_sigma": tr.final.rel.sigma,
                "draw_pose_xi": dr["pose_xi"],
                "draw_twist": dsigma,
                "draw_mass_factor": mass_f,
                "draw_inertia_factor": inertia_f,
                "draw_disturbance_scale": scale,
                "draw_disturbance_phase": dphase,
            }
        )
        if d.trajectory:
            out["traj_rel_position"] = tr.rel_position[::every]
            out["traj_attitude_error"] = tr.attitude_error[::every]
            out["traj_s"] = tr.s[::every]
        return out

    return rollout


def trajectory_times(scn: Scenario) -> np.ndarray:
    """Times (s) of the stored decimated trajectory samples."""
    n = build.horizon_steps(scn)
    k = np.arange(0, n, scn.sim.save_every, dtype=np.float64)[:: scn.dispersion.trajectory_every]
    return k * np.float64(scn.sim.dt)


# ---------------------------------------------------------------------------------- runners

_RUNNERS: OrderedDict = OrderedDict()
_RUNNERS_MAX = 8


def _runner(scn: Scenario, controller: str, devices: Sequence[Any]):
    """(jitted chunk function, batch sharding, replicated sharding), cached per config."""
    key = (scn, controller, tuple(devices))
    hit = _RUNNERS.get(key)
    if hit is not None:
        _RUNNERS.move_to_end(key)
        return hit
    rollout = make_rollout(scn, controller)
    mesh = Mesh(np.asarray(devices, dtype=object), ("batch",))
    batched = jax.vmap(rollout, in_axes=(None, 0))
    fn = jax.jit(
        jax.shard_map(
            batched,
            mesh=mesh,
            in_specs=(P(), P("batch")),
            out_specs=P("batch"),
            check_vma=False,  # diffrax's internal while loops carry unvarying zeros
        )
    )
    hit = (fn, NamedSharding(mesh, P("batch")), NamedSharding(mesh, P()))
    _RUNNERS[key] = hit
    while len(_RUNNERS) > _RUNNERS_MAX:
        _RUNNERS.popitem(last=False)
    return hit


def _run_chunk(runner, base_key, lo: int, hi: int, padded: int) -> dict[str, np.ndarray]:
    fn, batch_sharding, rep_sharding = runner
    idx = np.arange(lo, lo + padded, dtype=np.int32)  # padding past hi is computed and dropped
    out = fn(jax.device_put(base_key, rep_sharding), jax.device_put(idx, batch_sharding))
    out = jax.device_get(out)
    res = {k: np.asarray(v)[: hi - lo] for k, v in out.items()}
    res["index"] = idx[: hi - lo].astype(np.int64)
    return res


# ---------------------------------------------------------------------------------- storage


def controller_fingerprint(scn: Scenario, controller: str = "smc") -> str:
    """sha256 of what the registered controller is for this scenario: its class, its
    primitive static fields and every array of its parameters (e.g. network weights), so a
    name re-registered with other weights is another configuration."""
    ctrl, params = _spec(controller).make(scn, build.resolve_dtype(scn.sim.dtype))
    h = hashlib.sha256(type(ctrl).__qualname__.encode("utf-8"))
    if dataclasses.is_dataclass(ctrl):
        for f in dataclasses.fields(ctrl):
            v = getattr(ctrl, f.name, None)
            if isinstance(v, bool | int | float | str):
                h.update(f"{f.name}={v!r};".encode())
    for leaf in jax.tree.leaves(params):
        a = jnp.asarray(leaf)
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a = jax.random.key_data(a)
        a = np.asarray(a)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def config_hash(scn: Scenario, n: int, seed: int, chunk_size: int, controller: str) -> str:
    """sha256 of the resolved scenario TOML, the sweep's arguments and the controller's
    :func:`controller_fingerprint`."""
    h = hashlib.sha256()
    h.update(scn.to_toml().encode("utf-8"))
    h.update(b"\0")
    args = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "n": int(n),
        "seed": int(seed),
        "chunk_size": int(chunk_size),
        "controller": controller,
        "controller_fingerprint": controller_fingerprint(scn, controller),
    }
    h.update(json.dumps(args, sort_keys=True).encode("utf-8"))
    return h.hexdigest()


def _npz_bytes(arrays: Mapping[str, Any]) -> bytes:
    """An ``.npz`` (uncompressed) with fixed zip timestamps, so equal arrays give equal bytes."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for name, a in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asarray(a), allow_pickle=False)
    return buf.getvalue()


def _write_json(path: Path, obj: Any) -> None:
    _atomic_write(path, (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode("utf-8"))


def _chunk_name(c: int) -> str:
    return f"chunk_{c:05d}.npz"


def _load_chunk(path: Path, chash: str, c: int, lo: int, hi: int) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:
        raise MonteCarloError(
            f"{path}: unreadable chunk file ({type(exc).__name__}: {exc}); delete it to "
            "recompute that chunk"
        ) from None
    if str(data.pop(_HASH_KEY, "")) != chash or int(data.pop(_CHUNK_KEY, -1)) != c:
        raise MonteCarloError(f"{path}: chunk file of another configuration or chunk")
    if not np.array_equal(data.get("index"), np.arange(lo, hi)):
        raise MonteCarloError(f"{path}: chunk file holds the wrong rollouts")
    return data


def _diff_text(out: Path, old: Mapping[str, Any], new: Mapping[str, Any]) -> str:
    args = ("n", "seed", "chunk_size", "controller")
    diffs = [f"{k}: {old.get(k)!r} -> {new[k]!r}" for k in args if old.get(k) != new[k]]
    try:
        old_scn = Scenario.load(out / "scenario.toml").to_dict()
        new_scn = Scenario.from_toml(new["scenario_toml"]).to_dict()
        for sec, entries in new_scn.items():
            for k, v in entries.items():
                if old_scn.get(sec, {}).get(k) != v:
                    diffs.append(f"{sec}.{k}: {old_scn.get(sec, {}).get(k)!r} -> {v!r}")
    except (OSError, ConfigError):
        diffs.append("scenario: (stored scenario.toml unreadable)")
    if not diffs and old.get("controller_fingerprint") != new["controller_fingerprint"]:
        diffs.append(f"controller {new['controller']!r}: other parameters (e.g. network weights)")
    return "; ".join(diffs[:8]) + (" ..." if len(diffs) > 8 else "")


def _prepare_dir(out: Path, manifest: dict, scn_toml: str, cleanup: bool) -> dict:
    """Create the sweep directory or check that it holds this configuration."""
    if out.exists() and not out.is_dir():
        raise MonteCarloError(f"{out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    mpath = out / "manifest.json"
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text("utf-8"))
        except (OSError, ValueError) as exc:
            raise MonteCarloError(f"{mpath}: unreadable manifest ({exc})") from None
        if not isinstance(old, dict) or old.get("format") != FORMAT:
            raise MonteCarloError(f"{mpath} is not an rvdjax Monte Carlo manifest")
        if old.get("config_hash") != manifest["config_hash"]:
            raise MonteCarloError(
                f"{out} holds a Monte Carlo run of another configuration (config hash "
                f"{str(old.get('config_hash'))[:12]}..., this run "
                f"{manifest['config_hash'][:12]}...; differences: "
                f"{_diff_text(out, old, {**manifest, 'scenario_toml': scn_toml})}). "
                "Refusing to overwrite it: choose another output directory or delete it."
            )
        if cleanup:
            for name in os.listdir(out):
                if name.startswith(".") and name.endswith(".tmp"):
                    try:
                        os.unlink(out / name)
                    except FileNotFoundError:  # pragma: no cover
                        pass
        return old
    stray = [e for e in os.listdir(out) if not (e.startswith(".") and e.endswith(".tmp"))]
    if stray:
        raise MonteCarloError(
            f"{out} is not empty and has no manifest.json (found {', '.join(sorted(stray)[:5])}"
            f"{' ...' if len(stray) > 5 else ''}): refusing to write into it"
        )
    _atomic_write(out / "scenario.toml", scn_toml.encode("utf-8"))
    _write_json(mpath, manifest)
    return manifest


# ------------------------------------------------------------------------------- statistics


def classify(metrics: Mapping[str, np.ndarray], disp: DispersionConfig) -> dict[str, np.ndarray]:
    """Per-rollout booleans: ``finite``, ``diverged``, ``failed``, ``docked``."""
    n = np.asarray(metrics["final_position_error"]).shape[0]
    finite = np.asarray(metrics["finite"], bool).copy() if "finite" in metrics else np.ones(n, bool)
    for k in FINITE_KEYS:
        a = np.asarray(metrics[k]).reshape(n, -1)
        finite &= np.all(np.isfinite(a), axis=1)
    with np.errstate(invalid="ignore"):
        pe = np.asarray(metrics["final_position_error"])
        ae = np.asarray(metrics["final_attitude_error"])
        diverged = finite & ((pe > disp.diverged_position) | (ae > disp.diverged_attitude))
        docked = finite & (pe < disp.dock_position) & (ae < disp.dock_attitude)
    return {"finite": finite, "diverged": diverged, "failed": ~finite | diverged, "docked": docked}


def _stats(x: np.ndarray) -> dict[str, Any]:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"n": 0, "mean": None, **{f"p{p}": None for p in PERCENTILES}, "max": None}
    q = np.percentile(x, PERCENTILES)
    return {
        "n": int(x.size),
        "mean": float(np.mean(x)),
        **{f"p{p}": float(v) for p, v in zip(PERCENTILES, q, strict=True)},
        "max": float(np.max(x)),
    }


def _indices(mask: np.ndarray, index: np.ndarray, limit: int = 100) -> list[int]:
    return [int(i) for i in index[mask][:limit]]


def summarize(
    metrics: Mapping[str, np.ndarray], disp: DispersionConfig, *, extra: Mapping | None = None
) -> dict[str, Any]:
    """The statistics of ``summary.json`` from per-rollout ``metrics`` (plain numpy).

    Counts: ``n``, ``n_finite``, ``n_nonfinite``, ``n_diverged``, ``n_failed`` (non-finite or
    diverged), ``n_docked``; ``success_rate = n_docked / n``; the first 100 indices of each
    failure kind. ``stats[name]``: n, mean, p5, p50, p95, max over the rollouts that did not
    fail; for the times, rollouts that never settled (``inf``) go to ``n_not_settled``.
    """
    cls = classify(metrics, disp)
    n = int(cls["finite"].shape[0])
    index = np.asarray(metrics.get("index", np.arange(n)))
    ok = ~cls["failed"]
    stats: dict[str, Any] = {}
    for k in STAT_METRICS:
        if k not in metrics:
            continue
        x = np.asarray(metrics[k], dtype=np.float64)[ok]
        if k in TIME_METRICS:
            settled = np.isfinite(x)
            stats[k] = {**_stats(x[settled]), "n_not_settled": int(np.sum(~settled))}
        else:
            stats[k] = _stats(x)
    n_docked = int(np.sum(cls["docked"]))
    out = {
        "n": n,
        "n_finite": int(np.sum(cls["finite"])),
        "n_nonfinite": int(np.sum(~cls["finite"])),
        "n_diverged": int(np.sum(cls["diverged"])),
        "n_failed": int(np.sum(cls["failed"])),
        "n_docked": n_docked,
        "success_rate": n_docked / n if n else None,
        "criterion": {
            "dock_position_m": disp.dock_position,
            "dock_attitude_rad": disp.dock_attitude,
            "diverged_position_m": disp.diverged_position,
            "diverged_attitude_rad": disp.diverged_attitude,
            "settle_position_m": disp.settle_position,
            "settle_attitude_rad": disp.settle_attitude,
            "reach_threshold": disp.reach_threshold,
        },
        "nonfinite_indices": _indices(~cls["finite"], index),
        "diverged_indices": _indices(cls["diverged"], index),
        "stats": stats,
    }
    if extra:
        out.update(extra)
    return out


def envelope(
    t: np.ndarray, position_error: np.ndarray, attitude_error: np.ndarray, ok: np.ndarray
) -> dict[str, np.ndarray]:
    """Median and 5-95 % band over the rollouts ``ok`` of ``[n, M]`` error histories."""
    out: dict[str, np.ndarray] = {"t": np.asarray(t)}
    for name, a in (("position_error", position_error), ("attitude_error", attitude_error)):
        a = np.asarray(a)[np.asarray(ok)]
        if a.shape[0] == 0:
            q = np.full((len(PERCENTILES), a.shape[1]), np.nan)
        else:
            q = np.percentile(a, PERCENTILES, axis=0)
        for p, row in zip(PERCENTILES, q, strict=True):
            out[f"{name}_p{p}"] = row
    return out


# ------------------------------------------------------------------------------------ plots


def _png(fig) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()


def plot(result: MonteCarloResult, directory: str | os.PathLike[str]) -> list[Path]:
    """Write ``envelope.png``, ``hist_settling_time.png``, ``hist_delta_v.png`` (Agg, no
    pyplot state); returns the paths written."""
    from matplotlib.figure import Figure

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    s = result.summary
    d = result.scenario.dispersion
    n_ok = s["n"] - s["n_failed"]
    note = f"n = {s['n']}, failed {s['n_failed']} (excluded), docked {s['n_docked']}"

    env = result.envelope
    if env is not None:
        fig = Figure(figsize=(7.5, 6.5), constrained_layout=True)
        axes = fig.subplots(2, 1, sharex=True)
        for ax, name, unit, thr in (
            (axes[0], "position_error", "m", d.dock_position),
            (axes[1], "attitude_error", "rad", d.dock_attitude),
        ):
            t = env["t"]
            lo, med, hi = (env[f"{name}_p{p}"] for p in PERCENTILES)
            ax.fill_between(t, lo, hi, alpha=0.3, label="5-95 %")
            ax.plot(t, med, lw=1.5, label="median")
            ax.axhline(thr, color="k", ls="--", lw=1, label=f"docking threshold {thr:g} {unit}")
            ax.set_yscale("log")
            ax.set_ylabel(f"{name.replace('_', ' ')} [{unit}]")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(loc="upper right", fontsize=8)
        axes[1].set_xlabel("t [s]")
        axes[0].set_title(f"Monte Carlo envelope over {n_ok} rollouts ({note})", fontsize=9)
        p = directory / "envelope.png"
        _atomic_write(p, _png(fig))
        written.append(p)

    ok = ~result.classes["failed"]
    t_reach = s["reaching_time_bound_s"]
    fig = Figure(figsize=(7.5, 4.5), constrained_layout=True)
    ax = fig.subplots()
    ts = result.metrics["settling_time"][ok]
    tr = result.metrics["reach_time"][ok]
    ts, tr = ts[np.isfinite(ts)], tr[np.isfinite(tr)]
    hi = max([t_reach] + [float(np.max(a)) for a in (ts, tr) if a.size]) * 1.05
    bins = np.linspace(0.0, hi, 41)
    if ts.size:
        ax.hist(ts, bins=bins, alpha=0.7, label=f"settling time ({ts.size})")
    if tr.size:
        ax.hist(tr, bins=bins, histtype="step", lw=1.5, label=f"reach time of s ({tr.size})")
    ax.axvline(t_reach, color="r", ls="--", label=f"fixed-time reaching bound {t_reach:.3g} s")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("rollouts")
    ax.set_title(
        f"settling (|e_p| < {d.settle_position:g} m, |e_R| < {d.settle_attitude:g} rad); "
        f"not settled: {s['stats']['settling_time']['n_not_settled']}; {note}",
        fontsize=8,
    )
    ax.legend(fontsize=8)
    p = directory / "hist_settling_time.png"
    _atomic_write(p, _png(fig))
    written.append(p)

    fig = Figure(figsize=(7.5, 4.5), constrained_layout=True)
    ax = fig.subplots()
    dv = result.metrics["delta_v"][ok]
    if dv.size:
        ax.hist(dv, bins=40)
    ax.set_xlabel("delta-V [m/s]")
    ax.set_ylabel("rollouts")
    ax.set_title(f"delta-V ({note})", fontsize=9)
    p = directory / "hist_delta_v.png"
    _atomic_write(p, _png(fig))
    written.append(p)
    return written


# ------------------------------------------------------------------------------------- API


@dataclasses.dataclass
class MonteCarloResult:
    """A finished sweep.

    ``metrics``: per-rollout arrays in rollout order (the content of ``results.npz``: scalar
    metrics, final state errors, ``draw_*``, ``index`` and the ``classify`` booleans);
    ``classes``: :func:`classify`; ``summary``: the ``summary.json`` dict; ``envelope``:
    :func:`envelope` (None without stored trajectories); ``trajectory``: the decimated
    trajectories ``traj_*`` with ``t`` (in-memory runs only, else None: read the chunk files);
    ``out``: the directory (None in memory).
    """

    scenario: Scenario
    n: int
    seed: int
    chunk_size: int
    controller: str
    config_hash: str
    metrics: dict[str, np.ndarray]
    classes: dict[str, np.ndarray]
    summary: dict[str, Any]
    envelope: dict[str, np.ndarray] | None
    trajectory: dict[str, np.ndarray] | None
    out: Path | None


class _NullBar:
    def update(self, k: int) -> None:
        pass

    def set_postfix_str(self, s: str, refresh: bool = True) -> None:
        pass

    def close(self) -> None:
        pass


class _PrintBar:
    """Fallback progress report without tqdm: one line per chunk on stderr."""

    def __init__(self, total: int, initial: int):
        self.total, self.n, self.n0, self.t0 = total, initial, initial, time.perf_counter()

    def update(self, k: int) -> None:
        self.n += k
        rate = (self.n - self.n0) / max(time.perf_counter() - self.t0, 1e-9)
        print(
            f"montecarlo: {self.n}/{self.total} rollouts, {rate:.1f} rollouts/s",
            file=sys.stderr,
            flush=True,
        )

    def set_postfix_str(self, s: str, refresh: bool = True) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return _NullBar()
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return _PrintBar(total, initial)
    return tqdm(
        total=total,
        initial=initial,
        unit="rollout",
        desc="montecarlo",
        dynamic_ncols=True,
        smoothing=0.3,
    )


def _log(quiet: bool, msg: str) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def _check_args(n: int, seed: int, chunk_size: int) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n < 2**31:
        raise MonteCarloError(f"n = {n!r} is invalid: need an integer 1 <= n < 2^31")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise MonteCarloError(f"seed = {seed!r} is invalid: need an integer >= 0")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise MonteCarloError(f"chunk_size = {chunk_size!r} is invalid: need an integer >= 1")


def run_montecarlo(
    scn: Scenario,
    n: int,
    *,
    seed: int = 0,
    chunk_size: int = 256,
    out: str | os.PathLike[str] | None = None,
    controller: str = "smc",
    quiet: bool = False,
    progress: bool = True,
    devices: Sequence[Any] | None = None,
    on_chunk: Callable[[int, int], None] | None = None,
) -> MonteCarloResult:
    """Run (or resume) a sweep of ``n`` rollouts; see the module docstring.

    Args:
        scn: the scenario, including its ``[dispersion]`` section.
        n: number of rollouts; ``seed``: base seed (rollout i uses ``rollout_key(seed, i)``).
        chunk_size: rollouts per jitted call and per stored chunk (bounds the memory).
        out: directory to store and resume from; None keeps everything in memory (and
            runs every chunk in this process, even in a multi-process job).
        controller: a name of :data:`CONTROLLERS`.
        quiet: no messages and no progress bar; ``progress``: show the progress bar.
        devices: the devices of the mesh (default ``jax.local_devices()``).
        on_chunk: called as ``on_chunk(chunk_index, rollouts_done)`` after each chunk is
            stored (a hook for tests and tools; an exception raised there stops the sweep
            with every stored chunk kept).

    Returns:
        a :class:`MonteCarloResult` (on multi-host runs, every process gets it after the
        final barrier, read back from ``out``).
    """
    _check_args(n, seed, chunk_size)
    _spec(controller)
    devices = list(jax.local_devices() if devices is None else devices)
    n_chunks = math.ceil(n / chunk_size)
    ndev = len(devices)
    padded = ndev * math.ceil(chunk_size / ndev)
    chash = config_hash(scn, n, seed, chunk_size, controller)
    pidx, pcount = jax.process_index(), jax.process_count()
    if out is None:  # in memory: this process runs every chunk
        pidx, pcount = 0, 1
    owned = [c for c in range(n_chunks) if c % pcount == pidx]
    bounds = {c: (c * chunk_size, min(n, (c + 1) * chunk_size)) for c in range(n_chunks)}

    outdir = None if out is None else Path(out)
    scn_toml = scn.to_toml()
    manifest = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "config_hash": chash,
        "n": n,
        "seed": seed,
        "chunk_size": chunk_size,
        "controller": controller,
        "controller_fingerprint": controller_fingerprint(scn, controller),
        "n_chunks": n_chunks,
        "scenario": "scenario.toml",
        "rvdjax_version": _version(),
        "jax_version": jax.__version__,
        "status": "running",
        "chunks": [
            {
                "chunk": c,
                "file": _chunk_name(c),
                "start": bounds[c][0],
                "stop": bounds[c][1],
                "status": "pending",
            }
            for c in range(n_chunks)
        ],
    }
    memory: dict[int, dict[str, np.ndarray]] = {}
    done: set[int] = set()
    if outdir is not None:
        if pidx == 0:
            manifest = _prepare_dir(outdir, manifest, scn_toml, cleanup=pcount == 1)
        _barrier(pcount, "rvdjax.montecarlo.start")
        if pidx != 0:
            manifest = _prepare_dir(outdir, manifest, scn_toml, cleanup=False)
        for c in owned:
            path = outdir / _chunk_name(c)
            if path.exists():
                _load_chunk(path, chash, c, *bounds[c])  # verify, never trust a name alone
                done.add(c)
        if pidx == 0:
            _update_manifest(outdir, manifest, n_chunks)
        if done:
            _log(quiet, f"montecarlo: resuming {outdir}: {len(done)}/{len(owned)} chunks done")

    todo = [c for c in owned if c not in done]
    total = sum(bounds[c][1] - bounds[c][0] for c in owned)
    initial = sum(bounds[c][1] - bounds[c][0] for c in done)
    runner = _runner(scn, controller, devices) if todo else None
    base_key = jax.random.key(seed)
    bar = _progress(total, initial, progress and not quiet)
    t0 = time.perf_counter()
    n_done = initial
    try:
        for c in todo:
            lo, hi = bounds[c]
            res = _run_chunk(runner, base_key, lo, hi, padded)
            if outdir is not None:
                arrays = {_HASH_KEY: np.asarray(chash), _CHUNK_KEY: np.asarray(c), **res}
                _atomic_write(outdir / _chunk_name(c), _npz_bytes(arrays))
                if pidx == 0:
                    _update_manifest(outdir, manifest, n_chunks)
            else:
                memory[c] = res
            n_done += hi - lo
            bar.update(hi - lo)
            bar.set_postfix_str(f"chunk {c + 1}/{n_chunks}", refresh=False)
            if on_chunk is not None:
                on_chunk(c, n_done)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    computed = total - initial
    timing = {
        "this_session_rollouts": computed,
        "this_session_wall_s": wall,
        "this_session_rollouts_per_s": computed / wall if computed and wall > 0 else None,
        "devices": [str(dv) for dv in devices],
        "process_count": pcount,
    }
    if outdir is None:
        chunks = (memory[c] for c in range(n_chunks))
        return _finalize(scn, n, seed, chunk_size, controller, chash, chunks, None, timing)
    _barrier(pcount, "rvdjax.montecarlo.done")
    if pidx == 0:
        chunks = (
            _load_chunk(outdir / _chunk_name(c), chash, c, *bounds[c]) for c in range(n_chunks)
        )
        result = _finalize(scn, n, seed, chunk_size, controller, chash, chunks, outdir, timing)
        _update_manifest(outdir, manifest, n_chunks, complete=True)
    _barrier(pcount, "rvdjax.montecarlo.final")
    if pidx != 0:
        result = load_results(outdir)
    return result


def _barrier(pcount: int, name: str) -> None:
    if pcount > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _version() -> str:
    from rvdjax import __version__

    return __version__


def _update_manifest(out: Path, manifest: dict, n_chunks: int, complete: bool = False) -> None:
    """Record which chunk files exist (and their sha256 once) and the run status."""
    for entry in manifest["chunks"]:
        if entry["status"] != "done" and (out / entry["file"]).exists():
            entry["status"] = "done"
            entry["sha256"] = hashlib.sha256((out / entry["file"]).read_bytes()).hexdigest()
    n_done = sum(e["status"] == "done" for e in manifest["chunks"])
    manifest["chunks_done"] = n_done
    manifest["status"] = "complete" if complete else "running"
    _write_json(out / "manifest.json", manifest)


def _one_line(s: Mapping[str, Any]) -> str:
    st = s["stats"]["settling_time"]
    f = lambda x: "n/a" if x is None else f"{x:.3g} s"
    return (
        f"{s['n']} rollouts, docked {s['n_docked']} ({100 * s['success_rate']:.1f} %), failed "
        f"{s['n_failed']} (non-finite {s['n_nonfinite']}, diverged {s['n_diverged']}); "
        f"settling time p50 {f(st['p50'])}, p95 {f(st['p95'])}, "
        f"not settled {st['n_not_settled']}"
    )


def _finalize(scn, n, seed, chunk_size, controller, chash, chunks, outdir, timing):
    """Concatenate chunks (streaming), compute statistics, write results, summary and plots."""
    d = scn.dispersion
    parts: dict[str, list[np.ndarray]] = {}
    traj: dict[str, list[np.ndarray]] = {}
    pos_hist: list[np.ndarray] = []
    att_hist: list[np.ndarray] = []
    for res in chunks:
        for k, v in res.items():
            if k in TRAJECTORY_KEYS:
                if outdir is None:
                    traj.setdefault(k, []).append(v)
            else:
                parts.setdefault(k, []).append(v)
        if d.trajectory:
            pos_hist.append(np.linalg.norm(res["traj_rel_position"], axis=-1))
            att_hist.append(res["traj_attitude_error"])
    metrics = {k: np.concatenate(v) for k, v in parts.items()}
    classes = classify(metrics, d)
    c = scn.controller
    t_reach = float(np.max(reaching_time_bound(np.asarray(c.ks1), np.asarray(c.ks2), c.l1, c.l2)))
    t_slide = float(sliding_time_bound(c.k1, c.k2, c.l1, c.l2))
    extra = {
        "config_hash": chash,
        "seed": seed,
        "chunk_size": chunk_size,
        "controller": controller,
        "reaching_time_bound_s": t_reach,
        "sliding_time_bound_s_G_identity": t_slide,
        "timing": timing,
    }
    summary = summarize(metrics, d, extra=extra)
    env = None
    if d.trajectory:
        t = trajectory_times(scn)
        env = envelope(t, np.concatenate(pos_hist), np.concatenate(att_hist), ~classes["failed"])
    trajectory = None
    if outdir is None and d.trajectory:
        trajectory = {"t": trajectory_times(scn), **{k: np.concatenate(v) for k, v in traj.items()}}
    metrics.update(classes)
    result = MonteCarloResult(
        scenario=scn,
        n=n,
        seed=seed,
        chunk_size=chunk_size,
        controller=controller,
        config_hash=chash,
        metrics=metrics,
        classes=classes,
        summary=summary,
        envelope=env,
        trajectory=trajectory,
        out=outdir,
    )
    if outdir is not None:
        _atomic_write(outdir / "results.npz", _npz_bytes(metrics))
        if env is not None:
            _atomic_write(outdir / "envelope.npz", _npz_bytes(env))
        _write_json(outdir / "summary.json", summary)
        plot(result, outdir)
    return result


def load_results(out: str | os.PathLike[str]) -> MonteCarloResult:
    """Read a finished sweep's directory back (results.npz, summary.json, envelope.npz)."""
    out = Path(out)
    try:
        manifest = json.loads((out / "manifest.json").read_text("utf-8"))
        summary = json.loads((out / "summary.json").read_text("utf-8"))
        with np.load(out / "results.npz", allow_pickle=False) as z:
            metrics = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise MonteCarloError(f"{out}: not a finished Monte Carlo sweep ({exc})") from None
    env = None
    if (out / "envelope.npz").exists():
        with np.load(out / "envelope.npz", allow_pickle=False) as z:
            env = {k: z[k] for k in z.files}
    scn = Scenario.load(out / "scenario.toml")
    classes = {k: metrics[k] for k in ("finite", "diverged", "failed", "docked")}
    return MonteCarloResult(
        scenario=scn,
        n=manifest["n"],
        seed=manifest["seed"],
        chunk_size=manifest["chunk_size"],
        controller=manifest["controller"],
        config_hash=manifest["config_hash"],
        metrics=metrics,
        classes=classes,
        summary=summary,
        envelope=env,
        trajectory=None,
        out=out,
    )


def load_trajectories(out: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The stored decimated trajectories of a finished sweep, concatenated in rollout order.

    ``t`` [M] and ``traj_*`` [n, M, ...] (reads every chunk file: memory ~ n * M).
    """
    out = Path(out)
    manifest = json.loads((out / "manifest.json").read_text("utf-8"))
    scn = Scenario.load(out / "scenario.toml")
    if not scn.dispersion.trajectory:
        raise MonteCarloError(f"{out}: no trajectories stored (dispersion.trajectory = false)")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in TRAJECTORY_KEYS}
    for e in manifest["chunks"]:
        data = _load_chunk(
            out / e["file"], manifest["config_hash"], e["chunk"], e["start"], e["stop"]
        )
        for k in TRAJECTORY_KEYS:
            parts[k].append(data[k])
    return {"t": trajectory_times(scn), **{k: np.concatenate(v) for k, v in parts.items()}}


# -------------------------------------------------------------------------------------- CLI


def register_cli(subparsers) -> argparse.ArgumentParser:
    """Add the ``montecarlo`` subcommand to an ``argparse`` subparsers object."""
    from rvdjax.cli import add_scenario_args

    p = subparsers.add_parser(
        "montecarlo",
        help="run (or resume) a Monte Carlo sweep",
        description="Run or resume a Monte Carlo sweep of a scenario's [dispersion] section. "
        "Rerunning the same command resumes; another configuration in an existing --out "
        "directory is an error.",
    )
    add_scenario_args(p, "--set sim.horizon=10 (s)")
    p.add_argument(
        "--n", type=int, required=True, metavar="N", help="number of rollouts (required)"
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        metavar="S",
        help="base seed: rollout i draws from fold_in(key(S), i) (default: sim.seed, 0 for "
        "the paper)",
    )
    p.add_argument(
        "--controller",
        default="smc",
        metavar="NAME",
        help=f"controller (one of: {', '.join(sorted(CONTROLLERS))}; default smc)",
    )
    p.add_argument(
        "--chunk-size",
        type=int,
        default=256,
        metavar="C",
        help="rollouts per jitted call and per stored chunk file; bounds the memory (default "
        "256); part of the configuration, so a resume needs the same value",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages")
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="output directory (required; rerun with the same arguments to resume)",
    )
    p.add_argument(
        "--cpu-devices",
        type=int,
        default=None,
        metavar="K",
        help="expose K CPU devices to shard over (default: one per CPU core, when JAX has not "
        "started yet and XLA_FLAGS does not set it; no effect on accelerators)",
    )
    p.set_defaults(func=run_cli)
    return p


def _configure_cpu_devices(k: int | None) -> None:
    """Split the host CPU into ``k`` JAX devices (default: one per core) if JAX has not started.

    XLA runs one CPU device on about one core, so a sweep only uses every core when each is a
    device. Must happen before JAX's first operation; afterwards an explicit ``k`` that does
    not match is an error and the default does nothing.
    """
    if k is not None and k < 1:
        raise MonteCarloError(f"--cpu-devices = {k} is invalid: need >= 1")
    if k is None and "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    if k is None:
        affinity = getattr(os, "sched_getaffinity", None)
        want = len(affinity(0)) if affinity else (os.cpu_count() or 1)
    else:
        want = k
    try:
        jax.config.update("jax_num_cpu_devices", want)
    except RuntimeError:  # JAX already started
        have = len(jax.devices("cpu"))
        if k is not None and have != k:
            raise MonteCarloError(
                f"--cpu-devices {k}: JAX already started with {have} CPU devices"
            ) from None


def run_cli(args: argparse.Namespace) -> int:
    """Run the ``montecarlo`` subcommand; returns the exit status (2: bad input, 130: SIGINT)."""
    from rvdjax.cli import CLIError, _load_scenario, check_dtype, error_line

    try:
        _configure_cpu_devices(getattr(args, "cpu_devices", None))
        scn = _load_scenario(args.config)
        if args.set:
            scn = scn.with_overrides(args.set)
        check_dtype(scn)  # e.g. float64 without JAX's x64 mode: one line, not a traceback
        seed = scn.sim.seed if args.seed is None else args.seed
        res = run_montecarlo(
            scn,
            args.n,
            seed=seed,
            chunk_size=args.chunk_size,
            out=args.out,
            controller=args.controller,
            quiet=args.quiet,
        )
    except (ConfigError, MonteCarloError, CLIError, OSError) as exc:
        print(error_line("rvdjax montecarlo", exc), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"rvdjax montecarlo: interrupted; finished chunks are kept in {args.out}: rerun "
            "the same command to resume",
            file=sys.stderr,
        )
        return 130
    if not args.quiet:
        print(_one_line(res.summary))
        print(f"results: {Path(args.out) / 'summary.json'}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rvdjax.montecarlo --n N --out DIR ...`` (same options as the subcommand)."""
    from rvdjax import cli

    return cli.main(["montecarlo", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
