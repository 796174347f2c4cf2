"""Scenario configuration: every parameter of a rendezvous-and-docking run.

A :class:`Scenario` is a frozen (hashable) dataclass made of one frozen dataclass per section
(``earth``, ``orbit``, ``target``, ``chaser``, ``docking``, ``initial``, ``disturbance``,
``controller``, ``noise``, ``mismatch``, ``sim``). The TOML table names are the attribute
names. Values are plain Python scalars, vectors are tuples of floats and matrices tuples of
tuples of floats (no JAX arrays), so a scenario can be a static argument of a jitted function.

Every value is validated when a section is constructed (``__post_init__``) and therefore also
when a scenario is loaded. Every error is a :class:`ConfigError` (a ``ValueError``) whose
message names the field by its dotted path, the offending value and the valid range, e.g.
``controller.l1 = 1.2 is invalid: need 0 < l1 < 1``.

The defaults are the paper's scenario (Sahoo & Sinha, arXiv:2502.09517) completed with the
reconstructed values of ``shared/paper/NOTES.md`` ("Parameters the paper does not give"); most of
them (orbit, gains, initial state, disturbance, docking configuration) are not in the paper.
One deliberate departure: the paper's target inertia J_t = diag(150, 50, 50) violates the
triangle inequality of principal moments (150 > 50 + 50), so no rigid body has it. The default
is the physical variant diag(133.3, 66.7, 66.7); the paper's value is accepted only with
``target.allow_nonphysical_inertia = true`` (and a ``UserWarning``), see
``Scenario.paper(paper_target_inertia=True)``.

All field metadata (unit, description, valid range) lives in one place, the ``_field(...)``
declarations below; validation messages and the comments of :meth:`Scenario.to_toml` are
generated from it.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import tomllib
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

__all__ = [
    "ConfigError",
    "EarthConfig",
    "OrbitConfig",
    "TargetConfig",
    "ChaserConfig",
    "DockingConfig",
    "InitialConfig",
    "DisturbanceConfig",
    "ControllerConfig",
    "NoiseConfig",
    "MismatchConfig",
    "SimConfig",
    "DispersionConfig",
    "NNConfig",
    "TuneConfig",
    "Scenario",
    "DISTURBANCE_KINDS",
    "SOLVERS",
    "DTYPES",
    "MODES",
    "POSE_DISPERSIONS",
    "TUNE_WHAT",
    "TUNE_BASELINES",
    "PAPER_TARGET_INERTIA",
    "reference",
]


class ConfigError(ValueError):
    """An invalid scenario parameter. ``path`` is the dotted field name when there is one."""

    def __init__(self, message: str, path: str | None = None):
        super().__init__(message)
        self.path = path


DISTURBANCE_KINDS = ("none", "sinusoid", "constant", "random")
SOLVERS = ("euler", "heun", "midpoint", "ralston", "bosh3", "rk4", "tsit5", "dopri5", "dopri8")
DTYPES = ("float64", "float32")
MODES = ("sampled", "continuous")
POSE_DISPERSIONS = ("none", "gaussian", "gaussian_cov", "uniform")

#: The paper's target inertia (kg m^2). Nonphysical: 150 > 50 + 50.
PAPER_TARGET_INERTIA = ((150.0, 0.0, 0.0), (0.0, 50.0, 0.0), (0.0, 0.0, 50.0))

_META = "rvdjax"  # key of the dataclass field metadata
_SYM_RTOL = 1e-9  # |J - J^T| <= _SYM_RTOL * max|J|
_TRIANGLE_RTOL = 1e-9  # largest moment <= sum of the others + _TRIANGLE_RTOL * largest
_PSD_ATOL = 1e-12  # min eigenvalue >= -_PSD_ATOL * max(1, max|cov|)


# --------------------------------------------------------------------------------------------
# Field metadata
# --------------------------------------------------------------------------------------------


def _num(x: float) -> str:
    """A bound as written in a rule: 0 rather than 0.0."""
    if isinstance(x, float) and x.is_integer():
        return str(int(x))
    return repr(x)


@dataclasses.dataclass(frozen=True)
class _Range:
    """A numeric interval; ``text(name)`` and ``contains(x)`` are the only sources of truth."""

    lo: float | None = None
    hi: float | None = None
    lo_incl: bool = False
    hi_incl: bool = False
    allow_inf: bool = False  # +-inf accepted (still within the bounds); nan never is

    def contains(self, x: float) -> bool:
        if isinstance(x, float) and (math.isnan(x) or (math.isinf(x) and not self.allow_inf)):
            return False
        if self.lo is not None and not (x >= self.lo if self.lo_incl else x > self.lo):
            return False
        if self.hi is not None and not (x <= self.hi if self.hi_incl else x < self.hi):
            return False
        return True

    def text(self, name: str, integer: bool = False) -> str:
        lo_op = "<=" if self.lo_incl else "<"
        hi_op = "<=" if self.hi_incl else "<"
        if self.lo is not None and self.hi is not None:
            s = f"{_num(self.lo)} {lo_op} {name} {hi_op} {_num(self.hi)}"
        elif self.lo is not None:
            s = f"{name} {'>=' if self.lo_incl else '>'} {_num(self.lo)}"
        elif self.hi is not None:
            s = f"{name} {hi_op} {_num(self.hi)}"
        else:
            return f"{name} finite" + (" or inf" if self.allow_inf else "")
        if integer:
            s += " (integer)"
        elif self.allow_inf:
            s += " (inf allowed)"
        elif self.lo is None or self.hi is None:
            s += " (finite)"
        return s


_FINITE = _Range()
_POS = _Range(lo=0.0)
_NONNEG = _Range(lo=0.0, lo_incl=True)

# check(value, section, path) -> None if valid, else a detail appended to the message
_Check = Callable[[Any, Any, str], "str | None"]


@dataclasses.dataclass(frozen=True)
class _Info:
    kind: str  # "float" | "int" | "bool" | "str" | "vector" | "matrix"
    unit: str
    doc: str
    size: int = 0  # vector length or matrix dimension
    range: _Range | None = None  # scalar range, or per-entry range of a vector
    choices: tuple[str, ...] = ()
    rule: str = ""  # further constraint, in words (checked by `check` or by Scenario)
    check: _Check | None = None
    broadcast: bool = False  # a vector field accepting one number for all entries

    def valid_text(self, name: str) -> str:
        """The valid range of field `name`, in words (used by messages and TOML comments)."""
        parts = []
        if self.kind == "bool":
            parts.append("true or false")
        if self.kind == "int" and self.range is None:
            parts.append("an integer")
        if self.range is not None:
            if self.kind == "vector":
                parts.append(f"every {self.range.text(name + '[i]')}")
            else:
                parts.append(self.range.text(name, integer=self.kind == "int"))
        elif self.kind == "vector":
            parts.append(f"every {name}[i] finite")
        if self.choices:
            parts.append("one of " + ", ".join(repr(c) for c in self.choices))
        if self.rule:
            parts.append(self.rule)
        return "; ".join(parts)


def _field(default: Any, kind: str, unit: str, doc: str, **kw: Any) -> Any:
    return dataclasses.field(default=default, metadata={_META: _Info(kind, unit, doc, **kw)})


def _info(cls: type, name: str) -> _Info:
    return cls.__dataclass_fields__[name].metadata[_META]


def _diag(*d: float) -> tuple[tuple[float, ...], ...]:
    n = len(d)
    return tuple(tuple(float(d[i]) if i == j else 0.0 for j in range(n)) for i in range(n))


# --------------------------------------------------------------------------------------------
# Coercion (types) and checks (ranges)
# --------------------------------------------------------------------------------------------


def _bad(path: str, value: Any, need: str, detail: str = "") -> ConfigError:
    msg = f"{path} = {value!r} is invalid: need {need}"
    if detail:
        msg += f" ({detail})"
    return ConfigError(msg, path)


def _as_float(v: Any, path: str) -> float:
    if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Real):
        raise _bad(path, v, "a number", f"got {type(v).__name__}")
    try:
        return float(v)
    except (OverflowError, ValueError) as exc:
        raise _bad(path, v, "a number representable as a float", str(exc)) from None


def _as_seq(v: Any, n: int, path: str, what: str) -> list[Any]:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, str | bytes) or not isinstance(v, Sequence):
        raise _bad(path, v, what, f"got {type(v).__name__}")
    if len(v) != n:
        raise _bad(path, v, what, f"got length {len(v)}")
    return list(v)


def _coerce(v: Any, info: _Info, path: str) -> Any:
    k = info.kind
    if k == "float":
        return _as_float(v, path)
    if k == "int":
        if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Integral):
            raise _bad(path, v, "an integer", f"got {type(v).__name__}")
        return int(v)
    if k == "bool":
        if not isinstance(v, bool | np.bool_):
            raise _bad(path, v, "true or false", f"got {type(v).__name__}")
        return bool(v)
    if k == "str":
        if not isinstance(v, str):
            raise _bad(path, v, "a string", f"got {type(v).__name__}")
        return v
    n = info.size
    if k == "vector":
        if info.broadcast and isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_):
            return (_as_float(v, path),) * n
        what = f"a list of {n} numbers" + (" (or one number)" if info.broadcast else "")
        seq = _as_seq(v, n, path, what)
        return tuple(_as_float(x, f"{path}[{i}]") for i, x in enumerate(seq))
    if k == "matrix":
        what = f"a {n}x{n} matrix (a list of {n} lists of {n} numbers)"
        rows = _as_seq(v, n, path, what)
        return tuple(
            tuple(
                _as_float(x, f"{path}[{i}][{j}]") for j, x in enumerate(_as_seq(r, n, path, what))
            )
            for i, r in enumerate(rows)
        )
    raise AssertionError(k)  # pragma: no cover


def _check(v: Any, info: _Info, path: str, name: str, obj: Any) -> None:
    rng = info.range
    if rng is not None:
        if info.kind == "vector":
            for i, x in enumerate(v):
                if not rng.contains(x):
                    raise _bad(path, v, info.valid_text(name), f"{name}[{i}] = {x!r}")
        elif not rng.contains(v):
            raise _bad(path, v, rng.text(name, integer=info.kind == "int"))
    elif info.kind == "vector" and not all(math.isfinite(x) for x in v):
        raise _bad(path, v, info.valid_text(name))
    if info.choices and v not in info.choices:
        raise _bad(path, v, "one of " + ", ".join(repr(c) for c in info.choices))
    if info.check is not None:
        detail = info.check(v, obj, path)
        if detail is not None:
            raise _bad(path, v, info.rule, detail)


def _validate(obj: Any) -> None:
    """Coerce every field of a section (types), then check it (ranges and rules)."""
    fields = dataclasses.fields(obj)
    for f in fields:
        path = f"{obj.section}.{f.name}"
        object.__setattr__(obj, f.name, _coerce(getattr(obj, f.name), f.metadata[_META], path))
    for f in fields:
        path = f"{obj.section}.{f.name}"
        _check(getattr(obj, f.name), f.metadata[_META], path, f.name, obj)


def _matrix_basics(m: np.ndarray) -> str | None:
    if not np.all(np.isfinite(m)):
        return "entries must be finite"
    asym = float(np.max(np.abs(m - m.T)))
    if asym > _SYM_RTOL * float(np.max(np.abs(m))):
        return f"not symmetric: max |M - M^T| = {asym!r}"
    return None


def _check_inertia(v: Any, obj: Any, path: str) -> str | None:
    j = np.array(v, dtype=float)
    detail = _matrix_basics(j)
    if detail:
        return detail
    eig = np.linalg.eigvalsh(0.5 * (j + j.T))
    if eig[0] <= 0.0:
        return f"not positive definite: eigenvalues {tuple(float(e) for e in eig)}"
    a, b, c = (float(e) for e in eig)  # ascending
    if c - (a + b) > _TRIANGLE_RTOL * c:
        what = (
            f"principal moments ({a!r}, {b!r}, {c!r}) violate the triangle inequality: "
            f"{c!r} > {a!r} + {b!r}, no rigid body has this inertia"
        )
        if obj.allow_nonphysical_inertia:
            warnings.warn(
                f"{path}: {what}; accepted because {obj.section}.allow_nonphysical_inertia = true",
                UserWarning,
                stacklevel=6,
            )
            return None
        return f"{what}; set {obj.section}.allow_nonphysical_inertia = true to accept it anyway"
    return None


def _check_cov(v: Any, obj: Any, path: str) -> str | None:
    m = np.array(v, dtype=float)
    detail = _matrix_basics(m)
    if detail:
        return detail
    lo = float(np.linalg.eigvalsh(0.5 * (m + m.T))[0])
    if lo < -_PSD_ATOL * max(1.0, float(np.max(np.abs(m)))):
        return f"not positive semi-definite: smallest eigenvalue {lo!r}"
    return None


def _check_horizon(v: float, obj: Any, path: str) -> str | None:
    return None if v >= obj.dt else f"sim.dt = {obj.dt!r}"


def _check_interval(v: Any, obj: Any, path: str) -> str | None:
    return None if v[0] <= v[1] else f"lo = {v[0]!r} > hi = {v[1]!r}"


def _check_above(other: str) -> _Check:
    def check(v: float, obj: Any, path: str) -> str | None:
        lo = getattr(obj, other)
        return None if v > lo else f"{obj.section}.{other} = {lo!r}"

    return check


_INERTIA_RULE = (
    "a symmetric positive definite 3x3 matrix whose principal moments satisfy the triangle "
    "inequality (each <= sum of the other two) unless allow_nonphysical_inertia = true"
)
_COV_RULE = "a symmetric positive semi-definite 6x6 matrix"
_PERIGEE_RULE = "perigee radius a*(1 - e) > earth.radius"


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------


class _Section:
    section: ClassVar[str]

    def __post_init__(self) -> None:
        _validate(self)

    def to_dict(self) -> dict[str, Any]:
        """Field name -> value, vectors and matrices as (nested) lists."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Any:
        """Build the section from a mapping; unknown keys are an error, missing keys default."""
        if not isinstance(d, Mapping):
            raise ConfigError(
                f"[{cls.section}] must be a table of keys, got {type(d).__name__}", cls.section
            )
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = [k for k in d if k not in names]
        if unknown:
            raise ConfigError(
                f"unknown key(s) {', '.join(f'{cls.section}.{k}' for k in unknown)}; "
                f"valid keys of [{cls.section}]: {', '.join(names)}",
                f"{cls.section}.{unknown[0]}",
            )
        return cls(**d)


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return v


@dataclasses.dataclass(frozen=True)
class EarthConfig(_Section):
    """Central body (Earth) constants."""

    section: ClassVar[str] = "earth"
    mu: float = _field(3.986004418e14, "float", "m^3/s^2", "gravitational parameter", range=_POS)
    j2: float = _field(1.08263e-3, "float", "-", "J2 zonal harmonic coefficient", range=_FINITE)
    radius: float = _field(6378137.0, "float", "m", "equatorial radius", range=_POS)


@dataclasses.dataclass(frozen=True)
class OrbitConfig(_Section):
    """Target's initial osculating orbit (Molniya-type; reconstructed, not in the paper)."""

    section: ClassVar[str] = "orbit"
    a: float = _field(26_600e3, "float", "m", "semi-major axis", range=_POS, rule=_PERIGEE_RULE)
    e: float = _field(
        0.72, "float", "-", "eccentricity", range=_Range(0.0, 1.0, lo_incl=True), rule=_PERIGEE_RULE
    )
    i_deg: float = _field(63.4, "float", "deg", "inclination", range=_FINITE)
    raan_deg: float = _field(
        0.0, "float", "deg", "right ascension of the ascending node", range=_FINITE
    )
    argp_deg: float = _field(270.0, "float", "deg", "argument of perigee", range=_FINITE)
    nu_deg: float = _field(0.0, "float", "deg", "true anomaly at t = 0", range=_FINITE)
    j2: bool = _field(True, "bool", "", "include the J2 perturbation in the orbital dynamics")


def _mass(default: float, who: str) -> Any:
    return _field(default, "float", "kg", f"{who} mass", range=_POS)


def _inertia(default: Any, who: str) -> Any:
    return _field(
        default,
        "matrix",
        "kg m^2",
        f"{who} inertia about its centre of mass, body frame",
        size=3,
        rule=_INERTIA_RULE,
        check=_check_inertia,
    )


def _allow(who: str) -> Any:
    return _field(
        False,
        "bool",
        "",
        f"accept a {who} inertia that violates the triangle inequality (with a warning)",
    )


def _vec3(default: tuple[float, ...], unit: str, doc: str) -> Any:
    return _field(default, "vector", unit, doc, size=3)


@dataclasses.dataclass(frozen=True)
class TargetConfig(_Section):
    """Target spacecraft: rigid body and initial attitude state."""

    section: ClassVar[str] = "target"
    mass: float = _mass(110.0, "target")
    inertia: tuple[tuple[float, ...], ...] = _inertia(_diag(133.3, 66.7, 66.7), "target")
    allow_nonphysical_inertia: bool = _allow("target")
    attitude_rotvec_deg: tuple[float, ...] = _vec3(
        (60.0, 90.0, 60.0), "deg", "initial attitude R_target/ECI as a rotation vector"
    )
    omega: tuple[float, ...] = _vec3((0.0, 0.0, 0.0011), "rad/s", "initial body angular rate")


@dataclasses.dataclass(frozen=True)
class ChaserConfig(_Section):
    """Chaser spacecraft: rigid body (its initial state is in [initial])."""

    section: ClassVar[str] = "chaser"
    mass: float = _mass(100.0, "chaser")
    inertia: tuple[tuple[float, ...], ...] = _inertia(_diag(50.0, 100.0, 50.0), "chaser")
    allow_nonphysical_inertia: bool = _allow("chaser")


def _rotvec_deg_to_matrix(rotvec_deg: Sequence[float]) -> np.ndarray:
    """Rodrigues' formula (numpy, float64) for a rotation vector in degrees."""
    phi = np.deg2rad(np.asarray(rotvec_deg, dtype=float))
    t = float(np.linalg.norm(phi))
    k = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if t < 1e-12:
        return np.eye(3) + k
    k = k / t
    return np.eye(3) + math.sin(t) * k + (1.0 - math.cos(t)) * (k @ k)


@dataclasses.dataclass(frozen=True)
class DockingConfig(_Section):
    """Docking configuration D (chosen, not in the paper): docked means the ports coincide."""

    section: ClassVar[str] = "docking"
    rotation_rotvec_deg: tuple[float, ...] = _vec3(
        (0.0, 0.0, 180.0),
        "deg",
        "desired chaser attitude in the target frame R_D, as a rotation vector (R_z(pi): faces it)",
    )
    target_port: tuple[float, ...] = _vec3((1.0, 0.0, 0.0), "m", "docking port, target frame")
    chaser_port: tuple[float, ...] = _vec3((1.0, 0.0, 0.0), "m", "docking port, chaser frame")

    def desired_pose(self) -> np.ndarray:
        """D = (R_D, p_D) as a 4x4 homogeneous matrix, p_D = target_port - R_D @ chaser_port."""
        r = _rotvec_deg_to_matrix(self.rotation_rotvec_deg)
        g = np.eye(4)
        g[:3, :3] = r
        g[:3, 3] = np.asarray(self.target_port) - r @ np.asarray(self.chaser_port)
        return g


@dataclasses.dataclass(frozen=True)
class InitialConfig(_Section):
    """Chaser's initial state relative to the target, target frame (scenario A)."""

    section: ClassVar[str] = "initial"
    position: tuple[float, ...] = _vec3(
        (50.0, 50.0, 50.0), "m", "chaser origin relative to the target origin, target frame"
    )
    velocity: tuple[float, ...] = _vec3(
        (0.5, 0.6, -0.5), "m/s", "d/dt of position as seen in the target frame"
    )
    attitude_error_rotvec_deg: tuple[float, ...] = _vec3(
        (30.0, -40.0, 20.0), "deg", "attitude error R_D^T R_h as a rotation vector"
    )
    omega_rel: tuple[float, ...] = _vec3(
        (0.01, -0.02, 0.015), "rad/s", "relative angular velocity, chaser body frame"
    )


@dataclasses.dataclass(frozen=True)
class DisturbanceConfig(_Section):
    """Bounded external disturbance force and torque (unknown to the controller)."""

    section: ClassVar[str] = "disturbance"
    kind: str = _field("sinusoid", "str", "", "disturbance model", choices=DISTURBANCE_KINDS)
    amplitude: float = _field(0.005, "float", "N and N m", "amplitude per axis", range=_NONNEG)
    frequency: float = _field(0.1, "float", "rad/s", "angular frequency", range=_NONNEG)
    phase: float = _field(0.0, "float", "rad", "phase", range=_FINITE)
    on_target: bool = _field(False, "bool", "", "also apply the disturbance to the target")


def _gains6(doc: str) -> Any:
    return _field(
        (1.0,) * 6,
        "vector",
        "-",
        doc + ", per axis [rot x, y, z, trans x, y, z]",
        size=6,
        range=_POS,
        broadcast=True,
    )


@dataclasses.dataclass(frozen=True)
class ControllerConfig(_Section):
    """Fixed-time sliding mode controller gains (chosen, the paper gives none)."""

    section: ClassVar[str] = "controller"
    k1: float = _field(0.5, "float", "-", "sliding surface gain of sig^l1(rho)", range=_POS)
    k2: float = _field(0.5, "float", "-", "sliding surface gain of sig^l2(rho)", range=_POS)
    l1: float = _field(0.5, "float", "-", "sliding surface exponent < 1", range=_Range(0.0, 1.0))
    l2: float = _field(1.5, "float", "-", "sliding surface exponent > 1", range=_Range(lo=1.0))
    ks1: tuple[float, ...] = _gains6("reaching-law gain of sig^l1(s)")
    ks2: tuple[float, ...] = _gains6("reaching-law gain of sig^l2(s)")
    force_limit: float = _field(
        math.inf,
        "float",
        "N",
        "force saturation per axis (inf: none)",
        range=_Range(lo=0.0, allow_inf=True),
    )
    torque_limit: float = _field(
        math.inf,
        "float",
        "N m",
        "torque saturation per axis (inf: none)",
        range=_Range(lo=0.0, allow_inf=True),
    )
    q1_epsilon: float = _field(
        1e-4,
        "float",
        "rad or m",
        "regularisation of |rho|^(l1-1) at rho = 0 (keep dt*k1*l1*eps^(l1-1) < 1)",
        range=_POS,
    )


@dataclasses.dataclass(frozen=True)
class NoiseConfig(_Section):
    """Measurement noise in the tangent space, E_noisy = exp(hat(m)) E, m ~ N(0, cov)."""

    section: ClassVar[str] = "noise"
    pose: bool = _field(True, "bool", "", "add tangent-space noise to the measured pose error")
    pose_cov: tuple[tuple[float, ...], ...] = _field(
        _diag(0.01, 0.01, 0.01, 0.05, 0.05, 0.05),
        "matrix",
        "rad^2, m^2",
        "pose noise covariance, rotation first",
        size=6,
        rule=_COV_RULE,
        check=_check_cov,
    )
    twist: bool = _field(False, "bool", "", "add noise to the measured relative twist")
    twist_cov: tuple[tuple[float, ...], ...] = _field(
        _diag(1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4),
        "matrix",
        "(rad/s)^2, (m/s)^2",
        "twist noise covariance, rotation first",
        size=6,
        rule=_COV_RULE,
        check=_check_cov,
    )


@dataclasses.dataclass(frozen=True)
class MismatchConfig(_Section):
    """Controller's nominal model vs the plant: nominal = true * factor."""

    section: ClassVar[str] = "mismatch"
    mass_factor: float = _field(1.0, "float", "-", "nominal / true mass", range=_POS)
    inertia_factor: float = _field(1.0, "float", "-", "nominal / true inertia", range=_POS)


@dataclasses.dataclass(frozen=True)
class SimConfig(_Section):
    """Simulation settings."""

    section: ClassVar[str] = "sim"
    dt: float = _field(0.01, "float", "s", "control period", range=_POS)
    horizon: float = _field(
        20.0,
        "float",
        "s",
        "simulated duration",
        range=_POS,
        rule="horizon >= dt",
        check=_check_horizon,
    )
    substeps: int = _field(
        1, "int", "", "solver steps per control period", range=_Range(lo=1, lo_incl=True)
    )
    solver: str = _field(
        "rk4", "str", "", "ODE solver (fixed step; rk4: 4 stages)", choices=SOLVERS
    )
    dtype: str = _field("float64", "str", "", "floating point precision", choices=DTYPES)
    mode: str = _field(
        "sampled",
        "str",
        "",
        "control: zero-order hold per period, or evaluated continuously",
        choices=MODES,
    )
    seed: int = _field(0, "int", "", "random seed", range=_Range(lo=0, lo_incl=True))
    save_every: int = _field(
        1, "int", "", "store every k-th sample in the trajectory", range=_Range(lo=1, lo_incl=True)
    )


_DEG5 = math.radians(5.0)
_DEG10 = math.radians(10.0)


@dataclasses.dataclass(frozen=True)
class DispersionConfig(_Section):
    """Monte Carlo dispersions about the nominal scenario and the criteria of its statistics.

    Rollout i perturbs the nominal initial pose on the right (chaser body frame),
    h_0 = h_nom exp(hat(xi)), xi = [rotation (rad); translation (m)]; adds Gaussian noise to
    the nominal relative twist; scales the controller's nominal chaser mass and inertia by
    mismatch.*_factor * U(1 - spread, 1 + spread); multiplies the disturbance amplitude by
    U(disturbance_scale) and adds U(disturbance_phase) to its phase (the random kind also gets
    its own key). Measurement noise is switched by [noise]. See ``rvdjax.montecarlo``.
    """

    section: ClassVar[str] = "dispersion"
    pose: str = _field(
        "gaussian",
        "str",
        "",
        "initial pose dispersion: none, gaussian (pose_std), gaussian_cov (pose_cov) or "
        "uniform (pose_half_width)",
        choices=POSE_DISPERSIONS,
    )
    pose_std: tuple[float, ...] = _field(
        (_DEG5,) * 3 + (1.0,) * 3,
        "vector",
        "rad, m",
        "per-axis standard deviation of xi, rotation first (pose = gaussian)",
        size=6,
        range=_NONNEG,
    )
    pose_cov: tuple[tuple[float, ...], ...] = _field(
        _diag(*(_DEG5**2,) * 3, 1.0, 1.0, 1.0),
        "matrix",
        "rad^2, m^2",
        "covariance of xi, rotation first (pose = gaussian_cov)",
        size=6,
        rule=_COV_RULE,
        check=_check_cov,
    )
    pose_half_width: tuple[float, ...] = _field(
        (_DEG10,) * 3 + (2.0,) * 3,
        "vector",
        "rad, m",
        "half-widths of the box xi ~ U(-w, w), rotation first (pose = uniform)",
        size=6,
        range=_NONNEG,
    )
    twist_std: tuple[float, ...] = _field(
        (0.005,) * 3 + (0.05,) * 3,
        "vector",
        "rad/s, m/s",
        "standard deviation of the Gaussian added to the initial relative twist sigma "
        "(chaser body frame, rotation first; 0: none)",
        size=6,
        range=_NONNEG,
    )
    mass_spread: float = _field(
        0.1,
        "float",
        "-",
        "nominal chaser mass factor mismatch.mass_factor * U(1 - spread, 1 + spread)",
        range=_Range(0.0, 1.0, lo_incl=True),
    )
    inertia_spread: float = _field(
        0.1,
        "float",
        "-",
        "nominal chaser inertia factor mismatch.inertia_factor * U(1 - spread, 1 + spread)",
        range=_Range(0.0, 1.0, lo_incl=True),
    )
    disturbance_scale: tuple[float, ...] = _field(
        (0.5, 1.5),
        "vector",
        "-",
        "[lo, hi]: disturbance amplitude multiplied by U(lo, hi)",
        size=2,
        range=_NONNEG,
        rule="lo <= hi",
        check=_check_interval,
    )
    disturbance_phase: tuple[float, ...] = _field(
        (0.0, 2.0 * math.pi),
        "vector",
        "rad",
        "[lo, hi]: U(lo, hi) added to the disturbance phase",
        size=2,
        range=_FINITE,
        rule="lo <= hi",
        check=_check_interval,
    )
    dock_position: float = _field(
        0.05, "float", "m", "docked: final port position error below this", range=_POS
    )
    dock_attitude: float = _field(
        0.01, "float", "rad", "docked: final attitude error below this", range=_POS
    )
    settle_position: float = _field(
        0.1,
        "float",
        "m",
        "settling band of the port position error (settled: stays below it)",
        range=_POS,
    )
    settle_attitude: float = _field(
        0.05,
        "float",
        "rad",
        "settling band of the attitude error angle (settled: stays below it)",
        range=_POS,
    )
    reach_threshold: float = _field(
        0.1,
        "float",
        "rad/s, m/s",
        "reach band: reached when every |s_i| (controller's s) has entered |s_i| < this",
        range=_POS,
    )
    diverged_position: float = _field(
        10.0,
        "float",
        "m",
        "failed (diverged): final port position error above this",
        range=_POS,
        rule="diverged_position > dock_position",
        check=_check_above("dock_position"),
    )
    diverged_attitude: float = _field(
        0.5,
        "float",
        "rad",
        "failed (diverged): final attitude error above this",
        range=_POS,
        rule="diverged_attitude > dock_attitude",
        check=_check_above("dock_attitude"),
    )
    trajectory: bool = _field(
        True, "bool", "", "store a decimated trajectory per rollout (for the envelope plot)"
    )
    trajectory_every: int = _field(
        10,
        "int",
        "",
        "decimation of the stored trajectory: every k-th recorded sample",
        range=_Range(lo=1, lo_incl=True),
    )


def _pair(default: tuple[float, float], unit: str, doc: str) -> Any:
    return _field(default, "vector", unit, doc + " [rotational, translational]", size=2, range=_POS)


@dataclasses.dataclass(frozen=True)
class NNConfig(_Section):
    """NN-tuned SMC of Sec. 3.3: networks, online adaptation, offline training (rvdjax.nn).

    The gain network, the estimator (actor) and the critic see 36 features
    [rho(t), rho(t-1), s(t), s(t-1), phi_s(t), phi_s(t-1)], each mapped by asinh(x / scale)
    with the scales below; they run every period_steps control periods. Reaching gains are
    ks = ks0 (floor + (cap - floor) logistic(z0 + u)), exactly ks0 at u = 0. Offline training
    data: conventional fixed-time SMC rollouts of the [initial] scenario (A) and of scenario B
    (the scenario_b_* keys), each rollout with constant gains ks0 * gain_spread^U(-1, 1).
    """

    section: ClassVar[str] = "nn"
    hidden: int = _field(
        16,
        "int",
        "",
        "sigmoid units in the hidden layer of each network",
        range=_Range(lo=1, lo_incl=True),
    )
    period_steps: int = _field(
        10,
        "int",
        "",
        "the networks run (and the gains change) every period_steps control periods",
        range=_Range(lo=1, lo_incl=True),
    )
    rho_scale: tuple[float, ...] = _pair((0.1, 0.2), "rad, m", "feature scale of rho")
    s_scale: tuple[float, ...] = _pair((0.2, 0.3), "rad/s, m/s", "feature scale of s")
    phi_scale: tuple[float, ...] = _pair(
        (0.5, 0.7), "rad/s^2, m/s^2", "feature scale of phi_s and of the commanded acceleration"
    )
    gain_floor: float = _field(0.1, "float", "-", "lower bound of ks / ks0", range=_Range(0.0, 1.0))
    gain_cap: float = _field(3.0, "float", "-", "upper bound of ks / ks0", range=_Range(lo=1.0))
    alpha: float = _field(
        1.0, "float", "-", "online learning rate of the momentum update (0: off)", range=_NONNEG
    )
    gamma: float = _field(
        0.5,
        "float",
        "-",
        "momentum rate of the online update",
        range=_Range(0.0, 1.0, lo_incl=True),
    )
    r1: float = _field(1.0, "float", "-", "reward weight of the estimation error", range=_NONNEG)
    r2: float = _field(0.1, "float", "-", "reward weight of the control effort", range=_NONNEG)
    discount: float = _field(
        0.9,
        "float",
        "-",
        "discount factor of the critic's TD error",
        range=_Range(0.0, 1.0, hi_incl=True),
    )
    value_weight: float = _field(
        0.0,
        "float",
        "-",
        "weight of -V (critic) in the gain network's offline loss (0: the paper's J only)",
        range=_NONNEG,
    )
    gain_reg: float = _field(
        0.01, "float", "-", "L2 weight on the gain offsets u in the offline loss", range=_NONNEG
    )
    train_rollouts: int = _field(
        16, "int", "", "training rollouts per scenario", range=_Range(lo=1, lo_incl=True)
    )
    heldout_rollouts: int = _field(
        4, "int", "", "held-out rollouts per scenario", range=_Range(lo=1, lo_incl=True)
    )
    train_steps: int = _field(
        2000, "int", "", "optimizer steps per network", range=_Range(lo=1, lo_incl=True)
    )
    learning_rate: float = _field(3e-3, "float", "-", "Adam learning rate", range=_POS)
    gain_spread: float = _field(
        2.0,
        "float",
        "-",
        "dataset gains ks0 * gain_spread^U(-1, 1), per rollout and axis",
        range=_Range(lo=1.0, lo_incl=True),
    )
    seed: int = _field(
        0, "int", "", "seed of initialisation and data", range=_Range(lo=0, lo_incl=True)
    )
    scenario_b_position: tuple[float, ...] = _vec3(
        (-30.0, 40.0, -20.0), "m", "scenario B: initial.position"
    )
    scenario_b_velocity: tuple[float, ...] = _vec3(
        (-0.4, 0.3, 0.5), "m/s", "scenario B: initial.velocity"
    )
    scenario_b_attitude_error_rotvec_deg: tuple[float, ...] = _vec3(
        (60.0, -50.0, 40.0), "deg", "scenario B: initial.attitude_error_rotvec_deg (88 deg)"
    )
    scenario_b_omega_rel: tuple[float, ...] = _vec3(
        (-0.015, 0.01, 0.02), "rad/s", "scenario B: initial.omega_rel"
    )


TUNE_WHAT = ("gains", "network")
TUNE_BASELINES = ("cmaes", "random")


def _weight(default: float, unit: str, doc: str) -> Any:
    return _field(default, "float", unit, "objective weight of " + doc, range=_NONNEG)


@dataclasses.dataclass(frozen=True)
class TuneConfig(_Section):
    """Differentiable controller tuning (rvdjax.tune): objective, optimiser, budget, baseline.

    Objective of one Monte Carlo rollout ([dispersion] draws, [noise] on as configured):
    J = weight_position int |port error| dt + weight_attitude int angle dt
    + weight_delta_v delta_v + weight_torque_impulse torque_impulse
    + weight_chattering chattering
    + weight_limit int sum_i [max(0, |F_i| / force_limit - 1) + max(0, |M_i| / torque_limit - 1)] dt
    (integrals over the recorded samples, every control period, or every record_every in
    training; delta_v, torque_impulse and chattering at full rate, see rvdjax.closed_loop).
    Adam minimises the batch mean of J divided by its initial validation value.
    """

    section: ClassVar[str] = "tune"
    what: str = _field(
        "gains",
        "str",
        "",
        "what is tuned: the static SMC gains, or the gain network of the NN-tuned SMC",
        choices=TUNE_WHAT,
    )
    weight_position: float = _weight(1.0, "1/(m s)", "the integral of the port position error")
    weight_attitude: float = _weight(10.0, "1/(rad s)", "the integral of the attitude error angle")
    weight_delta_v: float = _weight(0.1, "s/m", "delta-V")
    weight_torque_impulse: float = _weight(0.01, "1/(N m s)", "the torque impulse")
    weight_chattering: float = _weight(
        1e-4, "s/N or s/(N m)", "chattering (total variation of the control per second)"
    )
    weight_limit: float = _weight(1.0, "1/s", "the integral of the relative actuator excess")
    force_limit: float = _field(
        500.0,
        "float",
        "N",
        "per-axis force above which the objective penalises (inf: no penalty)",
        range=_Range(lo=0.0, allow_inf=True),
    )
    torque_limit: float = _field(
        100.0,
        "float",
        "N m",
        "per-axis torque above which the objective penalises (inf: no penalty)",
        range=_Range(lo=0.0, allow_inf=True),
    )
    steps: int = _field(
        200, "int", "", "optimizer steps (gradient tuning)", range=_Range(lo=1, lo_incl=True)
    )
    batch: int = _field(
        32, "int", "", "Monte Carlo rollouts per optimizer step", range=_Range(lo=1, lo_incl=True)
    )
    learning_rate: float = _field(
        0.05,
        "float",
        "-",
        "Adam learning rate of the free gains (log / logit coordinates, normalised objective)",
        range=_POS,
    )
    network_learning_rate: float = _field(
        0.005,
        "float",
        "-",
        "Adam learning rate of the gain network's weights (what = network)",
        range=_POS,
    )
    clip_norm: float = _field(
        1.0,
        "float",
        "-",
        "clip_by_global_norm threshold on the gradient of the normalised objective",
        range=_POS,
    )
    horizon: float = _field(
        0.0,
        "float",
        "s",
        "training horizon (truncated if < sim.horizon; 0: sim.horizon); validation and test "
        "always use sim.horizon",
        range=_NONNEG,
    )
    record_every: int = _field(
        1,
        "int",
        "",
        "training objective sampled (and rollouts checkpointed in blocks) every k control "
        "periods: 1 is exact, k > 1 stores n/k + k instead of n carries but samples the "
        "error and limit integrals coarsely (0: the divisor of n nearest sqrt(n)); "
        "validation and test always sample every period",
        range=_Range(lo=0, lo_incl=True),
    )
    checkpoint: bool = _field(
        True, "bool", "", "rematerialise the rollout under the gradient (bounded memory)"
    )
    validation_rollouts: int = _field(
        128, "int", "", "held-out validation rollouts", range=_Range(lo=1, lo_incl=True)
    )
    validate_every: int = _field(
        10, "int", "", "validate every k optimizer steps", range=_Range(lo=1, lo_incl=True)
    )
    patience: int = _field(
        5,
        "int",
        "",
        "early stopping after this many validations without improvement (0: never)",
        range=_Range(lo=0, lo_incl=True),
    )
    min_delta: float = _field(
        1e-3,
        "float",
        "-",
        "relative validation improvement that counts for early stopping",
        range=_NONNEG,
    )
    checkpoint_every: int = _field(
        10,
        "int",
        "",
        "write the resumable checkpoint every k optimizer steps",
        range=_Range(lo=1, lo_incl=True),
    )
    seed: int = _field(
        1,
        "int",
        "",
        "base seed of the training draws (step j uses rollouts j*batch ... (j+1)*batch-1)",
        range=_Range(lo=0, lo_incl=True),
    )
    validation_seed: int = _field(
        2, "int", "", "base seed of the validation rollouts", range=_Range(lo=0, lo_incl=True)
    )
    test_seed: int = _field(
        3, "int", "", "base seed of the held-out test rollouts", range=_Range(lo=0, lo_incl=True)
    )
    baseline: str = _field(
        "cmaes",
        "str",
        "",
        "gradient-free baseline at equal rollout budget",
        choices=TUNE_BASELINES,
    )
    population: int = _field(
        8,
        "int",
        "",
        "baseline candidates per generation (each on the same batch of rollouts)",
        range=_Range(lo=2, lo_incl=True),
    )
    baseline_sigma: float = _field(
        0.3, "float", "-", "baseline initial step size in the free parameters", range=_POS
    )


# --------------------------------------------------------------------------------------------
# TOML writer (for this schema: bool, int, float, str, vectors and matrices of floats)
# --------------------------------------------------------------------------------------------

_TOML_ESCAPES = {
    '"': '\\"',
    "\\": "\\\\",
    "\b": "\\b",
    "\t": "\\t",
    "\n": "\\n",
    "\f": "\\f",
    "\r": "\\r",
}


def _toml_str(s: str) -> str:
    out = []
    for ch in s:
        if ch in _TOML_ESCAPES:
            out.append(_TOML_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest repr that round-trips; always has '.', 'e' (valid TOML floats)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, tuple | list):
        if v and isinstance(v[0], tuple | list):  # matrix: one row per line
            return "[\n" + "".join(f"    {_toml_value(r)},\n" for r in v) + "]"
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")  # pragma: no cover


# --------------------------------------------------------------------------------------------
# Scenario
# --------------------------------------------------------------------------------------------


def _section_field(cls: type) -> Any:
    return dataclasses.field(default_factory=cls)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Every parameter of a run; the defaults are the paper's scenario (see the module doc)."""

    earth: EarthConfig = _section_field(EarthConfig)
    orbit: OrbitConfig = _section_field(OrbitConfig)
    target: TargetConfig = _section_field(TargetConfig)
    chaser: ChaserConfig = _section_field(ChaserConfig)
    docking: DockingConfig = _section_field(DockingConfig)
    initial: InitialConfig = _section_field(InitialConfig)
    disturbance: DisturbanceConfig = _section_field(DisturbanceConfig)
    controller: ControllerConfig = _section_field(ControllerConfig)
    noise: NoiseConfig = _section_field(NoiseConfig)
    mismatch: MismatchConfig = _section_field(MismatchConfig)
    sim: SimConfig = _section_field(SimConfig)
    dispersion: DispersionConfig = _section_field(DispersionConfig)
    nn: NNConfig = _section_field(NNConfig)
    tune: TuneConfig = _section_field(TuneConfig)

    def __post_init__(self) -> None:
        for name, cls in _SECTIONS.items():
            v = getattr(self, name)
            if isinstance(v, Mapping):
                object.__setattr__(self, name, cls.from_dict(v))
            elif not isinstance(v, cls):
                raise ConfigError(
                    f"{name} must be a {cls.__name__} or a mapping, got {type(v).__name__}", name
                )
        rp = self.orbit.a * (1.0 - self.orbit.e)
        if not rp > self.earth.radius:
            raise ConfigError(
                f"orbit.a = {self.orbit.a!r}, orbit.e = {self.orbit.e!r} is invalid: need "
                f"{_info(OrbitConfig, 'a').rule} = {self.earth.radius!r} m (got perigee radius "
                f"{rp!r} m, perigee altitude {rp - self.earth.radius!r} m)",
                "orbit.a",
            )

    # ---- constructors ----------------------------------------------------------------------

    @classmethod
    def paper(cls, *, paper_target_inertia: bool = False) -> Scenario:
        """The paper's scenario (the defaults).

        With ``paper_target_inertia=True`` the target gets the paper's nonphysical
        J_t = diag(150, 50, 50) (opting in with ``allow_nonphysical_inertia``, which warns).
        """
        if not paper_target_inertia:
            return cls()
        return cls(
            target=TargetConfig(inertia=PAPER_TARGET_INERTIA, allow_nonphysical_inertia=True)
        )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Scenario:
        """From ``{section: {key: value}}``; unknown sections/keys are errors, missing default."""
        if not isinstance(d, Mapping):
            raise ConfigError(f"a scenario must be a mapping of sections, got {type(d).__name__}")
        unknown = [k for k in d if k not in _SECTIONS]
        if unknown:
            raise ConfigError(
                f"unknown section(s) {', '.join(repr(k) for k in unknown)}; "
                f"valid sections: {', '.join(_SECTIONS)}",
                str(unknown[0]),
            )
        return cls(**{name: _SECTIONS[name].from_dict(sec) for name, sec in d.items()})

    @classmethod
    def from_toml(cls, text: str) -> Scenario:
        try:
            d = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"invalid TOML: {exc}") from None
        return cls.from_dict(d)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Scenario:
        with open(path, "rb") as f:
            data = f.read()
        try:
            return cls.from_toml(data.decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{os.fspath(path)}: not UTF-8 text: {exc}") from None
        except ConfigError as exc:
            raise ConfigError(f"{os.fspath(path)}: {exc}", exc.path) from None

    # ---- output ----------------------------------------------------------------------------

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """``{section: {key: value}}`` with vectors and matrices as (nested) lists."""
        return {name: getattr(self, name).to_dict() for name in _SECTIONS}

    def to_toml(self) -> str:
        """Every key, each preceded by a comment giving its meaning, unit and valid range."""
        lines = [
            "# rvdjax scenario. Every key is written; a missing key takes its default.",
            "# Defaults: the paper's scenario with the reconstructed values of NOTES.md.",
        ]
        for name in _SECTIONS:
            sec = getattr(self, name)
            lines += ["", f"# {type(sec).__doc__.strip().splitlines()[0]}", f"[{name}]"]
            for f in dataclasses.fields(sec):
                info: _Info = f.metadata[_META]
                unit = f" [{info.unit}]" if info.unit and info.unit != "-" else ""
                lines.append(f"# {info.doc}{unit}; valid: {info.valid_text(f.name)}")
                lines.append(f"{f.name} = {_toml_value(getattr(sec, f.name))}")
        return "\n".join(lines) + "\n"

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`to_toml` atomically (temp file in the same directory, then os.replace)."""
        from rvdjax._io import atomic_write

        atomic_write(path, self.to_toml().encode("utf-8"), keep_mode=True)

    def replace(self, **sections: Any) -> Scenario:
        """A copy with whole sections replaced; a mapping updates only the keys it names."""
        unknown = [k for k in sections if k not in _SECTIONS]
        if unknown:
            raise ConfigError(
                f"unknown section(s) {', '.join(repr(k) for k in unknown)}; "
                f"valid sections: {', '.join(_SECTIONS)}",
                unknown[0],
            )
        new = {}
        for name, v in sections.items():
            if isinstance(v, Mapping):
                v = _SECTIONS[name].from_dict({**getattr(self, name).to_dict(), **v})
            new[name] = v
        return dataclasses.replace(self, **new)

    def with_overrides(self, overrides: str | Iterable[str]) -> Scenario:
        """Apply ``"section.key=value"`` overrides (value parsed as TOML, else a bare string)."""
        if isinstance(overrides, str):
            overrides = [overrides]
        d = self.to_dict()
        for item in overrides:
            if not isinstance(item, str) or "=" not in item:
                raise ConfigError(f"override {item!r} is invalid: need 'section.key=value'")
            lhs, rhs = item.split("=", 1)
            parts = lhs.strip().split(".")
            if len(parts) != 2 or not all(parts):
                raise ConfigError(f"override {item!r} is invalid: need 'section.key=value'")
            sec, key = parts
            if sec not in _SECTIONS:
                raise ConfigError(
                    f"override {item!r}: unknown section {sec!r}; "
                    f"valid sections: {', '.join(_SECTIONS)}",
                    sec,
                )
            if key not in d[sec]:
                raise ConfigError(
                    f"override {item!r}: unknown key {sec}.{key}; "
                    f"valid keys of [{sec}]: {', '.join(d[sec])}",
                    f"{sec}.{key}",
                )
            d[sec][key] = _parse_override_value(rhs)
        return Scenario.from_dict(d)

    def ideal(self) -> Scenario:
        """A copy with an exact model (mismatch factors 1), no disturbance and no noise."""
        return dataclasses.replace(
            self,
            mismatch=MismatchConfig(mass_factor=1.0, inertia_factor=1.0),
            disturbance=dataclasses.replace(self.disturbance, kind="none"),
            noise=dataclasses.replace(self.noise, pose=False, twist=False),
        )


def _parse_override_value(text: str) -> Any:
    text = text.strip()
    try:
        parsed = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        return text
    if set(parsed) != {"v"}:  # e.g. "1\nx = 2": not a single value
        return text
    return parsed["v"]


_SECTIONS: dict[str, type] = {
    f.name: f.default_factory
    for f in dataclasses.fields(Scenario)  # type: ignore[misc]
}
assert all(cls.section == name for name, cls in _SECTIONS.items())


def reference() -> list[dict[str, Any]]:
    """Every key of a scenario with its metadata, in TOML order (for references and tools).

    One dict per key: ``section``, ``key``, ``kind`` (float, int, bool, str, vector, matrix),
    ``unit`` ("" or "-" when dimensionless), ``default`` (the paper scenario's value, plain
    Python), ``default_toml`` (that value as written by :meth:`Scenario.to_toml`), ``valid``
    (the valid range in words, as in validation messages), ``doc`` (the meaning) and
    ``section_doc`` (the docstring of the section's class). ``docs/configuration.md`` is
    generated from it (``docs/gen_configuration.py``).
    """
    rows = []
    for name, cls in _SECTIONS.items():
        sec = cls()
        for f in dataclasses.fields(sec):
            info: _Info = f.metadata[_META]
            value = getattr(sec, f.name)
            rows.append(
                {
                    "section": name,
                    "key": f.name,
                    "kind": info.kind,
                    "unit": info.unit,
                    "default": _plain(value),
                    "default_toml": _toml_value(value),
                    "valid": info.valid_text(f.name),
                    "doc": info.doc,
                    "section_doc": (cls.__doc__ or "").strip(),
                }
            )
    return rows
