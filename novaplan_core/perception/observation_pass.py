"""One perception pass per observation: what is segmented from an observation is computed once.

Proposal, grounding, safety and verification all read the same live ``Observation``; each asks
for the same colour masks and the same perceived blocks (``scene_state.perceive_blocks``), often
through other perception modules (``props``, ``receptacle_map``, ``can``, ``fmb``). This module
memoizes those per observation *object* (identity, not value): the first ask computes, every
later ask of the same observation gets the stored result. Observations are frozen values, so an
entry is dropped when its observation is garbage-collected and can never describe another image.

Masks are returned as fresh copies (callers may edit them); other values are shared and must be
treated as read-only (perceived objects are frozen dataclasses).
"""

from __future__ import annotations

import functools
import threading
import weakref
from collections.abc import Callable, Hashable
from typing import Any, Concatenate, ParamSpec, TypeVar

import numpy as np

from novaplan_core.perception.segmentation import colour_mask
from novaplan_core.types import Observation

T = TypeVar("T")
P = ParamSpec("P")

_lock = threading.Lock()
_passes: dict[int, dict[Hashable, Any]] = {}
"""id(observation) -> its memo; the entry is removed by a finalizer when the observation dies."""


def _memo_of(obs: Observation) -> dict[Hashable, Any]:
    key = id(obs)
    with _lock:
        memo = _passes.get(key)
        if memo is None:
            memo = _passes[key] = {}
            weakref.finalize(obs, _forget, key)
        return memo


def _forget(key: int) -> None:
    with _lock:
        _passes.pop(key, None)


def observed(obs: Observation, what: Hashable, compute: Callable[[], T]) -> T:
    """``compute()`` once per observation and ``what``; later asks return the stored value.

    Two threads asking at once may both compute; the first to finish is kept (the values are equal).
    """
    memo = _memo_of(obs)
    with _lock:
        if what in memo:
            return memo[what]
    value = compute()
    with _lock:
        return memo.setdefault(what, value)


def per_observation(fn: Callable[Concatenate[Observation, P], T]) -> Callable[Concatenate[Observation, P], T]:
    """Decorate ``fn(obs, *args)`` (hashable ``args``) so it runs once per observation and arguments."""
    name = f"{fn.__module__}.{fn.__qualname__}"

    @functools.wraps(fn)
    def wrapper(obs: Observation, *args: P.args, **kwargs: P.kwargs) -> T:
        what = (name, args, tuple(sorted(kwargs.items())))
        return observed(obs, what, lambda: fn(obs, *args, **kwargs))

    return wrapper


def observed_colour_mask(obs: Observation, colour: str, *, clean_px: int = 2) -> np.ndarray:
    """``segmentation.colour_mask(obs.rgb, colour)``, segmented once per observation; (H, W) bool, a copy."""
    return observed(obs, ("colour_mask", colour, clean_px), lambda: colour_mask(obs.rgb, colour, clean_px=clean_px)).copy()


def passes_alive() -> int:
    """How many observations currently have a memo (for tests)."""
    with _lock:
        return len(_passes)


__all__ = ["observed", "observed_colour_mask", "passes_alive", "per_observation"]
