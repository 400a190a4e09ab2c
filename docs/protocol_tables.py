"""The tables of docs/protocol.md, rendered from the code so the page cannot drift from it.

The header table comes from :class:`inkjet.runtime.wire.Header`, the message table from
:data:`inkjet.runtime.messages.SPECS`, the body tables from the body models' fields, and the
listing of the standalone client from its file. Each sits in the page between
``<!-- generated: NAME -->`` and ``<!-- end generated: NAME -->``. Rewrite them with::

    uv run python docs/protocol_tables.py docs/protocol.md

and add ``--check`` to report drift only (exit 1), as a test does.
"""

from __future__ import annotations

import argparse
import enum
import json
import re
import sys
import types
import typing
from collections.abc import Callable
from pathlib import Path

from inkjet.runtime.messages import SPECS, Body, Empty, Kind
from inkjet.runtime.wire import Header
from pydantic import BaseModel
from pydantic.fields import FieldInfo


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def type_name(annotation: object) -> str:
    """A field's type as a reader of the JSON sees it: ``list[int]``, ``str | null`` …"""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Literal:
        return " | ".join(json.dumps(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " | ".join(type_name(a) for a in args)
    if annotation is type(None):
        return "null"
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        return "str"
    if origin is not None:
        inner = ", ".join("…" if a is Ellipsis else type_name(a) for a in args)
        return f"{getattr(origin, '__name__', str(origin))}[{inner}]"
    return getattr(annotation, "__name__", str(annotation))


def _default(field: FieldInfo) -> str:
    if field.is_required():
        return "required"
    value = field.default_factory() if field.default_factory else field.default  # type: ignore[call-arg]
    return f"`{json.dumps(value, default=str)}`"


def _constraints(field: FieldInfo) -> str:
    """The limits pydantic enforces on a field, in words."""
    words = []
    for item in field.metadata:
        for name, text in (("ge", "≥ {}"), ("max_length", "at most {} long"), ("pattern", "{}")):
            value = getattr(item, name, None)
            if value is not None:
                words.append(text.format(f"`{value}`" if name == "pattern" else value))
    return f" ({'; '.join(words)})" if words else ""


def fields_table(model: type[BaseModel]) -> str:
    """One row per field: name, JSON type, default, description and limits."""
    rows = ["| field | type | default | meaning |", "|---|---|---|---|"]
    for name, field in model.model_fields.items():
        kind = _cell(f"`{type_name(field.annotation)}`")
        meaning = _cell((field.description or "") + _constraints(field))
        rows.append(f"| `{name}` | {kind} | {_default(field)} | {meaning} |")
    return "\n".join(rows)


def _names(names: typing.Iterable[str]) -> str:
    return ", ".join(f"`{n}`" for n in names)


def messages_table() -> str:
    """One row per kind: its key, path, body fields and arrays."""
    rows = [
        "| kind | key | from → to | body | arrays | what |",
        "|---|---|---|---|---|---|",
    ]
    for kind, spec in SPECS.items():
        key = f"`{{ns}}/{spec.key.replace('{kind}', kind.value)}`" if spec.key else "the query's"
        body = _names(spec.body.model_fields)
        arrays = "any names (files, maps)" if spec.arrays is None else _names(spec.arrays)
        if spec.reply_arrays:
            arrays += f"; reply: {_names(spec.reply_arrays)}"
        cells = [f"`{kind}`", key, spec.path, body, arrays, spec.summary]
        rows.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    return "\n".join(rows)


def bodies_tables() -> str:
    """A table of fields per body model, named with the kinds that carry it."""
    models: dict[type[Body], list[Kind]] = {}
    for kind, spec in SPECS.items():
        models.setdefault(spec.body, []).append(kind)
    parts = []
    for model, kinds in models.items():
        if model is Empty:
            continue
        parts.append(f"**{_names(kinds)}** — `{model.__name__}`\n\n{fields_table(model)}")
    empty = models.get(Empty, [])
    parts.append(f"{_names(empty)} carry an empty body `{{}}`: all they say is in ids and arrays.")
    return "\n\n".join(parts)


EXAMPLE = Path("examples/standalone_client.py")
"""The standalone client, relative to the docs directory; the page shows it whole."""


def example_listing(docs: Path) -> str:
    return f"```python\n{(docs / EXAMPLE).read_text()}```"


SECTIONS: dict[str, Callable[[Path], str]] = {
    "header": lambda _docs: fields_table(Header),
    "messages": lambda _docs: messages_table(),
    "bodies": lambda _docs: bodies_tables(),
    "example": example_listing,
}


def refresh(page: str, docs: Path) -> str:
    """``page`` (in directory ``docs``) with every generated section rendered anew."""
    for name, render in SECTIONS.items():
        start, end = f"<!-- generated: {name} -->\n", f"<!-- end generated: {name} -->"
        found = re.search(re.escape(start) + ".*?" + re.escape(end), page, re.S)
        if found is None:
            raise ValueError(f"the page has no generated section {name!r}")
        section = f"{start}{render(docs)}\n{end}"
        page = page[: found.start()] + section + page[found.end() :]
    return page


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("page", type=Path, help="docs/protocol.md")
    parser.add_argument("--check", action="store_true", help="only report drift (exit 1)")
    args = parser.parse_args(argv)
    page = args.page.read_text()
    fresh = refresh(page, args.page.parent)
    if args.check:
        if fresh != page:
            print(f"{args.page}: generated tables are out of date; run without --check")
        return int(fresh != page)
    args.page.write_text(fresh)
    return 0


if __name__ == "__main__":
    sys.exit(main())
