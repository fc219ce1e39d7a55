#!/usr/bin/env bash
# The browser the viewer tests open pages in (edge-cli/tests/view_browser.rs): Debian's chromium,
# headless with software WebGL (SwiftShader, shipped in the package). Idempotent: installs only
# when `chromium` is missing. The tests find it on PATH, or at $IVGGT_CHROMIUM.
set -euo pipefail
if [ -n "${IVGGT_CHROMIUM:-}" ] && [ -x "$IVGGT_CHROMIUM" ]; then exit 0; fi
if ! command -v chromium >/dev/null; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core >/dev/null
fi
chromium --version
