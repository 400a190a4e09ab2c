"""inkjet-plant-sim: the emulated printer and scanner, one print query per layer."""

from __future__ import annotations

from inkjet.runtime.lifecycle import install_stop_handlers, setup_logging
from inkjet.runtime.plant import PlantSettings, serve


def main(argv: list[str] | None = None) -> None:
    """Parse flags / INKJET_* variables, then serve until SIGTERM or SIGINT."""
    setup_logging()
    settings = PlantSettings(
        _cli_parse_args=argv if argv is not None else True, _cli_prog_name="inkjet-plant-sim"
    )
    serve(settings, install_stop_handlers())


if __name__ == "__main__":
    main()
