"""The report's images, drawn with NumPy and OpenCV (no plotting library needed).

Colour maps return 8-bit BGR arrays, which :mod:`servct_reg.pngio` writes with a
fixed compression level, so the same maps give the same bytes:

* :func:`signed_error_bgr`: the paper's signed disparity error images
  (section 3, Figs. 9-11), blue below zero, white at zero, red above, clipped at
  ``±limit`` px, grey where no error is defined; :func:`error_colour_bar` is its scale;
* :func:`scalar_map_bgr`: a reference or uncertainty map in viridis with its
  range written on a colour bar below;
* :func:`range_plot`: per frame, the range of a reference map as a box plot
  (the paper's Fig. 3: the z-depth and disparity ranges of the dataset's frames).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

#: Where a map has no value (no reference, no estimate): mid grey.
NO_VALUE_BGR = (128, 128, 128)
#: The error images' clip, in px (paper Figs. 9-11).
ERROR_LIMIT_PX = 10.0

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_INK = (40, 40, 40)
_BAR_HEIGHT = 14


def signed_error_bgr(error, valid, limit: float = ERROR_LIMIT_PX) -> np.ndarray:
    """Colour a signed error map: blue negative, white zero, red positive (paper Figs. 9-11).

    Parameters
    ----------
    error : (H, W) array_like of float
        ``estimate - reference`` in px.
    valid : (H, W) array_like of bool
        Where the error is defined; grey elsewhere.
    limit : float
        Errors at or beyond ``±limit`` get the full colour.

    Returns
    -------
    (H, W, 3) ndarray of uint8
        BGR; the colour is linear in the error between white and pure blue or red.
    """
    error = np.asarray(error, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool) & np.isfinite(error)
    t = np.clip(np.where(valid, error, 0.0) / limit, -1.0, 1.0)
    fade = np.rint(255.0 * (1.0 - np.abs(t))).astype(np.uint8)  # the two channels that fade away from white
    full = np.full(t.shape, 255, dtype=np.uint8)
    negative = t < 0
    out = np.empty(t.shape + (3,), dtype=np.uint8)
    out[..., 0] = np.where(negative, full, fade)   # blue stays full below zero
    out[..., 1] = fade
    out[..., 2] = np.where(negative, fade, full)   # red stays full above zero
    out[~valid] = NO_VALUE_BGR
    return out


def _text(image, text: str, org, scale: float = 0.42, colour=_INK, thickness: int = 1) -> None:
    cv2.putText(image, text, (int(org[0]), int(org[1])), _FONT, scale, colour, thickness, cv2.LINE_AA)


def _text_width(text: str, scale: float = 0.42, thickness: int = 1) -> int:
    return cv2.getTextSize(text, _FONT, scale, thickness)[0][0]


def _centred(image, text: str, x: float, y: float, scale: float = 0.42) -> None:
    _text(image, text, (x - _text_width(text, scale) / 2, y), scale)


def _label(value: float) -> str:
    """A tick or range label: as few digits as the value needs."""
    if value == 0:
        return "0"
    magnitude = abs(value)
    digits = 0 if magnitude >= 100 else 1 if magnitude >= 10 else 2 if magnitude >= 0.1 else 3
    text = f"{value:.{digits}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def error_colour_bar(width: int = 360, limit: float = ERROR_LIMIT_PX) -> np.ndarray:
    """The scale of :func:`signed_error_bgr`: ``-limit`` to ``+limit`` px, ticks every quarter.

    Returns
    -------
    (h, width, 3) ndarray of uint8
    """
    pad = 24
    inner = width - 2 * pad
    values = np.linspace(-limit, limit, inner)[None, :].repeat(_BAR_HEIGHT, axis=0)
    bar = signed_error_bgr(values, np.ones(values.shape, dtype=bool), limit)
    canvas = np.full((_BAR_HEIGHT + 44, width, 3), 255, dtype=np.uint8)
    canvas[6:6 + _BAR_HEIGHT, pad:pad + inner] = bar
    cv2.rectangle(canvas, (pad - 1, 5), (pad + inner, 6 + _BAR_HEIGHT), _INK, 1)
    for frac in np.linspace(0.0, 1.0, 5):
        x = pad + frac * (inner - 1)
        cv2.line(canvas, (int(round(x)), 6 + _BAR_HEIGHT), (int(round(x)), 10 + _BAR_HEIGHT), _INK, 1)
        value = -limit + 2 * limit * frac
        _centred(canvas, ("+" if value > 0 else "") + _label(value), x, 24 + _BAR_HEIGHT)
    _centred(canvas, "estimate - reference (px), clipped; grey: no error", width / 2, 40 + _BAR_HEIGHT, 0.4)
    return canvas


@dataclass(frozen=True)
class MapScale:
    """The range a scalar map is drawn with (:func:`scalar_map_bgr`).

    Attributes
    ----------
    low, high : float
        Values drawn at the two ends of the colour map (clipped beyond).
    unit : str
        Shown on the bar (``"px"``, ``"mm"``).
    clipped_high : bool
        ``high`` is a percentile, not the maximum: the bar says ``>=``.
    """

    low: float
    high: float
    unit: str
    clipped_high: bool = False


def map_scale(values, unit: str, from_zero: bool = False, upper_percentile: float | None = None):
    """The range of the finite values of a map, or None when it has none.

    Parameters
    ----------
    values : array_like of float
    unit : str
    from_zero : bool
        Start the scale at 0 (standard deviations) instead of the minimum.
    upper_percentile : float, optional
        Draw up to this percentile rather than the maximum (so that a few large
        values do not flatten the rest).
    """
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    low = 0.0 if from_zero else float(np.min(v))
    top = float(np.max(v))
    high = top if upper_percentile is None else float(np.percentile(v, upper_percentile))
    clipped = high < top
    if not high > low:
        high = low + (1.0 if low == 0 else abs(low) * 1e-3)
    return MapScale(low, high, unit, clipped)


def scalar_map_bgr(values, scale: MapScale | None, caption: str = "") -> np.ndarray:
    """A map in viridis (grey where not finite) with its range on a colour bar below.

    Parameters
    ----------
    values : (H, W) array_like of float
        NaN = no value.
    scale : MapScale or None
        The range (:func:`map_scale`); None draws every pixel grey.
    caption : str
        Written on the bar between the range's ends (ASCII).

    Returns
    -------
    (H + bar, W, 3) ndarray of uint8
    """
    values = np.asarray(values, dtype=np.float64)
    h, w = values.shape
    finite = np.isfinite(values)
    image = np.empty((h, w, 3), dtype=np.uint8)
    image[:] = NO_VALUE_BGR
    if scale is not None:
        t = np.clip((np.where(finite, values, scale.low) - scale.low) / (scale.high - scale.low), 0.0, 1.0)
        coloured = cv2.applyColorMap(np.rint(t * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
        image[finite] = coloured[finite]
    # Text sized to the image, so that it stays readable when the page shows it at half size.
    size = max(0.45, w / 800)
    bar_h = int(round(_BAR_HEIGHT * size / 0.45))
    pad = int(round(8 * size / 0.45))
    bar_w = max(w - 2 * pad, 2)
    text_h = cv2.getTextSize("0", _FONT, size, 1)[0][1]
    bar = np.full((bar_h + text_h + 3 * pad // 2, w, 3), 255, dtype=np.uint8)
    ramp = np.rint(np.linspace(0, 255, bar_w)).astype(np.uint8)[None, :].repeat(bar_h, axis=0)
    bar[pad // 2:pad // 2 + bar_h, pad:pad + bar_w] = cv2.applyColorMap(ramp, cv2.COLORMAP_VIRIDIS)
    y = pad // 2 + bar_h + text_h + pad // 2
    if scale is None:
        _centred(bar, "no values", w / 2, y, size)
    else:
        _text(bar, f"{_label(scale.low)} {scale.unit}", (pad, y), size)
        high = (">= " if scale.clipped_high else "") + f"{_label(scale.high)} {scale.unit}"
        _text(bar, high, (pad + bar_w - _text_width(high, size), y), size)
    if caption:
        _centred(bar, caption, w / 2, y, size)
    return np.concatenate([image, bar], axis=0)


@dataclass(frozen=True)
class RangeStats:
    """The spread of one frame's reference values (:func:`range_stats`)."""

    label: str
    minimum: float
    q1: float
    median: float
    q3: float
    maximum: float
    n_pixels: int


def range_stats(label: str, values) -> RangeStats | None:
    """Minimum, quartiles (NumPy's linear percentiles) and maximum of the finite values; None if none."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    q1, median, q3 = (float(q) for q in np.percentile(v, [25, 50, 75]))
    return RangeStats(label, float(np.min(v)), q1, median, q3, float(np.max(v)), int(v.size))


def nice_ticks(low: float, high: float, target: int = 5) -> list:
    """Round tick values (1, 2 or 5 times a power of ten) covering ``[low, high]``."""
    span = max(high - low, 1e-9)
    raw = span / max(target, 1)
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    first = math.floor(low / step) * step
    ticks, k = [], 0
    while True:
        t = first + k * step
        if t > high + step * 1e-6:
            break
        ticks.append(round(t, 10))
        k += 1
    if ticks[-1] < high:
        ticks.append(round(first + k * step, 10))
    return ticks


def range_plot(stats, title: str, unit: str, height: int = 300) -> np.ndarray:
    """Box plots of per-frame ranges (the paper's Fig. 3): box Q1-Q3, a line at the
    median, whiskers to the minimum and maximum.

    Parameters
    ----------
    stats : sequence of RangeStats
        One per frame, drawn left to right.
    title : str
        ASCII text above the plot.
    unit : str
        The y axis' unit.
    height : int
        Canvas height in px (the width grows with the number of frames).

    Returns
    -------
    (height, W, 3) ndarray of uint8
    """
    stats = list(stats)
    left, right, top, bottom = 64, 16, 34, 40
    slot = 56
    width = max(left + right + slot * max(len(stats), 1), 480)
    canvas = np.full((height, width, 3), 255, dtype=np.uint8)
    _text(canvas, title, (left, 20), 0.5)
    plot_h = height - top - bottom
    if not stats:
        _centred(canvas, "no reference values", width / 2, top + plot_h / 2)
        return canvas
    ticks = nice_ticks(min(s.minimum for s in stats), max(s.maximum for s in stats))
    lo, hi = ticks[0], ticks[-1]

    def y_of(value):
        return int(round(top + plot_h - (value - lo) / (hi - lo) * plot_h))

    for t in ticks:
        y = y_of(t)
        cv2.line(canvas, (left, y), (width - right, y), (225, 225, 225), 1)
        label = _label(t)
        _text(canvas, label, (left - 8 - _text_width(label), y + 5))
    cv2.line(canvas, (left, top), (left, top + plot_h), _INK, 1)
    cv2.line(canvas, (left, top + plot_h), (width - right, top + plot_h), _INK, 1)
    _text(canvas, unit, (6, top - 8))
    box = (190, 120, 40)  # BGR: a blue box
    for i, s in enumerate(stats):
        x = left + slot * i + slot // 2
        cv2.line(canvas, (x, y_of(s.minimum)), (x, y_of(s.maximum)), _INK, 1)
        for end in (s.minimum, s.maximum):
            cv2.line(canvas, (x - 8, y_of(end)), (x + 8, y_of(end)), _INK, 1)
        cv2.rectangle(canvas, (x - 16, y_of(s.q3)), (x + 16, y_of(s.q1)), box, -1)
        cv2.rectangle(canvas, (x - 16, y_of(s.q3)), (x + 16, y_of(s.q1)), _INK, 1)
        cv2.line(canvas, (x - 16, y_of(s.median)), (x + 16, y_of(s.median)), (0, 140, 255), 2)
        _centred(canvas, s.label, x, top + plot_h + 18)
    _centred(canvas, "frame", left + (width - left - right) / 2, height - 6)
    return canvas


__all__ = ["ERROR_LIMIT_PX", "MapScale", "NO_VALUE_BGR", "RangeStats", "error_colour_bar", "map_scale",
           "nice_ticks", "range_plot", "range_stats", "scalar_map_bgr", "signed_error_bgr"]
