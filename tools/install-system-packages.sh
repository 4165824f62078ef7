#!/bin/sh
# System packages the core needs beyond Python wheels, installed from Debian's mirrors.
#   sane-utils    scanimage / sane-find-scanner, and SANE's config files (test.conf for the tests)
#   libsane-dev   libsane1 with its backends (the `test` backend among them) and the headers that
#                 python-sane's sdist compiles against
#   libusb-1.0-0  the library pyusb loads to see USB scanners that SANE has no backend for
# Idempotent: does nothing (and needs neither root nor the network) when all are installed.
# Called first by the Makefile's set-up recipe; run it by hand as root on a new Debian/Ubuntu machine.
set -eu

PACKAGES="sane-utils libsane-dev libusb-1.0-0"

missing=""
for p in $PACKAGES; do
    if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
        missing="$missing $p"
    fi
done
[ -z "$missing" ] && exit 0

if ! command -v apt-get >/dev/null 2>&1; then
    echo "install-system-packages.sh: missing:$missing, and no apt-get here; install SANE" \
         "(with its development headers) and libusb-1.0 with this system's package manager" >&2
    exit 1
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
        echo "install-system-packages.sh: missing:$missing; run as root: apt-get install$missing" >&2
        exit 1
    fi
fi
echo "install-system-packages.sh: installing$missing"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
# shellcheck disable=SC2086  # the list is meant to split into words
$SUDO apt-get install -y -qq --no-install-recommends $missing
