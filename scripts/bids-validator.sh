#!/usr/bin/env bash
# Installs the official BIDS validator (the bids-validator npm package, with every
# dependency at the version in scripts/bids-validator/package-lock.json) into
# ${XDG_CACHE_HOME:-~/.cache}/emacap/bids-validator/VERSION and prints the path of its
# executable on stdout. Returns at once when it is there. Node.js comes from the
# system: Debian's nodejs (and npm, only when there is no npm command: Debian's npm
# conflicts with nodesource's nodejs, which bundles its own).
# emacap.formats.bids_dataset.VALIDATOR_VERSION and package.json must name the same version;
# after changing it, refresh the lock: cd scripts/bids-validator && npm install --package-lock-only
set -eu
VERSION=1.15.0
cd "$(dirname "$0")/.."
dir="${XDG_CACHE_HOME:-$HOME/.cache}/emacap/bids-validator/$VERSION"
exe="$dir/node_modules/.bin/bids-validator"
if [ -x "$exe" ]; then echo "$exe"; exit 0; fi

missing=()
command -v node >/dev/null || missing+=(nodejs)
command -v npm >/dev/null || missing+=(npm)
if [ ${#missing[@]} -gt 0 ]; then
  bash scripts/sysdeps.sh "${missing[@]}" >&2
  if ! command -v node >/dev/null || ! command -v npm >/dev/null; then
    echo "bids-validator needs Node.js and npm (apt-get install ${missing[*]})" >&2
    exit 1
  fi
fi

echo "installing bids-validator $VERSION into $dir (about a minute, once)" >&2
mkdir -p "$(dirname "$dir")"
tmp=$(mktemp -d "$dir.partial.XXXXXX")
trap 'rm -rf "$tmp"' EXIT
# Into a temporary folder first, so an interrupted install never looks complete.
cp scripts/bids-validator/package.json scripts/bids-validator/package-lock.json "$tmp/"
npm ci --prefix "$tmp" --no-audit --no-fund --loglevel=error >&2
"$tmp/node_modules/.bin/bids-validator" --version >/dev/null
rm -rf "$dir"
mv "$tmp" "$dir"
trap - EXIT
echo "$exe"
