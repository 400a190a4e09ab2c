#!/bin/sh
# Run once while the image is built: compile every kernel the services use into the cache
# the image ships ($1), so that a new container starts warm instead of spending a minute
# or more compiling on its first job (docker/entrypoint.sh hands the cache to each one).
# The default job on a one-worker cluster on loopback inside the build runs every
# service's compiled code; numba keys the cache by the source's hash and by this CPU, so
# on a host with another CPU the services compile for it as before.
set -eu
cache=$1
work=$(mktemp -d)
cd "$work"
export NUMBA_CACHE_DIR="$cache"
inkjet example-job > job.yaml
inkjet cluster up --workers 1 --no-dashboard
trap 'inkjet cluster down; cd /; rm -rf "$work"' EXIT
inkjet submit job.yaml
echo "compiled-code cache: $(find "$cache" -name '*.nbi' | wc -l) kernels, $(du -sh "$cache" | cut -f1)"
