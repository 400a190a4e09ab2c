#!/usr/bin/env bash
# Fill build/wheelhouse/ with every wheel the image installs, on the host, so
# that the image build itself needs no network:
#   deps/requirements.txt  locked third-party requirements, with hashes (uv export)
#   deps/*.whl             their wheels for CPython 3.11, manylinux x86_64 (pip download)
#   local/*.whl            wheels of the workspace packages (uv build --all-packages)
#
# Usage: docker/build-wheelhouse.sh [--force]
#
# deps/ is reused while uv.lock (and the target tags) are unchanged; local/ is
# reused while the sources of the workspace members are unchanged. The keys
# are kept in build/stamps/.
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

PIP_SPEC="${INKJET_PIP_SPEC:-pip==26.3}"   # pip used on the host for downloading

parse_force_option "$@"

need uv "https://docs.astral.sh/uv/"
cd "$REPO_ROOT"
[ -f uv.lock ] || die "uv.lock not found in $REPO_ROOT"
mkdir -p "$WHEELHOUSE" "$STAMP_DIR"

# --- third-party wheels ------------------------------------------------------
deps_key=$( { echo "wheelhouse-deps v1 $TARGET_ABI $TARGET_PLATFORM $PIP_SPEC"; cat uv.lock; } | sha256sum | cut -c1-16)
deps_stamp="$STAMP_DIR/wheelhouse-deps.key"
if [ "$force" = 0 ] && [ -f "$deps_stamp" ] && [ "$(cat "$deps_stamp")" = "$deps_key" ] \
    && [ -f "$WHEELHOUSE/deps/requirements.txt" ]; then
    reused "third-party wheelhouse ($(ls "$WHEELHOUSE"/deps/*.whl | wc -l) wheels, $(du -sh "$WHEELHOUSE/deps" | cut -f1); uv.lock unchanged, key $deps_key)"
else
    staging="$WHEELHOUSE/deps.new"
    rm -rf "$staging"; mkdir -p "$staging"
    trap 'rm -rf "$staging"' EXIT
    log "exporting locked requirements from uv.lock"
    uv export --frozen --no-dev --no-emit-workspace --all-packages --no-header \
        --format requirements-txt -o "$staging/requirements.txt" >/dev/null
    platform_args=(); for p in "${TARGET_PLATFORMS[@]}"; do platform_args+=(--platform "$p"); done
    log "downloading the wheels of $(grep -c '^[a-zA-Z]' "$staging/requirements.txt") locked requirements for $TARGET_ABI/$TARGET_PLATFORM (those whose markers exclude Linux/CPython $TARGET_PY_VERSION are skipped)"
    # Markers (python_full_version, sys_platform) are evaluated by the
    # downloading interpreter, so it must be CPython $TARGET_PY_VERSION on Linux,
    # like the image. --no-deps: the export already is the full locked set.
    uvx --quiet --python "$TARGET_PY_VERSION" --from "$PIP_SPEC" pip download \
        --disable-pip-version-check --no-input --progress-bar off \
        --only-binary=:all: --no-deps --require-hashes \
        --implementation cp --python-version "$TARGET_PY_VERSION" --abi "$TARGET_ABI" \
        "${platform_args[@]}" \
        -r "$staging/requirements.txt" -d "$staging" >"$staging/pip.log" 2>&1 \
        || { tail -30 "$staging/pip.log" >&2; die "pip download failed (full log above)"; }
    rm -f "$staging/pip.log"
    rm -rf "$WHEELHOUSE/deps"; mv "$staging" "$WHEELHOUSE/deps"; trap - EXIT
    echo "$deps_key" >"$deps_stamp"
    built "third-party wheelhouse ($(ls "$WHEELHOUSE"/deps/*.whl | wc -l) wheels, $(du -sh "$WHEELHOUSE/deps" | cut -f1), key $deps_key)"
fi

# --- workspace wheels ----------------------------------------------------------
# Members come from [tool.uv.workspace] members = ["common", "services/*"].
members=(common services/*/)
local_key=$(
    { echo "wheelhouse-local v1"; cat pyproject.toml;
      find "${members[@]}" -type f \
          ! -path '*/__pycache__/*' ! -name '*.pyc' ! -path '*/.venv/*' \
          ! -path '*/dist/*' ! -path '*/build/*' ! -path '*.egg-info/*' \
          ! -path '*/kernels/target/*' ! -name '*.so' -print0 \
          | LC_ALL=C sort -z | xargs -0 sha256sum; } | sha256sum | cut -c1-16)
local_stamp="$STAMP_DIR/wheelhouse-local.key"
if [ "$force" = 0 ] && [ -f "$local_stamp" ] && [ "$(cat "$local_stamp")" = "$local_key" ] \
    && compgen -G "$WHEELHOUSE/local/*.whl" >/dev/null; then
    reused "workspace wheels ($(cd "$WHEELHOUSE/local" && echo *.whl); sources unchanged, key $local_key)"
else
    staging="$WHEELHOUSE/local.new"
    rm -rf "$staging"; mkdir -p "$staging"
    trap 'rm -rf "$staging"' EXIT
    log "building workspace wheels (uv build --all-packages --wheel)"
    # hatchling writes reproducible wheels (fixed timestamps), so unchanged
    # sources give byte-identical wheels and the image layer cache still hits.
    uv build --quiet --all-packages --wheel --no-create-gitignore -o "$staging" >&2
    rm -rf "$WHEELHOUSE/local"; mv "$staging" "$WHEELHOUSE/local"; trap - EXIT
    echo "$local_key" >"$local_stamp"
    built "workspace wheels ($(cd "$WHEELHOUSE/local" && echo *.whl), key $local_key)"
fi

( cd "$WHEELHOUSE" && sha256sum deps/*.whl local/*.whl >manifest.sha256 )
