#!/usr/bin/env bash
# Open3D's Linux wheel links libusb-1.0, which minimal images lack.
set -eu
if ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so\.0'; then
  exit 0
fi
if [ "$(id -u)" = "0" ]; then
  echo "Installing libusb-1.0 (needed by Open3D)..."
  apt-get update
  apt-get install -y libusb-1.0-0
else
  echo "Open3D needs the system library libusb-1.0. Install it with:" >&2
  echo "  sudo apt-get update && sudo apt-get install -y libusb-1.0-0" >&2
  exit 1
fi
