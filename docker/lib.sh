# Shared helpers for the container image scripts. Source it; do not run it.
# shellcheck shell=bash

set -euo pipefail

DOCKER_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO_ROOT="$(cd "$DOCKER_DIR/.." && pwd)"
BUILD_DIR="${INKJET_BUILD_DIR:-$REPO_ROOT/build}"
WHEELHOUSE="$BUILD_DIR/wheelhouse"
STAMP_DIR="$BUILD_DIR/stamps"

BASE_IMAGE="${INKJET_BASE_IMAGE:-inkjet-dmpc-base:bookworm}"
APP_IMAGE="${INKJET_IMAGE:-inkjet-dmpc:latest}"
SUITE=bookworm

# Target interpreter of the image: Debian bookworm's python3.11, glibc 2.36.
TARGET_PY_VERSION=3.11
TARGET_ABI=cp311
TARGET_PLATFORM=manylinux_2_36_x86_64
# pip does not expand a custom --platform to the older manylinux tags that the
# same glibc also runs, so list them all: manylinux_2_36 .. 2_5 and the legacy
# aliases manylinux2014 (2_17), manylinux2010 (2_12), manylinux1 (2_5).
TARGET_PLATFORMS=()
for _minor in $(seq 36 -1 5); do TARGET_PLATFORMS+=("manylinux_2_${_minor}_x86_64"); done
TARGET_PLATFORMS+=(manylinux2014_x86_64 manylinux2010_x86_64 manylinux1_x86_64)
unset _minor

log()  { printf '[%s] %s\n' "$(basename "$0" .sh)" "$*" >&2; }
die()  { log "ERROR: $*"; exit 1; }
reused() { printf '[%s] REUSED: %s\n' "$(basename "$0" .sh)" "$*" >&2; }
built()  { printf '[%s] BUILT: %s\n' "$(basename "$0" .sh)" "$*" >&2; }

need() {
    command -v "$1" >/dev/null 2>&1 || die "'$1' not found${2:+ ($2)}"
}

# A build step's options: --force sets force=1 (rebuild even if up to date); --help prints
# the script's header comment.
parse_force_option() {
    force=0
    while [ $# -gt 0 ]; do
        case "$1" in
            --force) force=1 ;;
            -h|--help) sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
            *) die "unknown argument: $1" ;;
        esac
        shift
    done
}

image_exists() { docker image inspect "$1" >/dev/null 2>&1; }

sha256_of() { sha256sum "$@" | awk '{print $1}'; }
