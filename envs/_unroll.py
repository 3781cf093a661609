"""Rewrite tiny contractions and reductions of a JAX function as explicit sums.

On a CPU, XLA gives every dot and every reduction its own kernel, and a kernel costs
about half a microsecond however small; the env step's contractions are over 3 patches,
5 modes or 10 plant steps, so a step would cost dozens of kernels. `unrolled(f)`
evaluates f's jaxpr with each `dot_general` whose contracted size is at most `limit`, and each
reduction whose reduced axes are at most `limit` long, written as a sum (max, …) of
slices: elementwise ops that XLA fuses into a few
kernels. The result is the same function up to the order of the summation (round-off);
nested jitted calls are inlined, other higher-order primitives (scan, cond, …) are kept.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax
from jax.extend import core

__all__ = ["unrolled"]

_REDUCERS = {
    "reduce_sum": lax.add,
    "reduce_max": lax.max,
    "reduce_min": lax.min,
    "reduce_and": lax.bitwise_and,
    "reduce_or": lax.bitwise_or,
    "reduce_prod": lax.mul,
}


def _fold(x: jax.Array, axes: tuple[int, ...], op: Callable) -> jax.Array:
    for axis in sorted(axes, reverse=True):
        parts = [lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])]
        x = functools.reduce(op, parts)
    return x


def _place(x: jax.Array, dims: list[int], positions: dict[int, int], shape: list[int]):
    """Broadcast `x`, whose axes are the operand axes `dims`, to the output `shape`, axis d
    going to output axis positions[d] (transposing only when the order differs)."""
    target = [positions[d] for d in dims]
    order = sorted(range(len(dims)), key=lambda i: target[i])
    if order != list(range(len(dims))):
        x = jnp.transpose(x, order)
    return lax.broadcast_in_dim(x, shape, tuple(sorted(target)))


def _dot(lhs: jax.Array, rhs: jax.Array, dimension_numbers, preferred_element_type=None, **_):
    """dot_general as a sum over the contracted indices of broadcast products: every
    term is elementwise in the output's own axis order (no transposes of big operands)."""
    (lc, rc), (lb, rb) = dimension_numbers
    lc, rc, lb, rb = (list(map(int, d)) for d in (lc, rc, lb, rb))
    lf = [d for d in range(lhs.ndim) if d not in lc and d not in lb]
    rf = [d for d in range(rhs.ndim) if d not in rc and d not in rb]
    shape = [lhs.shape[d] for d in lb] + [lhs.shape[d] for d in lf] + [rhs.shape[d] for d in rf]
    nb, nl = len(lb), len(lf)
    lpos = {d: i for i, d in enumerate(lb)} | {d: nb + i for i, d in enumerate(lf)}
    rpos = {d: i for i, d in enumerate(rb)} | {d: nb + nl + i for i, d in enumerate(rf)}
    dtype = preferred_element_type or jnp.result_type(lhs, rhs)
    lkeep = [d for d in range(lhs.ndim) if d not in lc]
    rkeep = [d for d in range(rhs.ndim) if d not in rc]
    total = None
    for index in itertools.product(*(range(lhs.shape[d]) for d in lc)):
        a, b = lhs, rhs
        for d, i in sorted(zip(lc, index, strict=True), reverse=True):
            a = lax.index_in_dim(a, i, d, keepdims=False)
        for d, i in sorted(zip(rc, index, strict=True), reverse=True):
            b = lax.index_in_dim(b, i, d, keepdims=False)
        term = _place(a.astype(dtype), lkeep, lpos, shape) * _place(
            b.astype(dtype), rkeep, rpos, shape
        )
        total = term if total is None else total + term
    return total


def _eval(jaxpr: core.Jaxpr, consts: list, args: list, limit: int) -> list:
    env: dict = {}

    def read(v):
        return v.val if isinstance(v, core.Literal) else env[v]

    for v, x in zip(jaxpr.constvars, consts, strict=True):
        env[v] = x
    for v, x in zip(jaxpr.invars, args, strict=True):
        env[v] = x
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        params = eqn.params
        if name == "dot_general":
            (lc, _), _ = params["dimension_numbers"]
            size = math.prod(invals[0].shape[d] for d in lc)
            if size <= limit:
                outs = [_dot(*invals, **params)]
            else:
                outs = [eqn.primitive.bind(*invals, **params)]
        elif name in _REDUCERS and all(invals[0].shape[a] <= limit for a in params["axes"]):
            outs = [_fold(invals[0], tuple(params["axes"]), _REDUCERS[name])]
        elif name in ("pjit", "jit", "closed_call", "core_call"):
            inner = params["jaxpr"] if "jaxpr" in params else params["call_jaxpr"]
            closed = inner if hasattr(inner, "consts") else None
            if closed is not None:
                outs = _eval(closed.jaxpr, list(closed.consts), invals, limit)
            else:
                outs = _eval(inner, [], invals, limit)
        else:
            if name in _NESTED:
                params = _rewrite_params(params, limit)
            bind_params = eqn.primitive.get_bind_params(params)
            if isinstance(bind_params, tuple):  # older JAX: (subfuns, params)
                subfuns, bind_params = bind_params
                outs = eqn.primitive.bind(*subfuns, *invals, **bind_params)
            else:
                outs = eqn.primitive.bind(*invals, **bind_params)
            if not eqn.primitive.multiple_results:
                outs = [outs]
        for v, x in zip(eqn.outvars, outs, strict=True):
            env[v] = x
    return [read(v) for v in jaxpr.outvars]


_NESTED = ("scan", "while", "cond")


def _rewrite_closed(closed: core.ClosedJaxpr, limit: int) -> core.ClosedJaxpr:
    """`closed` with its tiny contractions unrolled (same signature)."""
    avals = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in closed.in_avals]

    def inner(*args):
        return _eval(closed.jaxpr, list(closed.consts), list(args), limit)

    return jax.make_jaxpr(inner)(*avals)


def _rewrite_params(params: dict, limit: int) -> dict:
    """Loop bodies and branches of scan, while and cond, rewritten."""
    params = dict(params)
    for key in ("jaxpr", "cond_jaxpr", "body_jaxpr"):
        if key in params and isinstance(params[key], core.ClosedJaxpr):
            params[key] = _rewrite_closed(params[key], limit)
    if "branches" in params:
        params["branches"] = tuple(_rewrite_closed(b, limit) for b in params["branches"])
    return params


def unrolled(f: Callable, limit: int = 16) -> Callable:
    """f with its dots and reductions over at most `limit` elements unrolled."""

    @functools.wraps(f)
    def wrapped(*args: Any) -> Any:
        closed, out_shape = jax.make_jaxpr(f, return_shape=True)(*args)
        flat = jax.tree.leaves(args)
        outs = _eval(closed.jaxpr, list(closed.consts), flat, limit)
        return jax.tree.unflatten(jax.tree.structure(out_shape), outs)

    return wrapped
