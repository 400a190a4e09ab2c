"""inkjet-coordinator: accepts jobs, runs them layer by layer on the workers and the plant."""

from __future__ import annotations

from inkjet.runtime.lifecycle import run_service

from inkjet_coordinator.service import CoordinatorSettings, serve


def main(argv: list[str] | None = None) -> None:
    """Parse flags / INKJET_* variables, then serve until SIGTERM or SIGINT."""
    run_service("inkjet-coordinator", CoordinatorSettings, serve, argv)


if __name__ == "__main__":
    main()
