#!/usr/bin/env bash
# Builds the browser demo into wasm/web/: the wasm32 release build of pthink-wasm (simd128,
# single-threaded; flags in .cargo/config.toml), its JavaScript bindings from the
# wasm-bindgen-cli whose version Cargo.lock pins (installed with cargo install if missing),
# wasm-opt when it is installed (Debian: binaryen), and the bundled model's int8 files
# (PTHINK_WEB_MODEL=DIR for another model directory). Then serve wasm/web with
# `pthink serve --web wasm/web` or any static file server.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"

rustup target add wasm32-unknown-unknown >/dev/null 2>&1 || rustup target add wasm32-unknown-unknown

want="$(awk '$0 == "name = \"wasm-bindgen\"" { getline; gsub(/version = |"/, ""); print; exit }' Cargo.lock)"
if [ -z "$want" ]; then
  echo "wasm/build.sh: no wasm-bindgen in Cargo.lock" >&2
  exit 1
fi
have="$(wasm-bindgen --version 2>/dev/null | awk '{print $2}' || true)"
if [ "$have" != "$want" ]; then
  echo "==> installing wasm-bindgen-cli $want (the wasm-bindgen of Cargo.lock; found: ${have:-none})"
  # Not --locked: the CLI's own lock file names a webpki-roots release the registry no longer has.
  # No default features: they only add rustls (and aws-lc-sys, a long C build) for the test
  # runner's WebDriver downloads, which the Node and Chromium tests here do not use.
  cargo install wasm-bindgen-cli --version "$want" --no-default-features
fi

echo "==> cargo build -p pthink-wasm --target wasm32-unknown-unknown --release"
cargo build -p pthink-wasm --target wasm32-unknown-unknown --release

pkg=wasm/web/pkg
module=target/wasm32-unknown-unknown/release/pthink_wasm.wasm
raw=$(stat -c %s "$module")
# wasm-opt runs before wasm-bindgen: binaryen releases older than the externref table that
# wasm-bindgen adds (Debian 12 has 108) rewrite that table and break the module at start-up.
if command -v wasm-opt >/dev/null 2>&1; then
  echo "==> wasm-opt -O3 ($(wasm-opt --version))"
  wasm-opt -O3 --enable-simd --enable-bulk-memory --enable-sign-ext \
    --enable-nontrapping-float-to-int --enable-mutable-globals --enable-multivalue \
    --enable-reference-types "$module" -o "${module%.wasm}.opt.wasm"
  module="${module%.wasm}.opt.wasm"
else
  echo "==> wasm-opt not found (Debian: apt install binaryen): keeping the unoptimised module"
fi
rm -rf "$pkg"
wasm-bindgen --target web --no-typescript --out-name pthink_wasm --out-dir "$pkg" "$module"

model="${PTHINK_WEB_MODEL:-models/small}"
mkdir -p wasm/web/model
for f in config.json tokenizer.json prm.int8.safetensors pgvla.int8.safetensors; do
  if [ ! -f "$model/$f" ]; then
    echo "wasm/build.sh: $model/$f is missing (PTHINK_WEB_MODEL must be a model directory with int8 weights)" >&2
    exit 1
  fi
  cp "$model/$f" wasm/web/model/
done

printf '\nbuilt wasm/web: pthink_wasm_bg.wasm %s bytes (cargo build output: %s), model from %s\n' \
  "$(stat -c %s "$pkg/pthink_wasm_bg.wasm")" "$raw" "$model"
echo "serve it: cargo run --release -- serve --web wasm/web   (then open http://127.0.0.1:8080/)"
