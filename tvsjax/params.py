"""Named access to parameters inside pytrees: "plant.mass", "controller.tire.lambda_muy".

Used by the TOML configuration (overrides), by sweeps and by the tuner, so that a parameter
is always addressed by its name, never by its position in a flattened tree. Names are dotted
attribute paths through `equinox.Module` fields; an optional `[i]` selects one element of an
array leaf ("controller.yaw_rmax[3]").
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from tvsjax._errors import UserError

_INDEX = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)(\[(?P<idx>\d+)\])?$")


def leaf_names(tree: Any, prefix: str = "") -> list[str]:
    """All dotted names of the array leaves of a Module tree (static fields excluded)."""
    out = []
    if isinstance(tree, eqx.Module):
        for f in dataclasses.fields(tree):
            if f.metadata.get("static", False):
                continue
            out += leaf_names(getattr(tree, f.name), f"{prefix}{f.name}.")
        return out
    if isinstance(tree, dict):
        for k, v in tree.items():
            out += leaf_names(v, f"{prefix}{k}.")
        return out
    return [prefix[:-1]]


def _split(name: str):
    parts = []
    for p in name.split("."):
        m = _INDEX.match(p)
        if not m:
            raise UserError(f"parameter name {name!r}: bad component {p!r}")
        parts.append((m["name"], None if m["idx"] is None else int(m["idx"])))
    return parts


def _resolve(tree: Any, name: str):
    """Follow `name` to its leaf; returns (getter, index) and raises UserError naming options."""
    parts = _split(name)
    node = tree
    path = []
    for i, (attr, idx) in enumerate(parts):
        fields = (
            [f.name for f in dataclasses.fields(node) if not f.metadata.get("static", False)]
            if isinstance(node, eqx.Module)
            else list(node)
            if isinstance(node, dict)
            else []
        )
        if not isinstance(node, (eqx.Module, dict)):
            where = ".".join(p for p, _ in parts[:i])
            raise UserError(f"unknown parameter {name!r}: {where} is a value, not a group")
        if attr not in fields:
            where = ".".join(p for p, _ in parts[:i]) or "the top level"
            raise UserError(f"unknown parameter {name!r}: {where} has no {attr!r}; known: {fields}")
        node = node[attr] if isinstance(node, dict) else getattr(node, attr)
        path.append(attr)
        if idx is not None and i != len(parts) - 1:
            raise UserError(f"parameter {name!r}: an index is only allowed on the last part")
    if isinstance(node, (eqx.Module, dict)):
        raise UserError(
            f"parameter {name!r} is a group, not a value; pick one of "
            f"{leaf_names(node, name + '.')}"
        )
    idx = parts[-1][1]
    if idx is not None and not (0 <= idx < np.size(node)):
        raise UserError(f"parameter {name!r}: index {idx} out of range (size {np.size(node)})")
    return path, idx


def get(tree: Any, name: str):
    """Value of the named parameter (an array, or one element of it)."""
    path, idx = _resolve(tree, name)
    node = tree
    for p in path:
        node = node[p] if isinstance(node, dict) else getattr(node, p)
    return node if idx is None else jnp.reshape(node, (-1,))[idx]


def set(tree: Any, name: str, value: Any):  # noqa: A001 - mirrors `get`
    """A copy of `tree` with the named parameter replaced (shape and finiteness checked)."""
    path, idx = _resolve(tree, name)

    def where(t):
        node = t
        for p in path:
            node = node[p] if isinstance(node, dict) else getattr(node, p)
        return node

    old = where(tree)
    if not isinstance(value, jax.Array):
        try:
            np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise UserError(f"parameter {name!r}: expected a number, got {value!r}") from None
    new_val = jnp.asarray(value, dtype=jnp.result_type(old))
    if idx is not None:
        if np.ndim(value) != 0:
            raise UserError(f"parameter {name!r}: an indexed element takes a scalar")
        new_val = jnp.reshape(old, (-1,)).at[idx].set(new_val).reshape(jnp.shape(old))
    elif jnp.shape(new_val) != jnp.shape(old):
        if jnp.shape(old) == (4,) and jnp.ndim(new_val) == 0:
            new_val = jnp.broadcast_to(new_val, (4,))
        else:
            raise UserError(
                f"parameter {name!r} has shape {tuple(jnp.shape(old))}, got a value of shape "
                f"{tuple(jnp.shape(new_val))}"
            )
    if not isinstance(value, jax.Array):  # concrete user input: check it eagerly
        if not np.all(np.isfinite(np.asarray(value, dtype=float))):
            raise UserError(f"parameter {name!r}: value must be finite, got {value}")
    return eqx.tree_at(where, tree, new_val)
