#!/usr/bin/env bash
# Media tools the live-input tests need (edge-cli/tests/live_input.rs): Debian's ffmpeg (with
# ffprobe). Idempotent: installs only what is missing, with one apt-get update.
set -euo pipefail
if ! command -v ffmpeg >/dev/null; then
  sudo_=""
  [ "$(id -u)" -eq 0 ] || sudo_="sudo"
  $sudo_ apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_ apt-get install -y -qq --no-install-recommends ffmpeg
fi
ffmpeg -hide_banner -version | head -n 1
