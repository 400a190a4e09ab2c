"""inkjet-region-worker: holds DMPC regions of whatever job the coordinator assigns."""

from __future__ import annotations

from inkjet.runtime.lifecycle import run_service

from inkjet_region_worker.service import WorkerSettings, serve


def main(argv: list[str] | None = None) -> None:
    """Parse flags / INKJET_* variables, then serve until SIGTERM or SIGINT."""
    run_service("inkjet-region-worker", WorkerSettings, serve, argv)


if __name__ == "__main__":
    main()
