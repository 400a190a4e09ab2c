"""PNG figures: final height profiles against the reference (Fig. 6), the profile of every
layer of a 3-D part, solve times (Fig. 7), and a calibration's fit.

Drawn on matplotlib's :class:`~matplotlib.figure.Figure` directly, not through pyplot: files
only, no display or global figure state, and half a second less to import.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure

from inkjet.model.grid import Grid
from inkjet.printing.closed_loop import PrintRun

LABELS = {"ol": "open loop", "cmpc": "CMPC", "dmpc": "DMPC"}
MAP_PIXELS = 400
"""Largest number of nodes shown along a height map's side."""


def final_profile_figure(runs: Mapping[str, PrintRun], grid: Grid, path: Path) -> None:
    """Final height maps next to the reference, and a cut along y through the middle column."""
    reference = grid.to_map(next(iter(runs.values())).reference)
    finals = {kind: grid.to_map(run.layers[-1].heights) for kind, run in runs.items()}
    top = max([reference.max(), *(m.max() for m in finals.values())]) * 1e3
    fig = Figure(figsize=(4 * (len(finals) + 1), 7.5), layout="constrained")
    grid_spec = fig.add_gridspec(2, len(finals) + 1, height_ratios=[1.3, 1])
    extent = (0, grid.nx * grid.pitch_x, grid.ny * grid.pitch_y, 0)
    panels = {"reference": reference, **finals}
    # A panel is a few hundred pixels wide: larger maps are shown every step-th node
    # (a 1000 × 1000 map would otherwise cost matplotlib hundreds of MB to resample).
    step = max(1, -(-max(grid.nx, grid.ny) // MAP_PIXELS))
    for column, (name, heights) in enumerate(panels.items()):
        ax = fig.add_subplot(grid_spec[0, column])
        shown = heights[::step, ::step] * 1e3
        image = ax.imshow(shown, vmin=0, vmax=top, extent=extent, cmap="viridis")
        title = LABELS.get(name, name)
        if name in runs:
            title += f"\n‖e‖₂ = {runs[name].tracking_error():.3f} mm"
        ax.set_title(title)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
    fig.colorbar(image, ax=fig.axes, label="height (µm)", shrink=0.8)
    cut = fig.add_subplot(grid_spec[1, :])
    y = (np.arange(grid.ny) + 0.5) * grid.pitch_y
    middle = grid.nx // 2
    cut.plot(y, reference[:, middle] * 1e3, "k--", label="reference")
    for kind, heights in finals.items():
        cut.plot(y, heights[:, middle] * 1e3, label=LABELS.get(kind, kind))
    cut.set_xlabel(f"y (mm) at x = {(middle + 0.5) * grid.pitch_x:.2f} mm")
    cut.set_ylabel("height (µm)")
    cut.legend()
    cut.grid(alpha=0.3)
    fig.savefig(path, dpi=110)


def layer_profiles_figure(
    runs: Mapping[str, PrintRun], references: Sequence[np.ndarray], grid: Grid, path: Path
) -> None:
    """The cut along x through the middle row after every layer, one panel per controller,
    with each layer's reference dashed: how a part that changes shape is followed."""
    fig = Figure(figsize=(5.5 * len(runs), 4), layout="constrained")
    axes = fig.subplots(1, len(runs), sharey=True, squeeze=False)
    x = (np.arange(grid.nx) + 0.5) * grid.pitch_x
    middle = grid.ny // 2
    colours = colormaps["viridis"](np.linspace(0, 0.9, len(references)))
    for ax, (kind, run) in zip(axes[0], runs.items(), strict=True):
        for record, reference, colour in zip(run.layers, references, colours, strict=False):
            ax.plot(x, grid.to_map(reference)[middle] * 1e3, "--", color=colour, linewidth=0.8)
            ax.plot(x, grid.to_map(record.heights)[middle] * 1e3, color=colour)
        ax.set_title(f"{LABELS.get(kind, kind)}: ‖e‖₂ = {run.tracking_error():.3f} mm")
        ax.set_xlabel(f"x (mm) at y = {(middle + 0.5) * grid.pitch_y:.2f} mm")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("height (µm); dashed: reference after each layer")
    fig.savefig(path, dpi=110)


def timing_figure(
    sizes: Sequence[int],
    seconds: Mapping[str, Mapping[int, Sequence[float | None]]],
    horizons: Sequence[int],
    over_budget_at: float,
    path: Path,
    partial: Collection[tuple[str, int | None, int]] = (),
) -> None:
    """Per-layer solve time against grid size, one line per controller and horizon (Fig. 7).

    ``seconds[kind][N]`` lists a time per size, ``None`` where the cell finished no layer
    within its budget; those are drawn as × at ``over_budget_at``, the per-layer time the
    budget allows (a lower bound of the true time). Cells in ``partial`` (kind, N, size) ran
    out of budget after some layers: their time, over those layers, is drawn hollow.
    """
    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.subplots()
    for kind, by_horizon in seconds.items():
        for horizon in horizons:
            values = [np.nan if v is None else v for v in by_horizon[horizon]]
            (line,) = ax.plot(
                sizes,
                values,
                marker="o",
                linestyle="-" if kind == "dmpc" else "--",
                label=f"{LABELS.get(kind, kind)} N={horizon}",
            )
            colour = line.get_color()
            cut = [
                (s, v) for s, v in zip(sizes, values, strict=True) if (kind, horizon, s) in partial
            ]
            if cut:
                ax.plot(*zip(*cut, strict=True), "o", color=colour, markerfacecolor="white")
            over = [s for s, v in zip(sizes, by_horizon[horizon], strict=True) if v is None]
            ax.plot(over, [over_budget_at] * len(over), "x", color=colour, markersize=9)
    ax.axhline(over_budget_at, color="grey", linewidth=0.8, linestyle=":")
    ax.annotate(
        "budget per layer; × none done, ○ first layers only",
        (sizes[0], over_budget_at),
        textcoords="offset points",
        xytext=(2, 4),
        color="grey",
    )
    ax.set_yscale("log")
    ax.set_xlabel("grid size n (n × n nodes)")
    ax.set_ylabel("mean solve time per layer (s)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(ncols=2, loc="lower right")
    fig.savefig(path, dpi=110)


def calibration_figure(
    scans: np.ndarray, predicted: np.ndarray, rms_um: Sequence[float], grid: Grid, path: Path
) -> None:
    """The last calibration layer as scanned, as the fitted model predicts it, their
    difference, and every layer's predicted against scanned heights node by node.

    ``scans`` and ``predicted`` are (nodes, layers) in mm; ``rms_um`` their RMS difference
    per layer.
    """
    scanned = grid.to_map(scans[:, -1]) * 1e3
    last_predicted = grid.to_map(predicted[:, -1]) * 1e3
    step = max(1, -(-max(grid.nx, grid.ny) // MAP_PIXELS))
    extent = (0, grid.nx * grid.pitch_x, grid.ny * grid.pitch_y, 0)
    fig = Figure(figsize=(16, 4.2), layout="constrained")
    top = max(scanned.max(), last_predicted.max())
    last = scans.shape[1] - 1
    for column, (title, shown) in enumerate(
        [(f"layer {last} scanned", scanned), ("fitted model's prediction", last_predicted)]
    ):
        ax = fig.add_subplot(1, 4, column + 1)
        image = ax.imshow(shown[::step, ::step], vmin=0, vmax=top, extent=extent, cmap="viridis")
        ax.set_title(title)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
    fig.colorbar(image, ax=fig.axes[:2], label="height (µm)", shrink=0.8)
    difference = scanned - last_predicted
    bound = float(np.abs(difference).max()) or 1.0
    ax = fig.add_subplot(1, 4, 3)
    image = ax.imshow(difference[::step, ::step], vmin=-bound, vmax=bound, extent=extent,
                      cmap="RdBu_r")  # fmt: skip
    ax.set_title(f"scanned − predicted (RMS {rms_um[-1]:.2f} µm)")
    ax.set_xlabel("x (mm)")
    fig.colorbar(image, ax=ax, label="µm", shrink=0.8)
    ax = fig.add_subplot(1, 4, 4)
    shown_nodes = np.random.default_rng(0).permutation(grid.n)[:20_000]  # a legible cloud
    for layer in range(scans.shape[1]):
        ax.plot(predicted[shown_nodes, layer] * 1e3, scans[shown_nodes, layer] * 1e3, ".",
                markersize=1.5, alpha=0.4, label=f"layer {layer}")  # fmt: skip
    top_um = float(scans.max()) * 1e3
    ax.plot([0, top_um], [0, top_um], "k--", linewidth=0.8)
    ax.set_xlabel("predicted (µm)")
    ax.set_ylabel("scanned (µm)")
    ax.set_title("every node, fitted model")
    ax.legend(markerscale=6)
    fig.savefig(path, dpi=100)
