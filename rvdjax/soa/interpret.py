"""The ``batch_last`` interpreter: a jaxpr evaluated on split/packed values, control flow
re-emitted around interpreted bodies (``rvdjax.soa``)."""

from __future__ import annotations

from collections.abc import Callable

import jax
from jax import lax
from jax.extend import core as jcore

from rvdjax.soa.registry import ELEMENTWISE, keyed, primitives
from rvdjax.soa.rules import (
    _LEADING_AXES,
    _REDUCE,
    _RESHAPE,
    _STRUCTURAL,
    _as_elementwise,
    _dot_general,
    _dynamic_slice,
    _dynamic_update_slice,
    _elementwise_split,
    _fallback,
    _reduce_split,
)
from rvdjax.soa.values import (
    _P,
    _S,
    _U,
    _conform,
    _flatten,
    _layout,
    _materialize,
    _small,
    _trace_scope,
    _unflatten,
    _Val,
)


def _eval(jaxpr, consts, args: list[_Val], n) -> list[_Val]:
    """Evaluate ``jaxpr`` on interpreter values; split values used more than once are
    materialised (:func:`_materialize`)."""
    env: dict = {}
    uses: dict = {}
    for eqn in jaxpr.eqns:
        for v in eqn.invars:
            if not isinstance(v, jcore.Literal):
                uses[v] = uses.get(v, 0) + (2 if eqn.primitive in _FAN_OUT else 1)
    for v in jaxpr.outvars:
        if not isinstance(v, jcore.Literal):
            uses[v] = uses.get(v, 0) + 1

    def read(v):
        if isinstance(v, jcore.Literal):
            return _Val(v.val, _U)
        return env[v]

    for v, c in zip(jaxpr.constvars, consts, strict=True):
        env[v] = _Val(c, _U)
    for v, a in zip(jaxpr.invars, args, strict=True):
        env[v] = a
    for eqn in jaxpr.eqns:
        vals = [read(v) for v in eqn.invars]
        outs = _apply(eqn, vals, n)
        for v, o in zip(eqn.outvars, outs, strict=True):
            if not isinstance(v, jcore.DropVar):
                if o.kind == _S and uses.get(v, 0) > 1:
                    o = _Val(_materialize(o.value), _S)
                env[v] = o
    return [read(v) for v in jaxpr.outvars]


# Uses of an operand that count as several: it reaches several entries of the output
# (products, broadcasts) or an unknown number of uses inside a sub-jaxpr.
_FAN_OUT = frozenset(primitives("dot_general broadcast_in_dim jit custom_jvp_call remat scan cond"))


def _apply(eqn, vals: list[_Val], n) -> list[_Val]:
    """One equation: its output values."""
    prim, params = eqn.primitive, eqn.params
    if not any(v.batched for v in vals):
        out = prim.bind(*(v.value for v in vals), **prim.get_bind_params(params))
        return [_Val(o, _U) for o in (out if prim.multiple_results else [out])]
    rule = _RULES.get(prim)
    if rule is not None:
        return rule(eqn, vals, n)
    split_ok = all(_small(v.aval) for v in eqn.outvars) and all(
        v.kind != _P or _small(a.aval) for v, a in zip(vals, eqn.invars, strict=True)
    )
    if prim in ELEMENTWISE:
        if split_ok:
            return [_Val(_elementwise_split(prim, params, vals, n), _S)]
        shape = eqn.outvars[0].aval.shape
        args = [_as_elementwise(v, shape, n) for v in vals]
        return [_Val(prim.bind(*args, **params), _P)]
    if prim in _REDUCE and split_ok:
        return [_Val(_reduce_split(_REDUCE[prim], vals[0].split(), params["axes"]), _S)]
    if prim in _LEADING_AXES:
        return [_Val(prim.bind(vals[0].packed(n), **params), _P)]
    structural = _STRUCTURAL.get(prim)
    if prim is _RESHAPE and (params.get("dimensions") is not None or len(vals) > 1):
        structural = None
    if structural is not None:
        split_rule, packed_rule = structural
        if split_ok and split_rule is not None:
            return [_Val(split_rule(eqn, vals), _S)]
        return [_Val(packed_rule(eqn, [v.packed(n) for v in vals], n), _P)]
    return _fallback(eqn, vals, n)


# -------------------------------------------------------------------------- control flow


def _any_batched(jaxpr, flags):
    """Conservative batched flags of ``jaxpr``'s outputs: an equation's outputs are batched
    when any of its inputs is (every rule here batches no less)."""
    env = dict(zip(jaxpr.invars, flags, strict=True))

    def read(v):
        return False if isinstance(v, jcore.Literal) else env.get(v, False)

    for eqn in jaxpr.eqns:
        f = any(read(v) for v in eqn.invars)
        for v in eqn.outvars:
            if not isinstance(v, jcore.DropVar):
                env[v] = f
    return [read(v) for v in jaxpr.outvars]


def _target_layout(v: _Val, aval, batched):
    if not batched:
        return (_U, None)
    if v.kind == _U:
        return (_S, tuple(aval.shape)) if _small(aval) else (_P, None)
    return _layout(v)


def _scan(eqn, vals, n):
    p = eqn.params
    nc, ncarry = p["num_consts"], p["num_carry"]
    body = p["jaxpr"]
    consts, init, xs = vals[:nc], vals[nc : nc + ncarry], vals[nc + ncarry :]
    flags = [v.batched for v in init]
    while True:  # fixed point of the carries' batchedness
        out = _any_batched(
            body.jaxpr, [v.batched for v in consts] + flags + [v.batched for v in xs]
        )
        new = [a or b for a, b in zip(flags, out[:ncarry], strict=True)]
        if new == flags:
            break
        flags = new
    carry_avals = [v.aval for v in eqn.invars[nc : nc + ncarry]]
    layouts = [_target_layout(v, a, f) for v, a, f in zip(init, carry_avals, flags, strict=True)]
    init = [
        v if lay[0] == _U else _conform(v, lay, n) for v, lay in zip(init, layouts, strict=True)
    ]
    xs = [v.unsplit(n) for v in xs]
    init_flat, _ = _flatten(init, n)
    xs_layouts = [(v.kind, None) for v in xs]
    ys_layouts: list = []

    def step(carry_flat, x_flat):
        carry = _unflatten(list(carry_flat), layouts)
        x = _unflatten(list(x_flat), xs_layouts)
        with _trace_scope():
            outs = _eval(body.jaxpr, body.consts, [*consts, *carry, *x], n)
        new_carry = [
            o if lay[0] == _U else _conform(o, lay, n)
            for o, lay in zip(outs[:ncarry], layouts, strict=True)
        ]
        ys = [o.unsplit(n) for o in outs[ncarry:]]
        ys_layouts[:] = [(y.kind, None) for y in ys]
        return _flatten(new_carry, n)[0], [y.value for y in ys]

    carry_flat, ys = lax.scan(
        step,
        init_flat,
        [v.value for v in xs],
        length=p["length"],
        reverse=p["reverse"],
        unroll=p["unroll"],
    )
    carry = _unflatten(list(carry_flat), layouts)
    return [*carry, *(_Val(y, lay[0]) for y, lay in zip(ys, ys_layouts, strict=True))]


def _cond(eqn, vals, n):
    if vals[0].batched:  # a batched branch index: every branch, then a select (as vmap does)
        return _fallback(eqn, vals, n, "batched branch index")
    branches = eqn.params["branches"]
    ops = [v.unsplit(n) for v in vals[1:]]
    want = [
        any(fl)
        for fl in zip(
            *(_any_batched(b.jaxpr, [v.batched for v in ops]) for b in branches), strict=True
        )
    ]

    def make(b):
        def branch(*xs):
            with _trace_scope():
                outs = _eval(
                    b.jaxpr, b.consts, [_Val(x, v.kind) for x, v in zip(xs, ops, strict=True)], n
                )
            return [o.packed(n) if w else o.value for o, w in zip(outs, want, strict=True)]

        return branch

    out = lax.switch(vals[0].value, [make(b) for b in branches], *(v.value for v in ops))
    return [_Val(o, _P if w else _U) for o, w in zip(out, want, strict=True)]


def _closed_call(jaxpr, consts, vals, n, wrap):
    """Evaluate ``jaxpr`` inside ``wrap`` (``jax.checkpoint``, ``jax.custom_jvp``): flat in,
    flat out, layouts recorded at trace time."""
    flat, layouts = _flatten(vals, n)
    out_layouts: list = []

    def inner(*xs):
        with _trace_scope():
            outs = _eval(jaxpr, consts, _unflatten(list(xs), layouts), n)
        res, lay = _flatten(outs, n)
        out_layouts[:] = lay
        return res

    res = wrap(inner)(*flat)
    return _unflatten(list(res), out_layouts)


def _inline_jit(eqn, vals, n):
    closed = eqn.params["jaxpr"]
    return _eval(closed.jaxpr, closed.consts, vals, n)


def _remat(eqn, vals, n):
    p = eqn.params

    def wrap(f):
        return jax.checkpoint(f, prevent_cse=p["prevent_cse"], policy=p["policy"])

    return _closed_call(p["jaxpr"], (), vals, n, wrap)


def _custom_jvp(eqn, vals, n):
    """The primal evaluated split; the derivative rule the original one, vmapped."""
    p = eqn.params
    if p.get("symbolic_zeros"):
        return _fallback(eqn, vals, n, "symbolic zeros")
    call = p["call_jaxpr"]
    flat, layouts = _flatten(vals, n)
    # Fixed output layouts, since under differentiation only the jvp rule is traced.
    out_layouts = [(_S, tuple(v.aval.shape)) if _small(v.aval) else (_P, None) for v in eqn.outvars]

    def conformed(outs):
        outs = [_conform(o, lay, n) for o, lay in zip(outs, out_layouts, strict=True)]
        return _flatten(outs, n)[0]

    @jax.custom_jvp
    def fn(*xs):
        with _trace_scope():
            outs = _eval(call.jaxpr, call.consts, _unflatten(list(xs), layouts), n)
        return conformed(outs)

    @fn.defjvp
    def fn_jvp(primals, tangents):
        def original(*xs):
            return conformed(_fallback(eqn, _unflatten(list(xs), layouts), n, "derivative rule"))

        return jax.jvp(original, list(primals), list(tangents))

    return _unflatten(list(fn(*flat)), out_layouts)


_RULES: dict[object, Callable] = keyed(
    {
        "dynamic_slice": _dynamic_slice,
        "dynamic_update_slice": _dynamic_update_slice,
        "dot_general": _dot_general,
        "jit": _inline_jit,
        "scan": _scan,
        "cond": _cond,
        "remat": _remat,
        "custom_jvp_call": _custom_jvp,
    }
)
