"""The ``inkjet`` command line: print a part, reproduce the paper's tables, manage jobs.

One module per group of commands: ``local`` (in this process), ``jobs`` (on a cluster,
through the options of ``connection``) and ``cluster`` (a local cluster, certificates);
``common`` holds the console, the error path and the progress bar they share.
"""

from __future__ import annotations

import logging

from inkjet.cli import cluster, jobs, local
from inkjet.cli.common import command_group

app = command_group(
    help="Closed-loop ink-jet 3D printing by distributed model predictive control.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
app.add_typer(local.app)
app.add_typer(jobs.app)
app.add_typer(cluster.app, name="cluster")


def main() -> None:
    """Console entry point: warnings and errors of the libraries as plain log lines."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    app()
