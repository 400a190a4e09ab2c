"""Commands that run in this process, no cluster: print, calibrate, test-printer, validate,
example-job, reproduce."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, get_args

import typer

from inkjet.cli.common import command_group, console, fail, progress_bar, reported

if TYPE_CHECKING:  # the job model is loaded by the commands that read a job, not for --help
    from inkjet.config import JobConfig

app = command_group()


def job_with_overrides(job_file: Path | None, overrides: dict[str, Any]) -> JobConfig:
    """The job file (or the default job) with command-line overrides, validated as a whole."""
    from inkjet.config import JobConfig, load_job, parse_job

    job = load_job(job_file) if job_file else JobConfig()
    data = job.model_dump(mode="json")
    for dotted, value in overrides.items():
        if value is None:
            continue
        section, _, key = dotted.rpartition(".")
        target = data
        for part in filter(None, section.split(".")):
            target = target[part]
        target[key] = value
    return parse_job(data)


def check_controller(choice: str | None) -> str | None:
    """``--controller`` is a built-in kind or ``module:Class``; anything else is refused here."""
    from inkjet.config import ControllerKind

    builtin = get_args(ControllerKind)
    if choice is None or choice in builtin:
        return choice
    module, _, name = choice.partition(":")
    if not (module and name.isidentifier() and all(p.isidentifier() for p in module.split("."))):
        raise typer.BadParameter(
            f"{choice!r} is neither {', '.join(builtin)} nor module:Class "
            "(e.g. mymodule:MyController)"
        )
    return choice


def controller_overrides(choice: str | None) -> dict[str, str | None]:
    """The job overrides ``--controller`` stands for: a kind, or a class of the user's own."""
    if choice is not None and ":" in choice:
        return {"controller.kind": "custom", "controller.class": choice}
    return {"controller.kind": choice}


@app.command("print")
def print_command(
    job_file: Annotated[
        Path | None,
        typer.Argument(
            help="Job YAML file; without it the default job: the paper's T-shape on 60×60, "
            "5 layers of 0.03 mm, N = 5, DMPC."
        ),
    ] = None,
    out: Annotated[
        Path,
        typer.Option(
            help="Directory for height maps, droplet patterns, metrics.json and final_profile.png."
        ),
    ] = Path("results/print"),
    controller: Annotated[
        str | None,
        typer.Option(
            metavar="<kind|class>",
            callback=check_controller,
            help="Override controller.kind: ol, cmpc, dmpc, or module:Class — a controller "
            "class of your own, run in this process.",
        ),
    ] = None,
    shape: Annotated[
        str | None,
        typer.Option(
            help="Override part.shape: 't-shape', 'square' or a PNG mask path (one pixel per "
            "node, dark = print)."
        ),
    ] = None,
    nx: Annotated[int | None, typer.Option(help="Override grid.nx (nodes along x).")] = None,
    ny: Annotated[int | None, typer.Option(help="Override grid.ny (nodes along y).")] = None,
    layers: Annotated[int | None, typer.Option(help="Override part.layers.")] = None,
    horizon: Annotated[int | None, typer.Option(help="Override controller.horizon N.")] = None,
    seed: Annotated[int | None, typer.Option(help="Override the job's random seed.")] = None,
    compare_open_loop: Annotated[
        bool | None,
        typer.Option(
            "--compare-open-loop/--no-compare-open-loop",
            help="Also print open loop on the same printer draws (default: yes).",
        ),
    ] = None,
) -> None:
    """Print a part closed loop in this process and write the results to OUT."""
    from inkjet.job import job_grid
    from inkjet.printing.closed_loop import run_job
    from inkjet.printing.results import write_results
    from inkjet.resources import memory_refusal

    with reported():
        job = job_with_overrides(
            job_file,
            {
                **controller_overrides(controller),
                "part.shape": shape,
                "grid.nx": nx,
                "grid.ny": ny,
                "part.layers": layers,
                "controller.horizon": horizon,
                "seed": seed,
                "compare_open_loop": compare_open_loop,
            },
        )
    refusal = memory_refusal(job)
    if refusal:
        raise fail(refusal)
    if job.plant.kind == "bridge":  # say what each layer waits for, not only what went wrong
        logging.getLogger("inkjet.plant.bridge").setLevel(logging.INFO)
    console.print(
        f"printing {job.name}: {job.grid.nx}×{job.grid.ny} nodes, {job.part.layers} "
        f"layers, {job.controller.kind.upper()} N={job.controller.horizon}"
    )
    with progress_bar() as progress:
        tasks: dict[str, Any] = {}

        def on_layer(kind: str, record: Any) -> None:
            if kind not in tasks:
                tasks[kind] = progress.add_task(kind.upper(), total=job.part.layers, status="")
            status = f"{record.seconds:.2f} s/layer, {record.iterations} it" if kind != "ol" else ""
            progress.update(tasks[kind], advance=1, status=status)

        progress.console.print("building the lifted model …")
        try:
            with reported():
                runs = run_job(job, on_layer)
        except KeyboardInterrupt:  # the way to cancel, e.g. while a bridged layer waits
            console.print("interrupted: nothing written")
            raise typer.Exit(130) from None
    metrics = write_results(out, job, runs, job_grid(job))
    for kind, values in metrics.items():
        line = f"{kind.upper():5s} ‖e‖₂ = {values['tracking_error_l2_mm']:.4f} mm"
        if "improvement_over_ol" in values:
            line += f"  ({values['improvement_over_ol']:.1%} below open loop)"
        console.print(line)
    console.print(f"results in {out}/ (final_profile.png, metrics.json)")


@app.command("test-printer")
def test_printer(
    directory: Annotated[
        Path,
        typer.Argument(
            help="The bridge folder of the job (plant.bridge.dir): layers are read from its "
            "outbox/, scans written to its inbox/."
        ),
    ],
    job_file: Annotated[
        Path,
        typer.Option(
            "--job",
            help="The job being printed: its grid, printer, scanner and seed make the same "
            "draws as the plant-sim.",
        ),
    ],
    scan_format: Annotated[
        str,
        typer.Option(
            "--format",
            help="What the scans are written as: csv (the profile export), npy or tiff "
            "(a height map with a JSON sidecar).",
        ),
    ] = "csv",
) -> None:
    """Stand in for a printer and scanner at a printer bridge: print each layer of the outbox
    with the emulator and write its scan to the inbox, until interrupted (Ctrl-C)."""
    import threading

    from inkjet.config import load_job
    from inkjet.plant.testprinter import FORMATS, TestPrinter

    logging.getLogger("inkjet.plant.testprinter").setLevel(logging.INFO)  # say what it printed

    if scan_format not in FORMATS:
        raise typer.BadParameter(f"{scan_format!r} is not one of {', '.join(FORMATS)}")
    with reported():
        printer = TestPrinter(directory, load_job(job_file), scan_format)
    console.print(f"test printer: printing {directory}/outbox/ into {directory}/inbox/")
    try:
        printer.run(threading.Event())
    except KeyboardInterrupt:
        console.print(f"stopped; {sum(printer.printed.values())} layers printed")


@app.command()
def calibrate(
    job_file: Annotated[
        Path,
        typer.Argument(
            help="The job to calibrate for: its grid, part, "
            "plant (printer bridge or emulator) and seed."
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(help="Where to write the calibrated copy of the job (YAML)."),
    ],
    layers: Annotated[
        int, typer.Option(help="Calibration layers to print: the part's first layers.")
    ] = 3,
    variation: Annotated[
        float,
        typer.Option(
            help="Each node's volume is the open-loop volume times a seeded factor in "
            "[1 − variation, 1 + variation]: slopes under new droplets, which tell the "
            "flowability from the droplet's width. 0 prints plain open loop."
        ),
    ] = 0.9,
    report_dir: Annotated[
        Path | None,
        typer.Option(
            "--report",
            help="Directory for calibration.json (parameters, standard errors, residual per "
            "layer) and calibration.png; default: OUT's name with _calibration.",
        ),
    ] = None,
) -> None:
    """Print a short calibration run on the job's printer, fit the model to its scans
    (flowability, per axis where the pitches differ; volume gain; droplet width) and write
    the job with the fitted model to OUT. Prints on a fresh bed: the run is scrap."""
    from inkjet.config import load_job
    from inkjet.printing.calibrate import calibrate, write

    with reported(prefix=f"{job_file} is not a valid job:\n"):
        job = load_job(job_file)
    if job.plant.kind == "bridge":
        logging.getLogger("inkjet.plant.bridge").setLevel(logging.INFO)
    report_dir = report_dir or out.with_name(f"{out.stem}_calibration")
    console.print(f"calibrating {job.name}: {layers} layers on the {job.plant.kind} plant")
    with progress_bar() as progress, reported():
        task = progress.add_task("printing", total=layers, status="")
        calibration = calibrate(job, layers, variation, on_layer=lambda _: progress.advance(task))
    fitted = calibration.fit
    for name, value, error in zip(fitted.parameters.names(), fitted.parameters.vector(),
                                  fitted.standard_errors, strict=True):  # fmt: skip
        console.print(f"{name:>20s} = {value:.4g} ± {error:.2g}")
    for layer, (after, before) in enumerate(zip(fitted.rms_um, fitted.start_rms_um, strict=True)):
        console.print(
            f"layer {layer}: scan against model {before:.2f} µm RMS, fitted {after:.2f} µm"
        )
    with reported():
        write(calibration, out, report_dir)
    console.print(f"calibrated job in {out}; report in {report_dir}/")


@app.command()
def validate(job_file: Annotated[Path, typer.Argument(help="Job YAML file to check.")]) -> None:
    """Check a job file and report every problem, without running anything.

    Opens the droplet library file the job names, as `print` does, so a file that would
    fail there fails here (a synthetic library is made from settings already checked).
    """
    from inkjet.config import load_job
    from inkjet.job import build_library
    from inkjet.resources import memory_refusal

    with reported(prefix=f"{job_file} is not a valid job:\n"):
        job = load_job(job_file)
        if job.plant.library.source != "synthetic":
            build_library(job)
    refusal = memory_refusal(job)
    if refusal:
        raise fail(f"{job_file}: valid, but too large to print here: {refusal}")
    console.print(
        f"{job_file}: valid job {job.name!r} ({job.grid.nx}×{job.grid.ny}, "
        f"{job.part.layers} layers, {job.controller.kind})"
    )


@app.command("example-job")
def example_job() -> None:
    """Print the default job as YAML, every setting spelled out: a template to edit."""
    from inkjet.config import JobConfig, dump_job

    typer.echo(dump_job(JobConfig()), nl=False)


@app.command()
def reproduce(
    out: Annotated[
        Path, typer.Option(help="Directory for tables.md, cells.json and timing.png.")
    ] = Path("results/reproduction"),
    quick: Annotated[
        bool, typer.Option(help="A subset (sizes 40 and 60) that finishes within about 10 minutes.")
    ] = False,
    sizes: Annotated[
        list[int] | None,
        typer.Option(
            "--size", help="Grid size n (n × n); repeat for several. Default 40 50 60 80 100."
        ),
    ] = None,
    horizons: Annotated[
        list[int] | None,
        typer.Option("--horizon", help="Prediction horizon N; repeat for several. Default 1 3 5."),
    ] = None,
    budget: Annotated[
        float | None,
        typer.Option(
            help="Seconds a single table cell (one controller, size and horizon, all layers) may "
            "take; a cell over budget is stopped and marked instead of hanging. Default 600, "
            "or 60 with --quick."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the printer and scanner draws.")] = 0,
    jobs: Annotated[
        int,
        typer.Option(help="Cells run at a time, each in its own process (one per free core)."),
    ] = 1,
) -> None:
    """Reproduce the paper's Tables I and II (tracking and time) and a Fig. 7 timing plot."""
    from inkjet.printing.reproduce import QUICK, Reproduction

    base = QUICK if quick else Reproduction()
    plan = Reproduction(
        sizes=sizes or base.sizes,
        horizons=horizons or base.horizons,
        budget_seconds=budget or base.budget_seconds,
        seed=seed,
        jobs=jobs,
    )
    with reported(ValueError):
        plan.check()
    with progress_bar() as progress:
        task = progress.add_task("cells", total=plan.cell_count(), status="")

        def on_cell(label: str) -> None:
            progress.update(task, advance=1, status=label)

        tables = plan.run(out, on_cell)
    typer.echo(tables)
    console.print(f"tables in {out}/tables.md, plot in {out}/timing.png")
