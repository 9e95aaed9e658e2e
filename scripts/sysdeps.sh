#!/usr/bin/env bash
# Installs the system packages emacap needs (PortAudio, libsndfile, a JACK server
# for the audio tests, Qt's runtime libraries). As root it installs them; as
# anybody else it prints the exact command and carries on.
set -u
missing=()
for p in "$@"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
# Debian/Ubuntu ship venv and ensurepip in a separate package.
python3 -c "import ensurepip, venv" 2>/dev/null || missing+=(python3-venv)
[ ${#missing[@]} -eq 0 ] && exit 0
cmd="apt-get install -y --no-install-recommends ${missing[*]}"
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "installing system packages: ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  # jackd2 asks about real-time priority through debconf; answer no.
  echo "jackd2 jackd/tweak_rt_limits boolean false" | debconf-set-selections 2>/dev/null || true
  apt-get update -qq >/dev/null && $cmd >/dev/null || { echo "failed: $cmd" >&2; exit 1; }
else
  echo "emacap needs system packages that are not installed. Run:"
  echo "  sudo apt-get update && sudo $cmd"
fi
