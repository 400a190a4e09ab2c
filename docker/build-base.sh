#!/usr/bin/env bash
# Build the minimal Debian bookworm base image (python3.11, venv, CA
# certificates, tini) from Debian's archive and import it as
# inkjet-dmpc-base:bookworm. No container registry is used.
#
# Usage: docker/build-base.sh [--force] [--tool mmdebstrap|debootstrap] [--keep-tar]
#   --force      rebuild even if the image already exists
#   --tool T     bootstrap tool (default: mmdebstrap, falling back to debootstrap)
#   --keep-tar   keep build/base/rootfs.tar after the import
#
# The apt sources are taken from the host (/etc/apt/sources.list and
# /etc/apt/sources.list.d/*.{list,sources}, Debian bookworm entries only), so
# the bootstrap uses the same mirror the host reaches. Override them with
# INKJET_APT_SOURCES="deb URI SUITE COMPONENTS|deb ...".
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

force=0 tool="" keep_tar=0
while [ $# -gt 0 ]; do
    case "$1" in
        --force) force=1 ;;
        --tool) tool="${2:?--tool needs a value}"; shift ;;
        --tool=*) tool="${1#--tool=}" ;;
        --keep-tar) keep_tar=1 ;;
        -h|--help) sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) die "unknown argument: $1" ;;
    esac
    shift
done

need docker
PACKAGES="python3,python3-venv,ca-certificates,tini"
BASE_DIR="$BUILD_DIR/base"
mkdir -p "$BASE_DIR"

# --- apt sources -----------------------------------------------------------
if [ -n "${INKJET_APT_SOURCES:-}" ]; then
    tr '|' '\n' <<<"$INKJET_APT_SOURCES" | sed '/^\s*$/d' >"$BASE_DIR/sources.list"
else
    python3 "$DOCKER_DIR/host-apt-sources.py" "$SUITE" >"$BASE_DIR/sources.list" \
        || die "no active Debian $SUITE entry in the host's apt sources; set INKJET_APT_SOURCES"
fi

# --- reuse -------------------------------------------------------------------
# The recipe key covers this script, the tweaks, the package list and the apt sources;
# the image carries it as a label. Security updates alone never trigger a rebuild: use
# --force for that.
recipe=$( { echo "base v1 $SUITE $PACKAGES ${tool:-auto}"; cat "${BASH_SOURCE[0]}" "$DOCKER_DIR/rootfs-tweaks.sh" \
    "$BASE_DIR/sources.list"; } | sha256sum | cut -c1-16)
old_id=$(docker image inspect -f '{{.Id}}' "$BASE_IMAGE" 2>/dev/null || true)
old_recipe=$(docker image inspect -f '{{index .Config.Labels "org.inkjet.recipe"}}' \
    "$BASE_IMAGE" 2>/dev/null || true)
if [ "$force" = 0 ] && [ -n "$old_id" ]; then
    if [ "$old_recipe" = "$recipe" ]; then
        reused "base image $BASE_IMAGE (${old_id:7:12}, recipe $recipe unchanged; --force rebuilds)"
        exit 0
    fi
    log "base image $BASE_IMAGE was built from another recipe (${old_recipe:-none} → $recipe): rebuilding"
fi
[ "$(id -u)" = 0 ] || die "must run as root (mmdebstrap/debootstrap need it here)"

log "apt sources for the image:"
sed '/^\s*$/d; s/^/    /' "$BASE_DIR/sources.list" >&2
mapfile -t SOURCES < <(sed '/^\s*$/d' "$BASE_DIR/sources.list")

# --- tool ------------------------------------------------------------------
apt_install() {
    log "installing $* with apt-get"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "$@" >&2 \
        || { apt-get update -q >&2 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "$@" >&2; }
}
if [ -z "$tool" ]; then
    if command -v mmdebstrap >/dev/null || apt_install mmdebstrap; then
        tool=mmdebstrap
    else
        log "mmdebstrap unavailable, falling back to debootstrap"
        tool=debootstrap
    fi
fi
case "$tool" in
    mmdebstrap|debootstrap) command -v "$tool" >/dev/null || apt_install "$tool" ;;
    *) die "unknown --tool $tool" ;;
esac

TAR="$BASE_DIR/rootfs.tar"
TOOL_LOG="$BUILD_DIR/logs/base-$tool.log"
mkdir -p "$BUILD_DIR/logs"
ROOTFS="$BASE_DIR/rootfs"
cleanup() {
    if [ -d "$ROOTFS" ]; then rm -rf --one-file-system "$ROOTFS"; fi
    if [ "$keep_tar" = 0 ]; then rm -f "$TAR"; fi
}
trap cleanup EXIT
rm -f "$TAR"

# Files that are never needed in a container: docs (but keep copyright),
# man pages, info, translations.
DPKG_EXCLUDES=(
    'path-exclude=/usr/share/doc/*'
    'path-include=/usr/share/doc/*/copyright'
    'path-exclude=/usr/share/man/*'
    'path-exclude=/usr/share/info/*'
    'path-exclude=/usr/share/locale/*'
    'path-include=/usr/share/locale/locale.alias'
    'path-exclude=/usr/share/lintian/*'
)


start=$(date +%s)
if [ "$tool" = mmdebstrap ]; then
    args=(--variant=minbase --include="$PACKAGES" --format=tar)
    # Set up merged /usr with symlinks and install usr-is-merged, so that apt
    # does not pull usrmerge and, with it, the whole of perl (~50 MB).
    if [ -d /usr/share/mmdebstrap/hooks/merged-usr ]; then
        args+=(--hook-dir=/usr/share/mmdebstrap/hooks/merged-usr)
    fi
    for opt in "${DPKG_EXCLUDES[@]}"; do args+=(--dpkgopt="$opt"); done
    args+=(--customize-hook="sh $DOCKER_DIR/rootfs-tweaks.sh \"\$1\"")
    log "running mmdebstrap $SUITE (variant minbase, +$PACKAGES; log $TOOL_LOG)"
    mmdebstrap "${args[@]}" "$SUITE" "$TAR" "${SOURCES[@]}" >"$TOOL_LOG" 2>&1 \
        || { tail -30 "$TOOL_LOG" >&2; die "mmdebstrap failed (last lines above, full log $TOOL_LOG)"; }
else
    rm -rf --one-file-system "$ROOTFS"; mkdir -p "$ROOTFS/etc/dpkg/dpkg.cfg.d"
    printf '%s\n' "${DPKG_EXCLUDES[@]}" >"$ROOTFS/etc/dpkg/dpkg.cfg.d/90inkjet-excludes"
    first_uri=$(awk '{for (i=2;i<=NF;i++) if ($i ~ /:\/\//) {print $i; exit}}' "$BASE_DIR/sources.list")
    log "running debootstrap $SUITE from $first_uri (variant minbase, +$PACKAGES; log $TOOL_LOG)"
    debootstrap --variant=minbase --include="$PACKAGES" "$SUITE" "$ROOTFS" "$first_uri" \
        >"$TOOL_LOG" 2>&1 \
        || { tail -30 "$TOOL_LOG" >&2; die "debootstrap failed (last lines above, full log $TOOL_LOG)"; }
    cp "$BASE_DIR/sources.list" "$ROOTFS/etc/apt/sources.list"
    cp /etc/resolv.conf "$ROOTFS/etc/resolv.conf"
    # Bring in bookworm-updates and bookworm-security, like mmdebstrap does.
    chroot "$ROOTFS" sh -c 'apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get dist-upgrade -y -q && apt-get clean' \
        >>"$TOOL_LOG" 2>&1 || { tail -30 "$TOOL_LOG" >&2; die "apt-get dist-upgrade in the chroot failed"; }
    # debootstrap installs before our dpkg excludes apply: drop those files now.
    find "$ROOTFS/usr/share/doc" -mindepth 1 ! -name copyright ! -type d -delete 2>/dev/null || true
    find "$ROOTFS/usr/share/doc" -mindepth 1 -type d -empty -delete 2>/dev/null || true
    rm -rf "$ROOTFS"/usr/share/man/* "$ROOTFS"/usr/share/info/* "$ROOTFS"/usr/share/lintian/*
    find "$ROOTFS/usr/share/locale" -mindepth 1 -maxdepth 1 ! -name locale.alias -exec rm -rf {} + 2>/dev/null || true
    sh "$DOCKER_DIR/rootfs-tweaks.sh" "$ROOTFS"
    tar --numeric-owner --xattrs -C "$ROOTFS" -cf "$TAR" .
fi
log "root filesystem: $(du -h "$TAR" | cut -f1) tar, in $(( $(date +%s) - start ))s"

docker import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'CMD ["/bin/bash"]' \
    --change "LABEL org.opencontainers.image.title=inkjet-dmpc-base org.opencontainers.image.description=\"Debian $SUITE minbase with python3, python3-venv, ca-certificates, tini\" org.opencontainers.image.created=$(date -u +%Y-%m-%dT%H:%M:%SZ) org.inkjet.bootstrap-tool=$tool org.inkjet.recipe=$recipe" \
    --message "debian $SUITE minbase + $PACKAGES ($tool)" \
    "$TAR" "$BASE_IMAGE" >/dev/null
built "base image $BASE_IMAGE ($(docker image inspect -f '{{.Size}}' "$BASE_IMAGE" | awk '{printf "%.1f MB", $1/1e6}')) with $tool"
new_id=$(docker image inspect -f '{{.Id}}' "$BASE_IMAGE")
if [ -n "$old_id" ] && [ "$old_id" != "$new_id" ]; then
    # The replaced base is now untagged; drop it unless something still uses it.
    docker image rm "$old_id" >/dev/null 2>&1 && log "removed the previous base image ${old_id:7:12}" || true
fi
