"""inkjet-region-worker: holds DMPC regions of whatever job the coordinator assigns."""

from __future__ import annotations

from inkjet.runtime.lifecycle import install_stop_handlers, setup_logging
from inkjet.runtime.worker import WorkerSettings, serve


def main(argv: list[str] | None = None) -> None:
    """Parse flags / INKJET_* variables, then serve until SIGTERM or SIGINT."""
    setup_logging()
    settings = WorkerSettings(
        _cli_parse_args=argv if argv is not None else True, _cli_prog_name="inkjet-region-worker"
    )
    serve(settings, install_stop_handlers())


if __name__ == "__main__":
    main()
