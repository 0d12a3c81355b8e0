#!/usr/bin/env bash
# The report's browser test (tests/test_report.py) opens the page in a real headless
# Chromium through Playwright, which cannot download its own browser here: it uses the
# distribution's /usr/bin/chromium.
set -eu
if [ -x /usr/bin/chromium ]; then
  exit 0
fi
if [ "$(id -u)" = "0" ]; then
  echo "Installing chromium (for the report's browser test)..."
  apt-get update
  apt-get install -y chromium
else
  echo "The report's browser test needs /usr/bin/chromium. Install it with:" >&2
  echo "  sudo apt-get update && sudo apt-get install -y chromium" >&2
  exit 1
fi
