"""docs/protocol.md follows the code: its generated tables are current, its lists complete.

Regenerate with ``uv run python docs/protocol_tables.py docs/protocol.md``.
"""

from __future__ import annotations

import ast
import re
import sys
import typing
from pathlib import Path

import numpy as np
from inkjet.printing.closed_loop import LayerRecord, PrintRun
from inkjet.printing.results import write_metrics
from inkjet.runtime.keys import JOB_KINDS, Keys, placeholders
from inkjet.runtime.messages import Action
from inkjet.runtime.wire import PROTOCOL_VERSION
from inkjet_coordinator.jobstore import JobState

DOCS = Path(__file__).resolve().parent.parent / "docs"
PAGE = DOCS / "protocol.md"
sys.path.insert(0, str(DOCS))  # the page's generator lives beside it, not in the library
from protocol_tables import EXAMPLE, main, refresh  # noqa: E402


def first_column(heading: str) -> set[str]:
    """The backticked names in the first cells of the table under ``heading``."""
    text = PAGE.read_text().split(f"\n{heading}\n", 1)[1]
    section = re.split(r"\n#{2,3} ", text, maxsplit=1)[0]
    cells = [line.split("|")[1] for line in section.splitlines() if line.startswith("| ")]
    return {name for cell in cells for name in re.findall(r"`([^`]+)`", cell)}


def test_the_generated_tables_are_those_the_code_renders() -> None:
    page = PAGE.read_text()
    assert refresh(page, DOCS) == page, (
        "docs/protocol.md is out of date: uv run python docs/protocol_tables.py docs/protocol.md"
    )
    assert main([str(PAGE), "--check"]) == 0
    assert f"The protocol version is **{PROTOCOL_VERSION}**" in page


def test_the_api_job_state_and_metrics_tables_name_every_field(tmp_path) -> None:
    assert set(typing.get_args(Action)) <= first_column("## Coordinator API")
    assert set(JobState.model_fields) == first_column("### Job state")
    grid = np.zeros(4)
    record = LayerRecord(0, grid, grid, grid, 0.1, 3, True)
    runs = {c: PrintRun(c, grid + 0.01, [record]) for c in ("ol", "dmpc")}
    metrics = write_metrics(tmp_path, runs)
    names = {name for figures in metrics.values() for name in figures}  # type: ignore[attr-defined]
    assert names == first_column("### Metrics")


def test_every_job_key_parses_back_to_its_ids() -> None:
    keys = Keys("lab/inkjet")
    for kind in JOB_KINDS:
        ids = {"job": "j1", "layer": 4, "region": 2}
        info = keys.parse(keys.of(kind, **ids))
        assert info.kind is kind and info.job == "j1"
        for name in ("layer", "region"):
            assert getattr(info, name) == (ids[name] if name in placeholders(kind) else -1)


def test_the_standalone_client_needs_only_zenoh_numpy_and_yaml() -> None:
    tree = ast.parse((DOCS / EXAMPLE).read_text())
    modules = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import)
               for alias in node.names}  # fmt: skip
    modules |= {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    top = {str(name).split(".")[0] for name in modules}
    assert top - set(sys.stdlib_module_names) == {"zenoh", "numpy", "yaml"}
