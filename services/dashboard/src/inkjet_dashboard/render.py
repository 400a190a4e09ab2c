"""The pictures of a job's page, drawn on the server as PNG: no script library in the
browser, and a bed of any size arrives as a few hundred kB.

Maps come downsampled by the coordinator (:mod:`inkjet.previews`) and are coloured with
Pillow, like the bed; the convergence plots are matplotlib figures drawn without pyplot, so
threads can draw side by side.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator, NullLocator
from PIL import Image, ImageDraw

MAP_COLOURS = {"heights": "viridis", "error": "RdBu_r", "pattern": "magma"}
"""Colour map per map; the error's is diverging, centred on zero."""
MAP_PIXELS = 320
"""Maps are drawn this many pixels on their longer side, cells as blocks (nearest)."""


def map_png(name: str, values: np.ndarray) -> bytes:
    """One map (ny, nx) as a PNG, row 0 at the bottom like the bed, colour-scaled to its range
    (the error symmetric about zero)."""
    finite = values[np.isfinite(values)]
    low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if name == "error":
        low, high = -max(abs(low), abs(high)), max(abs(low), abs(high))
    scaled = (values - low) / (high - low) if high > low else np.zeros_like(values)
    rgba = colormaps[MAP_COLOURS[name]](np.nan_to_num(scaled[::-1]), bytes=True)
    image = Image.fromarray(rgba[..., :3])
    factor = max(1, MAP_PIXELS // max(values.shape))
    if factor > 1:
        image = image.resize((image.width * factor, image.height * factor), Image.NEAREST)
    out = io.BytesIO()
    image.save(out, format="PNG", compress_level=1)  # speed over size: it is shown once
    return out.getvalue()


def _png(figure: Figure) -> bytes:
    out = io.BytesIO()
    FigureCanvasAgg(figure).print_png(out)
    return out.getvalue()


CURVES = 12
"""Price-change curves drawn: the newest layers'; older ones add nothing to read."""


def convergence_png(history: Sequence[dict[str, Any]], changes: dict[int, list[float]]) -> bytes:
    """Iterations and planning time per layer, and the price change per iteration of the
    newest layers seen (the newest drawn strongest)."""
    figure = Figure(figsize=(9, 2.6), dpi=80)
    figure.subplots_adjust(left=0.06, right=0.99, bottom=0.17, top=0.89, wspace=0.25)
    iterations, seconds, prices = figure.subplots(1, 3)
    layers = np.arange(1, len(history) + 1)
    iterations.bar(layers, [h["iterations"] for h in history], color="#4c72b0")
    seconds.plot(layers, [h["seconds"] for h in history], ".-", color="#dd8452")
    newest = max(changes, default=None)
    for done in sorted(changes)[-CURVES:]:
        values = changes[done]
        if values:
            strong = done == newest
            prices.semilogy(
                np.arange(1, len(values) + 1),
                np.maximum(values, 1e-300),
                color="#55a868" if strong else "#bbbbbb",
                linewidth=2 if strong else 0.8,
                label=f"layer {done}" if strong else None,
            )
    titles = {
        iterations: ("DMPC iterations per layer", "layer (all controllers)"),
        seconds: ("planning time per layer (s)", "layer (all controllers)"),
        prices: ("price change ‖Δλ‖ per iteration", "iteration"),
    }
    for axes, (title, label) in titles.items():
        axes.set_title(title, y=1.0, fontsize=10)  # a set place: no layout pass per draw
        axes.set_xlabel(label, fontsize=9)
        axes.xaxis.set_major_locator(MaxNLocator(5, integer=True))
        axes.yaxis.set_minor_locator(NullLocator())
        axes.tick_params(labelsize=8)
    if newest is not None and changes[newest]:
        prices.legend(loc="upper right", fontsize=8)
    return _png(figure)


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
    draw = ImageDraw.Draw(image)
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
    out = io.BytesIO()
    image.save(out, format="PNG", compress_level=1)
    return out.getvalue()
