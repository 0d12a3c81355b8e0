"""Checks for the options dataclasses, run in their ``__post_init__``.

An impossible option (a negative threshold, zero starts, an unknown name) is
refused when the options object is made, with the option's name, not after
frames of work. Each check raises :class:`~servct_reg.errors.InputError` whose
source is the option's name.
"""

from __future__ import annotations

import math
from numbers import Integral, Real

from .errors import InputError


def number(name: str, value, minimum=None, maximum=None, strict: bool = False) -> None:
    """A finite real number, ``>= minimum`` (``> minimum`` if ``strict``) and ``<= maximum``."""
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
        raise InputError(name, f"must be a finite number, got {value!r}")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise InputError(name, f"must be {'>' if strict else '>='} {minimum:g}, got {value!r}")
    if maximum is not None and value > maximum:
        raise InputError(name, f"must be <= {maximum:g}, got {value!r}")


def integer(name: str, value, minimum=None) -> None:
    """An integer (not a bool), ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise InputError(name, f"must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise InputError(name, f"must be >= {minimum}, got {value!r}")


def choice(name: str, value, choices) -> None:
    """One of ``choices``."""
    if value not in choices:
        raise InputError(name, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")


def instance(name: str, value, cls) -> None:
    """An instance of ``cls`` (nested options)."""
    if not isinstance(value, cls):
        raise InputError(name, f"must be a {cls.__name__}, got {type(value).__name__}")
