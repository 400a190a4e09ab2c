"""Builds the compiled kernels (``kernels/``, Rust) into the package when it is installed.

``uv sync`` installs ``inkjet-common`` by building it, and this hook runs then: cargo
compiles ``kernels/`` once (a few seconds) into ``inkjet/_kernels``, so no process compiles
anything when it runs. uv rebuilds when the kernels' sources change (``tool.uv.cache-keys``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

from hatchling.builders.hooks.plugin.interface import BuildHookInterface


class KernelsHook(BuildHookInterface):
    PLUGIN_NAME = "custom"

    def initialize(self, version: str, build_data: dict) -> None:
        if self.target_name != "wheel":
            return
        root = Path(self.root)
        built = compile_kernels(root / "kernels")
        name = f"_kernels{sysconfig.get_config_var('EXT_SUFFIX')}"
        placed = root / "src" / "inkjet" / name
        staged = placed.with_name(f".{name}.new")
        shutil.copyfile(built, staged)
        os.replace(staged, placed)  # a new file: processes that loaded the old one keep it
        build_data["pure_python"] = False
        build_data["infer_tag"] = True
        if version != "editable":  # an editable install imports it from src/ as it is
            build_data["force_include"][str(placed)] = f"inkjet/{name}"


def compile_kernels(crate: Path) -> Path:
    """``cargo build --release`` of the crate for this interpreter; the library it made."""
    cargo = shutil.which("cargo") or str(Path.home() / ".cargo" / "bin" / "cargo")
    if not Path(cargo).exists():
        raise RuntimeError(
            "building inkjet's kernels needs Rust's cargo on PATH (Debian: apt-get install "
            "cargo; or rustup)"
        )
    env = dict(os.environ, PYO3_PYTHON=sys.executable)
    print("compiling inkjet's kernels (cargo build --release) …", file=sys.stderr, flush=True)
    subprocess.run(
        [cargo, "build", "--release", "--locked", "--quiet", "--manifest-path",
         str(crate / "Cargo.toml")],
        check=True, env=env,
    )  # fmt: skip
    return crate / "target" / "release" / "libinkjet_kernels.so"
