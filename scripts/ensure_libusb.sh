#!/usr/bin/env bash
# Open3D's wheel links libusb-1.0; install Debian's package when missing and we may.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "skd_ros: installing libusb-1.0-0 (needed by Open3D)"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
else
    echo "skd_ros: Open3D needs libusb-1.0-0; run 'sudo apt-get install -y libusb-1.0-0'" >&2
    exit 1
fi
