#!/usr/bin/env bash
# Offline, idempotent setup of what the GigE camera driver needs (Debian registry only):
#   - libaravis-0.8 and its pkg-config file (apt: libaravis-dev, plus libusb-1.0-0-dev, which the
#     .pc file needs and libaravis-dev does not pull in), when `pkg-config --exists aravis-0.8` fails;
#   - the fake GigE Vision camera `arv-fake-gv-camera-0.8` for the tests, extracted from the
#     aravis-tools package into .tools/aravis/ (apt-get download + dpkg-deb -x: the package itself
#     depends on GTK and GStreamer, the binary needs only libaravis and glib).
# Prints the fake camera's path. Re-running does nothing when both are in place.
set -euo pipefail
cd "$(dirname "$0")/.."

DEST=.tools/aravis
FAKE="$DEST/usr/bin/arv-fake-gv-camera-0.8"

as_root() {
  if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi
}

if ! pkg-config --exists aravis-0.8 2>/dev/null; then
  echo "aravis: installing libaravis-dev libusb-1.0-0-dev" >&2
  if ! as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q libaravis-dev libusb-1.0-0-dev >&2; then
    as_root apt-get update -q >&2
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q libaravis-dev libusb-1.0-0-dev >&2
  fi
  pkg-config --exists aravis-0.8 || { echo "aravis: aravis-0.8.pc still missing" >&2; exit 1; }
fi

if [ ! -x "$FAKE" ]; then
  echo "aravis: extracting arv-fake-gv-camera-0.8 from aravis-tools into $DEST" >&2
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  # apt-get download writes into the current directory, as the _apt user when it can.
  chmod 777 "$tmp"
  if ! (cd "$tmp" && apt-get download -q aravis-tools >&2); then
    as_root apt-get update -q >&2
    (cd "$tmp" && apt-get download -q aravis-tools >&2)
  fi
  mkdir -p "$tmp/x"
  dpkg-deb -x "$tmp"/aravis-tools_*.deb "$tmp/x"
  mkdir -p "$DEST/usr/bin"
  cp "$tmp/x/usr/bin/arv-fake-gv-camera-0.8" "$FAKE"
  chmod +x "$FAKE"
fi

"$FAKE" --help >/dev/null 2>&1 || { echo "aravis: $FAKE does not run" >&2; exit 1; }
echo "$(pwd)/$FAKE"
