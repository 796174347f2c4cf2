"""``jax.vmap`` in structure-of-arrays form: :func:`batch_last`, a program transform.

Why: ``jax.vmap`` puts the batch axis first, so every small product of the closed loop is a
strided loop over 3x3 blocks, which XLA's CPU backend does not vectorise. :func:`batch_last`
traces the single-rollout function to a jaxpr and evaluates it on batched values held split
(one ``[B]`` array per scalar component) or packed (the batch axis last): one implementation
of the physics, the step one stream of elementwise vector code. Native rules are keyed by the
primitive objects of the installed JAX (``registry``; other layers add theirs with
:func:`register_rule`); any other primitive goes through ``jax.vmap`` of it, counted by
:func:`fallbacks`. What is supported and what it gains: ``docs/performance.md``, "Structure
of arrays".
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rvdjax.soa.interpret import _eval
from rvdjax.soa.registry import LOG, fallbacks, register_rule
from rvdjax.soa.rules import SMALL_DOT
from rvdjax.soa.values import _P, _U, SPLIT_SIZE, _runtime_bits, _trace_scope, _Val

__all__ = [
    "batch_last",
    "vectorize",
    "fallbacks",
    "register_rule",
    "ENGINES",
    "SPLIT_SIZE",
    "SMALL_DOT",
]

#: The two ways to vectorise a function over a batch: ``jax.vmap`` (batch axis first; fast to
#: compile) and :func:`batch_last` (structure of arrays; faster on CPU for large batches).
ENGINES = ("vmap", "batch_last")


def batch_last(fun: Callable, in_axes: Any = 0) -> Callable:
    """``jax.vmap(fun, in_axes)`` evaluated in structure-of-arrays form.

    Batched values are held **split** (at most :data:`SPLIT_SIZE` elements: one ``[B]`` array
    per scalar component; slices, reshapes and transposes are bookkeeping at trace time, a
    3x3 product its 27 multiply-adds) or **packed** (larger values, the batch axis last).
    Native rules:

    * elementwise primitives (``registry.ELEMENTWISE``), and the rules other layers register
      for ``[B]`` entries (:func:`register_rule`: ``rvdjax.core.numerics`` puts ``sincos`` in
      for ``sin`` and ``cos``);
    * ``broadcast_in_dim reshape slice squeeze transpose concatenate stack rev``;
      ``dynamic_slice``, ``dynamic_update_slice`` at unbatched indices;
    * ``dot_general`` (small: multiply-adds, at most :data:`SMALL_DOT` products; else packed),
      reductions and cumulative primitives over leading axes, ``argmax``, ``argmin``;
    * ``jit`` (inlined), ``scan``, ``cond`` on an unbatched index, ``remat2``
      (``jax.checkpoint``), ``custom_jvp_call`` (its derivative rule through ``jax.vmap``):
      bodies interpreted, so ``jax.grad`` keeps the rematerialisation and the custom rules.

    Any other primitive (random bits, gathers, ``while``, ``custom_vjp_call``, a ``cond`` on a
    batched index) goes through ``jax.vmap`` of it on packed values: correct, at the price of
    the packing; each such equation is counted (:func:`fallbacks`) and logged (debug, logger
    ``rvdjax.soa``). Values are ``jax.vmap``'s to rounding (a contracted or reduced sum may
    round in another order; ``sincos`` is within an ulp of ``sin``, ``cos``).

    Args:
        fun: a function of pytrees of arrays, traceable by ``jax.make_jaxpr`` for one
            (unbatched) example.
        in_axes: ``0`` (batched along the leading axis) or ``None`` (shared), as a pytree
            prefix of the positional arguments, as for ``jax.vmap``.

    Returns:
        A function of the same arguments returning what ``jax.vmap(fun, in_axes)`` returns
        (every output batched along axis 0).
    """

    def batched(*args):
        axes = tuple(in_axes) if isinstance(in_axes, (tuple, list)) else (in_axes,) * len(args)
        if len(axes) != len(args):
            raise ValueError(
                f"batch_last: in_axes has {len(axes)} entries for {len(args)} arguments"
            )
        leaves, flags = [], []
        for arg, ax in zip(args, axes, strict=True):
            leaves.extend(jax.tree.leaves(arg))
            flags.extend(_leaf_axes(ax, arg))
        sizes = {np.shape(x)[0] for x, f in zip(leaves, flags, strict=True) if f}
        if len(sizes) != 1:
            raise ValueError(f"batch_last needs one batch size on the batched leaves, got {sizes}")
        (n,) = sizes
        treedef = jax.tree.structure(args)
        examples = [
            jax.ShapeDtypeStruct(np.shape(x)[1:], x.dtype) if f else x
            for x, f in zip(leaves, flags, strict=True)
        ]
        closed, out_shape = jax.make_jaxpr(
            lambda *xs: fun(*jax.tree.unflatten(treedef, xs)), return_shape=True
        )(*examples)
        inputs = [
            _Val(jnp.moveaxis(x, 0, -1), _P) if f else _Val(x, _U)
            for x, f in zip(leaves, flags, strict=True)
        ]
        with fallbacks() as seen, _trace_scope(_runtime_bits(inputs)):
            outs = _eval(closed.jaxpr, closed.consts, inputs, n)
        if seen:
            name = getattr(fun, "__name__", repr(fun))
            LOG.debug("batch_last(%s): through jax.vmap: %s", name, dict(sorted(seen.items())))
        outs = [
            jnp.moveaxis(o.packed(n), -1, 0)
            if o.kind != _U
            else jnp.broadcast_to(o.value, (n, *jnp.shape(o.value)))
            for o in outs
        ]
        return jax.tree.unflatten(jax.tree.structure(out_shape), outs)

    return batched


def vectorize(engine: str) -> Callable:
    """``jax.vmap`` or :func:`batch_last` by name (:data:`ENGINES`): ``(fun, in_axes)``."""
    if engine not in ENGINES:
        raise ValueError(f"engine = {engine!r} is invalid: expected one of {ENGINES}")
    return jax.vmap if engine == "vmap" else batch_last


def _leaf_axes(prefix, tree) -> list[bool]:
    """Whether each leaf of ``tree`` is batched, from its ``in_axes`` prefix (0 or None)."""
    per = jax.tree.map(
        lambda ax, sub: [ax] * len(jax.tree.leaves(sub)), prefix, tree, is_leaf=lambda x: x is None
    )
    axes = [a for lst in jax.tree.leaves(per, is_leaf=lambda x: isinstance(x, list)) for a in lst]
    bad = [a for a in axes if a not in (0, None)]
    if bad:
        raise ValueError(f"batch_last: in_axes entries must be 0 or None, got {bad[0]!r}")
    return [a == 0 for a in axes]
