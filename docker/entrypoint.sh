#!/bin/sh
# Every service starts here (under tini): first the compiled-code cache the image was built
# with goes where numba writes (NUMBA_CACHE_DIR, on the container's writable /tmp; the root
# filesystem is read-only), unless a cache is there already; then the service runs.
set -eu
if [ -n "${NUMBA_CACHE_DIR:-}" ] && [ ! -e "$NUMBA_CACHE_DIR" ] && [ -d /opt/inkjet/numba-cache ]; then
    cp -a /opt/inkjet/numba-cache "$NUMBA_CACHE_DIR"
fi
exec "$@"
