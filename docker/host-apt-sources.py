#!/usr/bin/env python3
"""Print the host's active Debian apt sources for one suite family, one-line style.

Reads /etc/apt/sources.list, /etc/apt/sources.list.d/*.list (one-line format)
and /etc/apt/sources.list.d/*.sources (deb822). Files with any other name
(for example "*.disabled") are ignored, as apt ignores them. Only "deb" entries
whose suite is SUITE or SUITE-<something> (bookworm, bookworm-updates,
bookworm-security, ...) are kept, so third-party repositories of the host are
not copied into the image. Output lines look like

    deb [signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] URI SUITE main

Usage: host-apt-sources.py SUITE [APT_ETC_DIR]
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

KEEP_COMPONENTS = {"main", "contrib", "non-free", "non-free-firmware"}


def suite_matches(suite: str, family: str) -> bool:
    return suite == family or suite.startswith(family + "-") or suite.startswith(family + "/")


def parse_one_line(text: str):
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.match(r"^(deb|deb-src)\s+(?:\[([^\]]*)\]\s+)?(\S+)\s+(\S+)\s*(.*)$", line)
        if not m:
            continue
        typ, opts, uri, suite, comps = m.groups()
        options = {}
        for opt in (opts or "").split():
            if "=" in opt:
                k, v = opt.split("=", 1)
                options[k.lower()] = v
        yield typ, uri, suite, comps.split(), options


def parse_deb822(text: str):
    # Stanzas are separated by blank lines; comment lines start with '#'.
    for stanza in re.split(r"\n\s*\n", text):
        fields: dict[str, str] = {}
        key = None
        for raw in stanza.splitlines():
            if raw.startswith("#"):
                continue
            if raw[:1] in (" ", "\t") and key:
                fields[key] += "\n" + raw.strip()
                continue
            if ":" in raw:
                key, val = raw.split(":", 1)
                key = key.strip().lower()
                fields[key] = val.strip()
        if not fields or fields.get("enabled", "yes").lower() == "no":
            continue
        options = {}
        if "signed-by" in fields and not fields["signed-by"].startswith("-----"):
            # Only a keyring path can be carried over; an inline key cannot.
            options["signed-by"] = fields["signed-by"].split()[0]
        for typ in fields.get("types", "").split():
            for uri in fields.get("uris", "").split():
                for suite in fields.get("suites", "").split():
                    yield typ, uri, suite, fields.get("components", "").split(), options


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    family = sys.argv[1]
    etc = Path(sys.argv[2] if len(sys.argv) > 2 else "/etc/apt")
    entries = []
    main_list = etc / "sources.list"
    if main_list.is_file():
        entries += parse_one_line(main_list.read_text())
    d = etc / "sources.list.d"
    if d.is_dir():
        for f in sorted(d.iterdir()):
            if f.suffix == ".list":
                entries += parse_one_line(f.read_text())
            elif f.suffix == ".sources":
                entries += parse_deb822(f.read_text())
    seen = set()
    for typ, uri, suite, comps, options in entries:
        if typ != "deb" or not suite_matches(suite, family):
            continue
        comps = [c for c in comps if c in KEEP_COMPONENTS] or ["main"]
        opt = f"[signed-by={options['signed-by']}] " if "signed-by" in options else ""
        line = f"deb {opt}{uri} {suite} {' '.join(comps)}"
        if line not in seen:
            seen.add(line)
            print(line)
    return 0 if seen else 1


if __name__ == "__main__":
    sys.exit(main())
