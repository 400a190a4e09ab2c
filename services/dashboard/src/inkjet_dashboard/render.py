"""The pictures of a job's page, drawn on the server as PNG: no script library in the
browser, and a bed of any size arrives as a few hundred kB.

Maps come downsampled by the coordinator (:mod:`inkjet.printing.previews`) and are coloured by
matplotlib's colour maps; everything is drawn with Pillow, which takes milliseconds where a
matplotlib figure takes a fifth of a second, and the page is drawn again every layer.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib import colormaps
from matplotlib.ticker import MaxNLocator
from PIL import Image, ImageDraw, ImageFont

FONT = ImageFont.truetype(str(Path(matplotlib.get_data_path(), "fonts/ttf/DejaVuSans.ttf")), 11)
"""DejaVu Sans, which matplotlib ships: Pillow's own font has no µ, − or ‖."""


def canvas(image: Image.Image) -> ImageDraw.ImageDraw:
    """A drawing on ``image`` in :data:`FONT`."""
    draw = ImageDraw.Draw(image)
    draw.font = FONT
    return draw


def number(value: float, spec: str = "g") -> str:
    """``value`` with a true minus sign, as the axes of matplotlib write it."""
    return f"{value:{spec}}".replace("-", "−")


def png(image: Image.Image) -> bytes:
    out = io.BytesIO()
    image.save(out, format="PNG", compress_level=1)  # speed over size: it is shown once
    return out.getvalue()


@dataclass(frozen=True)
class MapStyle:
    """How a map is coloured and what its values are: a length (mm) or a volume (pL)."""

    colours: str
    label: str
    length: bool


MAP_STYLES = {
    "heights": MapStyle("viridis", "height", length=True),
    "error": MapStyle("RdBu_r", "height − reference", length=True),  # diverging, about zero
    "pattern": MapStyle("magma", "drop volume", length=False),
}
MAP_PIXELS = 320
"""Maps are drawn this many pixels on their longer side, cells as blocks (nearest)."""
BAR_WIDTH = 240
"""A map narrower than this is drawn on a canvas this wide, so its colour bar is readable."""
BAR_HEIGHT = 56
"""Pixels below a map for its colour bar, its ticks and its label."""


def length_unit(largest_mm: float) -> tuple[str, float]:
    """The unit to show lengths up to ``largest_mm`` in, and the factor from mm to it: µm
    below a millimetre, where a layer's heights and errors mostly are."""
    return ("µm", 1000.0) if largest_mm < 1.0 else ("mm", 1.0)


@dataclass(frozen=True)
class Scale:
    """A map's colour scale: the colours run from ``low`` to ``high`` (the map's own units,
    mm or pL), labelled in ``unit``, which is ``factor`` times those."""

    colours: str
    label: str
    unit: str
    factor: float
    low: float
    high: float

    @classmethod
    def of(cls, name: str, values: np.ndarray) -> Scale:
        """The range of ``values`` (the error's symmetric about zero, so white is zero)."""
        finite = values[np.isfinite(values)]
        low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        if name == "error":
            low, high = -max(abs(low), abs(high)), max(abs(low), abs(high))
        style = MAP_STYLES[name]
        unit, factor = length_unit(max(abs(low), abs(high))) if style.length else ("pL", 1.0)
        return cls(style.colours, style.label, unit, factor, low, high)

    def shown(self) -> dict[str, Any]:
        """The range in the bar's unit, and as the bar writes it (``text``), for the page to
        state beside the picture."""
        low, high = self.low * self.factor, self.high * self.factor
        digits = 2 - math.floor(math.log10(high - low)) if high > low else 3
        written = (number(round(value, digits), ".3g") for value in (low, high))
        return {
            "label": self.label,
            "unit": self.unit,
            "low": low,
            "high": high,
            "text": "{} to {} {}".format(*written, self.unit),
        }

    def colour(self, values: np.ndarray) -> np.ndarray:
        """RGB bytes of ``values`` on this scale (NaN as the lowest colour)."""
        span = self.high - self.low
        scaled = (values - self.low) / span if span > 0 else np.zeros_like(values)
        return colormaps[self.colours](np.nan_to_num(scaled), bytes=True)[..., :3]


def map_png(values: np.ndarray, scale: Scale) -> bytes:
    """One map (ny, nx) as a PNG, row 0 at the bottom like the bed, coloured by ``scale``,
    with its colour bar below: ticks in the scale's unit, the label and the range."""
    image = Image.fromarray(scale.colour(values[::-1]))
    factor = max(1, MAP_PIXELS // max(values.shape))
    if factor > 1:
        image = image.resize(
            (image.width * factor, image.height * factor), Image.Resampling.NEAREST
        )
    width = max(image.width, BAR_WIDTH)
    out = Image.new("RGB", (width, image.height + BAR_HEIGHT), "white")
    out.paste(image, (0, 0))
    left, right, top = 8, width - 8, image.height + 6
    shown = scale.shown()
    low, high = shown["low"], shown["high"]
    strip = scale.colour(np.linspace(scale.low, scale.high, right - left)[None, :].repeat(12, 0))
    out.paste(Image.fromarray(strip), (left, top))
    draw = canvas(out)
    draw.rectangle((left - 1, top - 1, right, top + 12), outline="#888888")
    for tick in MaxNLocator(5).tick_values(low, high) if high > low else [low]:
        if low <= tick <= high:
            x = left + ((tick - low) / (high - low) if high > low else 0) * (right - left - 1)
            draw.line((x, top + 12, x, top + 15), fill="#444444")
            draw.text((x, top + 16), number(tick), fill="#444444", anchor="mt")
    draw.text((width // 2, top + 32), f"{scale.label}: {shown['text']}", fill="black", anchor="mt")
    return png(out)


CURVES = 12
"""Price-change curves drawn: the newest layers'; older ones add nothing to read."""
PANEL = (300, 200)  # pixels of one chart
MARGIN = (46, 22, 10, 30)  # left, top, right, bottom: room for ticks and titles


class Panel:
    """One chart drawn with Pillow: a title, axes with ticks from matplotlib's locators
    (its layout engine costs ~0.2 s a figure, far too much per layer), and data."""

    def __init__(self, image: Image.Image, left: int, title: str, label: str) -> None:
        self.draw = canvas(image)
        self.box = (left + MARGIN[0], MARGIN[1], left + PANEL[0] - MARGIN[2], PANEL[1] - MARGIN[3])
        self.draw.text((left + PANEL[0] // 2, 4), title, fill="black", anchor="mt")
        self.draw.text((left + PANEL[0] // 2, PANEL[1] - 12), label, fill="#444444", anchor="mt")
        self.x = self.y = (0.0, 1.0)
        self.log = False

    def scale(self, x: tuple[float, float], y: tuple[float, float], log: bool = False) -> None:
        """Set the axes' ranges and draw the frame and ticks."""
        self.log = log
        if log:
            y = (math.log10(y[0]), math.log10(y[1]))
        pad = (y[1] - y[0]) * 0.05 or 0.5
        self.x = x if x[1] > x[0] else (x[0] - 0.5, x[0] + 0.5)
        self.y = (y[0] - pad, y[1] + pad)
        left, _, right, bottom = self.box
        self.draw.rectangle(self.box, outline="#888888")
        for value in MaxNLocator(5, integer=True).tick_values(*self.x):
            if self.x[0] <= value <= self.x[1]:
                px = self._px(value)
                self.draw.line((px, bottom, px, bottom + 3), fill="#888888")
                self.draw.text((px, bottom + 4), number(value), fill="#444444", anchor="mt")
        ticks = (
            [t for t in range(math.floor(self.y[0]), math.ceil(self.y[1]) + 1)]
            if log
            else MaxNLocator(5).tick_values(*self.y)
        )
        for value in ticks:
            if self.y[0] <= value <= self.y[1]:
                py = self._py(value)
                self.draw.line((left - 3, py, left, py), fill="#888888")
                self.draw.line((left, py, right, py), fill="#eeeeee")
                text = f"1e{number(value)}" if log else number(value)
                self.draw.text((left - 5, py), text, fill="#444444", anchor="rm")

    def _px(self, x: float) -> float:
        left, _, right, _ = self.box
        return left + (x - self.x[0]) / (self.x[1] - self.x[0]) * (right - left)

    def _py(self, y: float) -> float:
        _, top, _, bottom = self.box
        return bottom - (y - self.y[0]) / (self.y[1] - self.y[0]) * (bottom - top)

    def points(self, xs: Sequence[float], ys: Sequence[float]) -> list[tuple[float, float]]:
        values = [math.log10(max(y, 1e-300)) if self.log else y for y in ys]
        low, high = self.y  # a zero on a log axis sits on the frame
        return [
            (self._px(x), self._py(min(max(y, low), high))) for x, y in zip(xs, values, strict=True)
        ]

    def line(self, xs: Sequence[float], ys: Sequence[float], colour: str, width: int) -> None:
        points = self.points(xs, ys)
        if len(points) > 1:
            self.draw.line(points, fill=colour, width=width)
        for px, py in points if len(points) < 40 and width > 1 else []:
            self.draw.ellipse((px - 2, py - 2, px + 2, py + 2), fill=colour)

    def bars(self, xs: Sequence[float], ys: Sequence[float], colour: str) -> None:
        half = max(1.0, (self._px(1) - self._px(0)) * 0.4)
        for px, py in self.points(xs, ys):
            self.draw.rectangle(
                (px - half, py, px + half, self._py(max(self.y[0], 0))), fill=colour
            )


def convergence_png(history: Sequence[dict[str, Any]], changes: dict[int, list[float]]) -> bytes:
    """Iterations and planning time per layer of the planning controller (open loop plans
    nothing, so its layers are left out), and the price change per iteration of the newest
    layers seen (the newest drawn strongest)."""
    history = [h for h in history if h.get("controller") != "ol"]
    image = Image.new("RGB", (3 * PANEL[0], PANEL[1]), "white")
    layers = list(range(1, len(history) + 1))
    span = (0.5, len(history) + 0.5)
    iterations = Panel(image, 0, "DMPC iterations per layer", "layer")
    counts = [h["iterations"] for h in history]
    iterations.scale(span, (0, max(counts, default=1)))
    iterations.bars(layers, counts, "#4c72b0")
    seconds = Panel(image, PANEL[0], "planning time per layer (s)", "layer")
    times = [h["seconds"] for h in history]
    seconds.scale(span, (min(times, default=0), max(times, default=1)))
    seconds.line(layers, times, "#dd8452", 2)
    prices = Panel(image, 2 * PANEL[0], "price change per iteration", "iteration")
    shown = [done for done in sorted(changes)[-CURVES:] if changes[done]]
    drawn = [v for done in shown for v in changes[done] if v > 0]
    prices.scale(
        (1, max((len(changes[d]) for d in shown), default=2)),
        (min(drawn, default=1e-6), max(drawn, default=1.0)),
        log=True,
    )
    for done in shown:
        strong = done == shown[-1]
        values = changes[done]
        prices.line(range(1, len(values) + 1), values, "#55a868" if strong else "#bbbbbb",
                    2 if strong else 1)  # fmt: skip
    if shown:
        prices.draw.text((prices.box[2] - 4, prices.box[1] + 4), f"layer {shown[-1]}",
                         fill="#55a868", anchor="rt")  # fmt: skip
    return png(image)


CONTROLLERS = {"ol": ("open loop", "#dd8452"), "dmpc": ("DMPC", "#4c72b0")}
"""How each controller is named and drawn in the error plot."""


def errors_png(history: Sequence[dict[str, Any]]) -> bytes:
    """RMS and largest absolute error against the reference per layer, one line per
    controller on the same layer axis, so DMPC reads straight against open loop."""
    image = Image.new("RGB", (2 * PANEL[0], PANEL[1]), "white")
    controllers = list(dict.fromkeys(h["controller"] for h in history))
    largest = max((h["max_abs_error_mm"] for h in history), default=0.0)
    unit, factor = length_unit(largest)
    span = (0.5, max((h["layer"] + 1 for h in history), default=1) + 0.5)
    for index, (key, title) in enumerate(
        (("rms_error_mm", "RMS error"), ("max_abs_error_mm", "max |error|"))
    ):
        panel = Panel(image, index * PANEL[0], f"{title} per layer ({unit})", "layer")
        values = [h[key] * factor for h in history]
        panel.scale(span, (0.0, max(values, default=1.0)))
        for row, controller in enumerate(controllers):
            name, colour = CONTROLLERS.get(controller, (controller, "#55a868"))
            mine = [h for h in history if h["controller"] == controller]
            panel.line([h["layer"] + 1 for h in mine], [h[key] * factor for h in mine], colour, 2)
            panel.draw.text((panel.box[0] + 4, panel.box[1] + 4 + 13 * row), name, fill=colour,
                            anchor="lt")  # fmt: skip
    return png(image)


BED_PIXELS = 320
"""The bed picture's longer side, in pixels."""


def bed_png(
    grid: Sequence[int], regions: Sequence[Sequence[int]], holders: dict[int, str]
) -> bytes:
    """The bed with its regions, each coloured by the worker holding it (grey: nobody), and
    a key of the workers below; row 0 at the bottom, like the maps."""
    nx, ny = grid
    scale = BED_PIXELS / max(nx, ny)
    workers = sorted(set(holders.values()))
    key_height = 16 * len(workers)
    width, height = round(nx * scale), round(ny * scale)
    image = Image.new("RGB", (width, height + key_height + 4), "white")
    draw = canvas(image)
    palette = colormaps["tab10"]

    def colour(worker: str | None) -> tuple[int, int, int]:
        if worker is None:
            return (221, 221, 221)
        r, g, b, _ = palette(workers.index(worker) % 10)
        return (round(r * 255), round(g * 255), round(b * 255))

    for index, (x0, x1, y0, y1) in enumerate(regions):
        box = (x0 * scale, height - (y1 + 1) * scale, (x1 + 1) * scale - 1, height - y0 * scale - 1)
        draw.rectangle(box, fill=colour(holders.get(index)), outline="white")
        if (x1 - x0 + 1) * scale >= 18:
            draw.text((box[0] + 3, box[1] + 2), str(index), fill="black")
    for row, worker in enumerate(workers):
        top = height + 4 + 16 * row
        draw.rectangle((2, top, 14, top + 12), fill=colour(worker))
        draw.text(
            (20, top),
            f"{worker}: regions {sorted(r for r, w in holders.items() if w == worker)}",
            fill="black",
        )
    return png(image)
