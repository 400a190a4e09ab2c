"""inkjet-plant-sim: the emulated printer and scanner, one print query per layer."""

from __future__ import annotations

from inkjet.runtime.lifecycle import run_service

from inkjet_plant_sim.service import PlantSettings, serve


def main(argv: list[str] | None = None) -> None:
    """Parse flags / INKJET_* variables, then serve until SIGTERM or SIGINT."""
    run_service("inkjet-plant-sim", PlantSettings, serve, argv)


if __name__ == "__main__":
    main()
