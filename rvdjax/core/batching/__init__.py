"""``batch_last``: ``jax.vmap`` in structure-of-arrays form.

``jax.vmap`` puts the batch axis first: a batch of 3-vectors is ``[B, 3]``, of rotations
``[B, 3, 3]``, and every small product of the closed loop becomes a strided ``B``-long loop
over 3x3 blocks, which XLA's CPU backend does not vectorise (2.6-3.2 us per rollout-step of
the paper workload for ~3000 useful flops). In structure-of-arrays form every scalar
component of a small value is its own contiguous ``[B]`` array: a batch of rotations is nine
``[B]`` arrays, a 3x3 product 27 multiply-adds of ``[B]`` arrays, and the whole step one
chain of elementwise vector code across the batch.

Rather than a second, hand-written component-wise copy of the physics, :func:`batch_last`
is a batching transform of the one implementation: it traces the single-rollout function to a
jaxpr (the ``[..., 3]`` code as written) and evaluates that jaxpr on batched values kept in
one of three forms:

* **unbatched**: a plain array, shared by the batch (what ``in_axes=None`` passes and what
  depends on it only, e.g. the target's orbit);
* **split** (values of at most :data:`SPLIT_SIZE` elements: vectors, twists, 3x3 to 6x6
  matrices): a numpy object array of the value's shape whose entries are ``[B]`` arrays (or
  unbatched scalars). Slices, reshapes, transposes, broadcasts and concatenations are
  bookkeeping on the object array at trace time and cost nothing at run time; elementwise
  primitives apply entry by entry; small ``dot_general``\\ s become their multiply-adds;
* **packed** (larger values: recorded trajectories, network layers): one array with the
  batch axis **last** (``[..., B]``), every primitive's parameters extended by that axis.

Batched ``sin`` and ``cos`` entries are evaluated by ``rvdjax.core.numerics.sincos``
(vectorised arithmetic, where XLA's CPU backend calls the C library per element; within
one ulp of it).

A split value used more than once is materialised: each entry divided by a runtime 1.0
(exact), since XLA's fusion would otherwise recompute a cheap producer inside every
consumer, and a 3x3 product feeding nine entries compounds that (``values._materialize``).

Control flow (``scan``, ``cond`` on an unbatched index, ``jax.checkpoint``, ``jit``,
``custom_jvp``) is re-emitted with its body evaluated the same way, split values crossing the
boundary as their entries, so ``jax.grad`` of the result still rematerialises and still uses
the custom derivative rules. Every other primitive (random bits, gathers, ``while``) goes
through ``jax.vmap`` of it with ``in_axes = out_axes = -1`` on packed values: correct for any
primitive, at the price of the packing around it.

The values are those of ``jax.vmap``: the same operations on the same numbers; only a sum
over a contracted or reduced axis may round in another order (float64 trajectories agree to
~1e-15 relative). ``in_axes`` takes ``0`` or ``None`` (a pytree prefix, as for ``jax.vmap``);
every output is batched along axis 0.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rvdjax.core.batching.interpret import _eval
from rvdjax.core.batching.rules import SMALL_DOT
from rvdjax.core.batching.values import _P, _U, SPLIT_SIZE, _runtime_bits, _trace_scope, _Val

__all__ = ["batch_last", "vectorize", "ENGINES", "SPLIT_SIZE", "SMALL_DOT"]

#: The two ways to vectorise a function over a batch: ``jax.vmap`` (batch axis first; fast to
#: compile) and :func:`batch_last` (structure of arrays; faster on CPU for large batches).
ENGINES = ("vmap", "batch_last")


def batch_last(fun: Callable, in_axes: Any = 0) -> Callable:
    """``jax.vmap(fun, in_axes)`` evaluated in structure-of-arrays form (module docstring).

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
        with _trace_scope(_runtime_bits(inputs)):
            outs = _eval(closed.jaxpr, closed.consts, inputs, n)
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
