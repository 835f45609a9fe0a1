#!/usr/bin/env bash
# Debian packages the tests and LeRobot video inputs need: the `ffmpeg` command-line tool
# (viewbank decodes LeRobot videos through it). Installed with apt when missing (as root, or
# through sudo); a no-op when ffmpeg is already on PATH.
set -euo pipefail
if command -v ffmpeg >/dev/null 2>&1; then
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "setup-system: ffmpeg is missing and this is not a Debian/Ubuntu system: install ffmpeg with your package manager" >&2
  exit 1
fi
sudo=""
[ "$(id -u)" = 0 ] || sudo="sudo"
echo "setup-system: installing the Debian package ffmpeg (apt-get)" >&2
$sudo env DEBIAN_FRONTEND=noninteractive apt-get update -qq
$sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends ffmpeg >/dev/null
command -v ffmpeg >/dev/null
