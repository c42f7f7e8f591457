#!/usr/bin/env bash
# Installs what the tests need beyond cargo, only what is missing (safe to run again):
#   - rustup: rustfmt, clippy, the wasm32-unknown-unknown target;
#   - Debian packages (as root, with apt-get): chromium (the headless browser test), binaryen
#     (wasm-opt), nodejs + npm, nginx (the replica test; NGINX=/path/to/nginx for another),
#     python3-venv (schemathesis, from pip, in its own environment under target/).
#     Elsewhere install them yourself, or point CHROMIUM at a Chromium/Chrome binary;
#   - playwright-core from npm (wasm/package-lock.json; it drives that Chromium, downloads
#     no browser);
#   - wasm-bindgen-cli at the version Cargo.lock pins is installed by wasm/build.sh.
set -euo pipefail
cd "$(dirname "$0")/.."

rustup component add rustfmt clippy >/dev/null 2>&1 || true
rustup target add wasm32-unknown-unknown >/dev/null

pkgs=()
if [ -z "${CHROMIUM:-}" ] && ! command -v chromium >/dev/null 2>&1; then pkgs+=(chromium); fi
command -v wasm-opt >/dev/null 2>&1 || pkgs+=(binaryen)
[ -n "${NGINX:-}" ] || command -v nginx >/dev/null 2>&1 || [ -x /usr/sbin/nginx ] || pkgs+=(nginx)
command -v node >/dev/null 2>&1 || pkgs+=(nodejs)
command -v npm >/dev/null 2>&1 || pkgs+=(npm)
# The schemathesis run (server/tests/schemathesis/run.sh) makes a virtual environment.
python3 -c 'import venv, ensurepip' >/dev/null 2>&1 || pkgs+=(python3-venv)
if [ ${#pkgs[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "==> apt-get install ${pkgs[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${pkgs[@]}" >/dev/null
    # Debian's package may start its default site; the tests run their own nginx.
    if [[ " ${pkgs[*]} " == *" nginx "* ]]; then /usr/sbin/nginx -s quit 2>/dev/null || true; fi
  else
    echo "scripts/setup.sh: please install ${pkgs[*]} (Debian/Ubuntu: sudo apt-get install ${pkgs[*]}), or set CHROMIUM=/path/to/chromium" >&2
    exit 1
  fi
fi

if [ ! -f wasm/node_modules/playwright-core/package.json ]; then
  echo "==> npm ci (wasm/: playwright-core)"
  (cd wasm && npm ci --no-audit --no-fund --loglevel=error)
fi
