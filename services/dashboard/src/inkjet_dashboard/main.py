"""inkjet-dashboard: a live web view of the cluster's jobs, over HTTPS."""

from __future__ import annotations

from inkjet.runtime.lifecycle import run_service

from inkjet_dashboard.service import DashboardSettings, serve


def main(argv: list[str] | None = None) -> None:
    """Parse flags / INKJET_* variables, then serve until SIGTERM or SIGINT."""
    run_service("inkjet-dashboard", DashboardSettings, serve, argv)


if __name__ == "__main__":
    main()
