"""A controller of one's own, named by ``controller.class``: the documented example prints
through the same closed loop as the others, and every way of naming it wrongly is an error
that names the field."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from inkjet.cli import app
from inkjet.config import ConfigError, parse_job
from inkjet.printing.closed_loop import run_job
from inkjet.printing.controllers import custom_class
from inkjet.printing.results import read_layer
from typer.testing import CliRunner

DOCS = Path(__file__).parents[1] / "docs"
EXAMPLE = DOCS / "examples" / "proportional.py"
SMALL = {"grid": {"nx": 20, "ny": 20}, "part": {"layers": 3}, "controller": {"horizon": 2}}


def custom(spec: str) -> dict:
    """The small job, printed by the class ``spec`` names."""
    return {**SMALL, "controller": {**SMALL["controller"], "kind": "custom", "class": spec}}


@pytest.fixture
def examples(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(EXAMPLE.parent))


def test_the_docs_quote_the_example_as_it_is() -> None:
    assert f"```python\n{EXAMPLE.read_text()}```" in (DOCS / "controllers.md").read_text()


def test_the_documented_example_prints_like_a_built_in_controller(
    examples: None, tmp_path: Path
) -> None:
    job_file, out = tmp_path / "job.yaml", tmp_path / "out"
    job_file.write_text(json.dumps(custom("proportional:Proportional")))
    result = CliRunner().invoke(app, ["print", str(job_file), "--out", str(out)])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {"ol", "custom"}
    assert metrics["custom"]["tracking_error_l2_mm"] > 0
    assert len(metrics["custom"]["layers"]) == 3
    assert (out / "final_profile.png").stat().st_size > 10_000
    for layer in range(3):
        mine, blind = read_layer(out, "custom", layer), read_layer(out, "ol", layer)
        if layer > 0:  # the first scan is the flat substrate, where both agree
            assert not np.allclose(mine.pattern, blind.pattern), "it acted on the scans"


@pytest.mark.parametrize(
    ("controller", "message"),
    [
        ({"kind": "custom"}, "controller.class: kind 'custom' needs the controller"),
        ({"kind": "dmpc", "class": "a:B"}, "controller.class: only for kind 'custom'"),
        ({"kind": "custom", "class": "a.B"}, "controller.class: 'a.B' is not 'module:Class'"),
    ],
)
def test_class_and_kind_go_together(controller: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        parse_job({"controller": controller})


def test_the_class_is_written_back_under_its_own_key() -> None:
    job = parse_job(custom("proportional:Proportional"))
    assert job.model_dump(mode="json")["controller"]["class"] == "proportional:Proportional"


def test_a_broken_module_is_a_config_error(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "broken_controller.py").write_text("raise RuntimeError('half written')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ConfigError, match=r"controller\.class: importing module .* half written"):
        custom_class(parse_job(custom("broken_controller:Anything")).controller)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("no_such_module:Controller", "no module 'no_such_module' to import"),
        ("proportional:Missing", "module 'proportional' has no 'Missing'"),
        ("proportional:LayerPlan", "'proportional:LayerPlan' is not a controller"),
        ("proportional:np", "'proportional:np' is not a controller"),
    ],
)
def test_a_class_that_cannot_be_used_is_a_config_error(
    examples: None, spec: str, message: str
) -> None:
    with pytest.raises(ConfigError, match=re.escape(f"controller.class: {message}")):
        custom_class(parse_job(custom(spec)).controller)


def test_print_says_what_is_wrong_without_a_traceback(tmp_path: Path) -> None:
    job_file = tmp_path / "job.yaml"
    job_file.write_text(json.dumps(custom("no_such_module:Controller")))
    result = CliRunner().invoke(app, ["print", str(job_file), "--out", str(tmp_path)])
    said = " ".join(result.output.split())
    assert result.exit_code == 2 and "controller.class: no module" in said
    assert "Traceback" not in result.output


def test_a_pattern_outside_the_box_stops_the_print(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "greedy.py").write_text(
        "import numpy as np\n"
        "from inkjet.printing.controllers import LayerPlan\n\n"
        "class Greedy:\n"
        "    def __init__(self, model):\n"
        "        self.n = model.grid.n\n\n"
        "    def plan(self, measured, layer):\n"
        "        return LayerPlan(np.full(self.n, 1e6), 0.0, 0, True)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    said = re.escape("controller.class greedy:Greedy: layer 0's pattern leaves")
    with pytest.raises(ValueError, match=said):
        run_job(parse_job({**custom("greedy:Greedy"), "compare_open_loop": False}))
