"""Frozen dataclasses registered as JAX pytrees (fields marked static are metadata)."""
from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax
import numpy as np

T = TypeVar("T")


def static_field(**kw: Any) -> Any:
    return dataclasses.field(metadata={"static": True}, **kw)


def pytree_dataclass(cls: type[T]) -> type[T]:
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static")]
    meta = [f.name for f in fields if f.metadata.get("static")]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
    cls.replace = lambda self, **kw: dataclasses.replace(self, **kw)
    return cls


def to_device(value: Any, dtype: Any = None) -> jax.Array:
    """``value`` as a JAX array by a transfer of its NumPy form (``jax.device_put``): unlike
    ``jnp.asarray``, which compiles a conversion the first time it meets a dtype and shape
    in a process (10-50 ms even from the persistent cache), no operation is compiled."""
    return jax.device_put(np.asarray(value, dtype))
