#!/bin/sh
# Container tweaks applied to a freshly bootstrapped Debian tree.
# Usage: rootfs-tweaks.sh ROOT   (called by build-base.sh as a customize hook)
set -eu
root="${1:?usage: rootfs-tweaks.sh ROOT}"
# Never start services from maintainer scripts inside a container.
printf '#!/bin/sh\nexit 101\n' >"$root/usr/sbin/policy-rc.d"
chmod 0755 "$root/usr/sbin/policy-rc.d"
printf 'APT::Install-Recommends "false";\nAPT::Install-Suggests "false";\n' \
    >"$root/etc/apt/apt.conf.d/90inkjet-no-recommends"
printf 'Acquire::Languages "none";\n' >"$root/etc/apt/apt.conf.d/90inkjet-no-languages"
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/var/cache/apt/archives/*.deb
rm -f "$root"/var/log/dpkg.log "$root"/var/log/alternatives.log "$root"/var/log/apt/*.log \
      "$root"/var/log/bootstrap.log "$root"/var/cache/debconf/*-old "$root"/var/lib/dpkg/*-old
# Docker provides these at run time.
: >"$root/etc/resolv.conf"
: >"$root/etc/hostname"
