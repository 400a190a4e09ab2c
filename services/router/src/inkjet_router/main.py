"""inkjet-router: the cluster's Zenoh router (``inkjet-router --listen tcp/127.0.0.1:7447``)."""

from __future__ import annotations

from inkjet.runtime.lifecycle import run_service

from inkjet_router.service import RouterSettings, run_router


def main(argv: list[str] | None = None) -> None:
    """Parse flags / INKJET_ROUTER_* variables, then route until SIGTERM or SIGINT."""
    run_service("inkjet-router", RouterSettings, run_router, argv)


if __name__ == "__main__":
    main()
