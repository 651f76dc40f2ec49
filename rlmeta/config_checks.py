"""Range checks for the config dataclasses' ``__post_init__`` (one-line ValueErrors).

Every message names the field (``<config>.<field>``), the valid range and the value::

    dqn.learning_rate must be finite and > 0, got -1.0
    dyna.epsilon_start must be in [0, 1], got 1.5
    meta.batch_size must be a positive integer, got 0

NaN fails every range (each comparison with NaN is false), so it is refused wherever a
float is checked.
"""

from __future__ import annotations

import math
import numbers


def _format(value) -> str:
    return repr(value) if isinstance(value, str) else str(value)


def check_range(name: str, value, low=None, high=None, *, low_open: bool = False,
                high_open: bool = False, integer: bool = False) -> None:
    """Raise ValueError unless ``value`` lies in the interval from ``low`` to ``high``.

    Args:
      name: what the message calls the field, e.g. ``"dqn.discount"``.
      value: the value to check.
      low, high: the bounds (``None``: unbounded on that side).
      low_open, high_open: exclude the bound itself (``(0, 1]`` is ``low_open=True``).
      integer: the value must be an integer (``bool`` is not one); otherwise any real
        number, which must be finite.
    """
    if integer:
        kind = "an integer"
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    else:
        kind = "finite"
        ok = (isinstance(value, numbers.Real) and not isinstance(value, bool)
              and math.isfinite(value))
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if ok:
        return
    if low is not None and high is not None:
        where = f"in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
    elif low is not None:
        where = f"{'>' if low_open else '>='} {low}"
    elif high is not None:
        where = f"{'<' if high_open else '<='} {high}"
    else:
        where = ""
    if integer and low == 1 and not low_open and high is None:
        what = "a positive integer"
    elif integer:
        what = f"an integer {where}".rstrip()
    elif low is not None and high is not None:
        what = where  # NaN and infinities are outside any bounded interval
    else:
        what = f"finite and {where}" if where else "finite"
    raise ValueError(f"{name} must be {what}, got {_format(value)}")


def check_positive(name: str, value) -> None:
    """Raise ValueError unless ``value`` is a finite real number > 0 (a step size, a scale)."""
    check_range(name, value, 0, low_open=True)


# The largest count: sizes and counts are int32 in the compiled programs (jax's default
# integer), so a larger one would overflow there, after the study had started.
MAX_COUNT = 2**31 - 1


def check_count(name: str, value, low: int = 1, high: int | None = None) -> None:
    """Raise ValueError unless ``value`` is an integer in ``[low, high]`` (a size, a count;
    ``high`` None: at most `MAX_COUNT`)."""
    check_range(name, value, low, high, integer=True)
    if high is None and value > MAX_COUNT:
        raise ValueError(f"{name} must be at most {MAX_COUNT} (an int32), got {value}")


def check_probability(name: str, value) -> None:
    """Raise ValueError unless ``value`` is in ``[0, 1]`` (an epsilon)."""
    check_range(name, value, 0, 1)


def check_discount(name: str, value) -> None:
    """Raise ValueError unless ``value`` is in ``(0, 1]`` (a discount factor)."""
    check_range(name, value, 0, 1, low_open=True)


def check_sizes(name: str, values) -> None:
    """Raise ValueError unless ``values`` is a tuple/list of integers >= 1 (hidden sizes).

    An empty tuple (no hidden layer) is not refused here.
    """
    if not isinstance(values, (tuple, list)):
        raise ValueError(f"{name} must be a tuple of integers >= 1, got {_format(values)}")
    for v in values:
        if not (isinstance(v, numbers.Integral) and not isinstance(v, bool) and v >= 1):
            raise ValueError(f"{name} must be a tuple of integers >= 1, got {tuple(values)}")


def check_choice(name: str, value, choices) -> None:
    """Raise ValueError unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}, "
                         f"got {_format(value)}")
