#!/usr/bin/env bash
# Build the application image inkjet-dmpc:latest (every service and the CLI, one image)
# FROM the imported base image, installing build/wheelhouse/ with pip --no-index: the
# build needs no network.
#
# Usage: docker/build-app.sh [--force]
#   --force   run `docker build --no-cache` even if the image is up to date
#
# The image carries a label org.inkjet.key: the hash of the base image id, the
# Dockerfile, its scripts and the wheelhouse manifest. While it matches, the build is
# skipped (REUSED); otherwise `docker build` runs and its layer cache keeps whatever did
# not change (the third-party venv while uv.lock is unchanged).
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

parse_force_option "$@"

need docker
image_exists "$BASE_IMAGE" || die "base image $BASE_IMAGE is missing: run docker/build-base.sh"
[ -f "$WHEELHOUSE/manifest.sha256" ] && [ -f "$WHEELHOUSE/deps/requirements.txt" ] \
    || die "no wheelhouse in $WHEELHOUSE: run docker/build-wheelhouse.sh"

base_id=$(docker image inspect -f '{{.Id}}' "$BASE_IMAGE")
key=$( { echo "app v2 $base_id"; cat "$DOCKER_DIR/Dockerfile" "$DOCKER_DIR/healthcheck.py" \
    "$WHEELHOUSE/manifest.sha256" "$WHEELHOUSE/deps/requirements.txt"; } | sha256sum | cut -c1-16)
old_id=$(docker image inspect -f '{{.Id}}' "$APP_IMAGE" 2>/dev/null || true)
old_key=$(docker image inspect -f '{{index .Config.Labels "org.inkjet.key"}}' "$APP_IMAGE" \
    2>/dev/null || true)
if [ "$force" = 0 ] && [ -n "$old_id" ] && [ "$old_key" = "$key" ]; then
    reused "app image $APP_IMAGE (${old_id:7:12}; base, Dockerfile and wheelhouse unchanged, key $key)"
    exit 0
fi
if [ -n "$old_id" ]; then
    log "app image $APP_IMAGE is out of date (key ${old_key:-none} → $key): building"
fi

# A small build context of its own: hard links to the wheelhouse, not the whole repository.
CONTEXT="$BUILD_DIR/context"
rm -rf "$CONTEXT"; mkdir -p "$CONTEXT" "$BUILD_DIR/logs"
cp -al "$WHEELHOUSE/deps" "$CONTEXT/deps" 2>/dev/null || cp -a "$WHEELHOUSE/deps" "$CONTEXT/deps"
cp -al "$WHEELHOUSE/local" "$CONTEXT/local" 2>/dev/null || cp -a "$WHEELHOUSE/local" "$CONTEXT/local"
install -m 0755 "$DOCKER_DIR/healthcheck.py" "$CONTEXT/healthcheck.py"

# Without the buildx plugin the docker CLI falls back to the classic builder; say so
# explicitly rather than let it print a deprecation notice. The Dockerfile suits both.
if [ -z "${DOCKER_BUILDKIT:-}" ] && ! docker buildx version >/dev/null 2>&1; then
    export DOCKER_BUILDKIT=0
fi
build_args=(--build-arg "BASE_IMAGE=$BASE_IMAGE" --build-arg "INKJET_KEY=$key")
[ "$force" = 1 ] && build_args+=(--no-cache)
LOG="$BUILD_DIR/logs/app-build.log"
start=$(date +%s)
log "docker build $APP_IMAGE FROM $BASE_IMAGE (context $(du -sh "$CONTEXT" | cut -f1), log $LOG)"
if ! docker build "${build_args[@]}" -f "$DOCKER_DIR/Dockerfile" -t "$APP_IMAGE" "$CONTEXT" \
        >"$LOG" 2>&1; then
    tail -40 "$LOG" >&2
    die "docker build failed (last lines above, full log in $LOG)"
fi
rm -rf "$CONTEXT"
steps=$(grep -cE '^Step [0-9]+/' "$LOG" || true)
cached=$(grep -cE 'Using cache|CACHED' "$LOG" || true)
new_id=$(docker image inspect -f '{{.Id}}' "$APP_IMAGE")
size=$(docker image inspect -f '{{.Size}}' "$APP_IMAGE" | awk '{printf "%.0f MB", $1/1e6}')
built "app image $APP_IMAGE (${new_id:7:12}, $size) in $(( $(date +%s) - start ))s; $cached of $steps steps from the layer cache"
if [ -n "$old_id" ] && [ "$old_id" != "$new_id" ]; then
    docker image rm "$old_id" >/dev/null 2>&1 && log "removed the previous app image ${old_id:7:12}" || true
fi
