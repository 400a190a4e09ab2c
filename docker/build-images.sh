#!/usr/bin/env bash
# Build everything the compose project runs, from nothing, reusing what is up to date:
#   1. docker/build-base.sh       Debian bookworm minbase (mmdebstrap → docker import)
#   2. docker/build-wheelhouse.sh every wheel the image installs, downloaded on the host
#   3. docker/build-app.sh        inkjet-dmpc:latest FROM the base, pip --no-index
# Each step prints BUILT or REUSED and why; a summary with the time of each step follows.
#
# Usage: docker/build-images.sh [--force]   (--force rebuilds all three)
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

args=()
while [ $# -gt 0 ]; do
    case "$1" in
        --force) args+=(--force) ;;
        -h|--help) sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) die "unknown argument: $1" ;;
    esac
    shift
done
need docker
docker info >/dev/null 2>&1 || die "the Docker engine does not answer (is dockerd running?)"

summary=()
total_start=$(date +%s)
for step in base wheelhouse app; do
    start=$(date +%s)
    out="$BUILD_DIR/logs/$step.status"
    mkdir -p "$BUILD_DIR/logs"
    bash "$DOCKER_DIR/build-$step.sh" ${args[@]+"${args[@]}"} 2>&1 | tee "$out" >&2
    status=$(grep -oE 'REUSED|BUILT' "$out" | sort -u | paste -sd+ - || true)
    summary+=("$(printf '%-11s %-13s %4ss' "$step" "${status:-done}" "$(( $(date +%s) - start ))")")
done
log "summary (total $(( $(date +%s) - total_start ))s):"
for line in "${summary[@]}"; do log "    $line"; done
log "images: $(docker image inspect -f '{{index .RepoTags 0}} {{.Size}}' "$BASE_IMAGE" "$APP_IMAGE" \
    | awk '{printf "%s%s (%.0f MB)", sep, $1, $2/1e6; sep=", "}')"
