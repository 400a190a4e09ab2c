"""The pictures of a job's page, drawn on the server as PNG: no script library in the
browser, and a bed of any size arrives as a few hundred kB.

Maps come downsampled by the coordinator (:mod:`inkjet.previews`); plots are matplotlib
figures drawn without pyplot, so threads can draw side by side.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from PIL import Image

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


def convergence_png(history: Sequence[dict[str, Any]], changes: dict[int, list[float]]) -> bytes:
    """Iterations and planning time per layer, and the price change per iteration of every
    layer seen (the newest drawn strongest)."""
    figure = Figure(figsize=(9, 2.8), dpi=80, layout="constrained")
    iterations, seconds, prices = figure.subplots(1, 3)
    layers = np.arange(1, len(history) + 1)
    iterations.bar(layers, [h["iterations"] for h in history], color="#4c72b0")
    iterations.set(title="DMPC iterations per layer", xlabel="layer (all controllers)")
    seconds.plot(layers, [h["seconds"] for h in history], "o-", color="#dd8452")
    seconds.set(title="planning time per layer (s)", xlabel="layer (all controllers)")
    newest = max(changes, default=None)
    for done, values in sorted(changes.items()):
        if values:
            strong = done == newest
            prices.semilogy(
                np.arange(1, len(values) + 1),
                np.maximum(values, 1e-300),
                color="#55a868" if strong else "#bbbbbb",
                linewidth=2 if strong else 0.8,
                label=f"layer {done}" if strong else None,
            )
    prices.set(title="price change ‖Δλ‖ per iteration", xlabel="iteration")
    if newest is not None and changes[newest]:
        prices.legend(loc="upper right", fontsize=8)
    for axes in (iterations, seconds, prices):
        axes.grid(alpha=0.3)
    return _png(figure)


def bed_png(
    grid: Sequence[int], regions: Sequence[Sequence[int]], holders: dict[int, str]
) -> bytes:
    """The bed with its regions, each coloured by the worker holding it (grey: nobody)."""
    nx, ny = grid
    figure = Figure(figsize=(4.2, 4.2 * ny / nx + 0.6), dpi=80, layout="constrained")
    axes = figure.subplots()
    workers = sorted(set(holders.values()))
    palette = colormaps["tab10"]
    for index, (x0, x1, y0, y1) in enumerate(regions):
        worker = holders.get(index)
        colour = palette(workers.index(worker) % 10) if worker else "#dddddd"
        axes.add_patch(
            Rectangle((x0, y0), x1 - x0 + 1, y1 - y0 + 1, facecolor=colour, edgecolor="white")
        )
        axes.text((x0 + x1 + 1) / 2, (y0 + y1 + 1) / 2, str(index), ha="center", va="center",
                  fontsize=7)  # fmt: skip
    for worker in workers:
        axes.add_patch(Rectangle((0, 0), 0, 0, color=palette(workers.index(worker) % 10),
                                 label=worker))  # fmt: skip
    axes.set(xlim=(0, nx), ylim=(0, ny), aspect="equal", title="regions by worker")
    if workers:
        axes.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=3, fontsize=8)
    return _png(figure)
