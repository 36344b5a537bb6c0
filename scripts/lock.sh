#!/usr/bin/env bash
# Regenerates requirements.lock: the exact versions of a server install (`tubewatch[server]`),
# resolved in a fresh virtualenv from this checkout's pyproject.toml, for the Dockerfile and the
# wheel-install test. Run it after changing a dependency, and commit the result.
# Usage: scripts/lock.sh   (Python 3.11, the Dockerfile's)
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3.11 -m venv "$tmp/venv"
"$tmp/venv/bin/pip" install -q --upgrade pip >/dev/null
"$tmp/venv/bin/pip" install -q ".[server]"
{
  echo "# The server's dependencies, pinned (tubewatch[server] on Python 3.11, Linux x86_64)."
  echo "# Regenerate with scripts/lock.sh after changing pyproject.toml; the Dockerfile installs these."
  "$tmp/venv/bin/pip" freeze --exclude tubewatch
} > requirements.lock
echo "lock: wrote requirements.lock ($(grep -vc '^#' requirements.lock) packages)"
