"""inkjet-coordinator: accepts jobs, runs them layer by layer on the workers and the plant."""

from __future__ import annotations

from inkjet.runtime.coordinator import CoordinatorSettings, serve
from inkjet.runtime.lifecycle import install_stop_handlers, setup_logging


def main(argv: list[str] | None = None) -> None:
    """Parse flags / INKJET_* variables, then serve until SIGTERM or SIGINT."""
    setup_logging()
    settings = CoordinatorSettings(
        _cli_parse_args=argv if argv is not None else True, _cli_prog_name="inkjet-coordinator"
    )
    serve(settings, install_stop_handlers())


if __name__ == "__main__":
    main()
