#!/usr/bin/env bash
# The project's test command (README): formatting, lints, the test suites, the replica test
# behind nginx, schemathesis against a live server, the benches in test mode (each runs once,
# no timing), the wasm build, its bindings under Node and the browser demo in headless
# Chromium. Installs what it needs first (scripts/setup.sh); safe to run again. Default features
# only: `cuda` and `metal` need a GPU toolkit that CI does not have.
set -euo pipefail
cd "$(dirname "$0")/.."

# candle 0.11 reads /proc/cpuinfo at every f32 matmul unless RAYON_NUM_THREADS is set (the
# `pthink` binary sets it itself; the test binaries call the libraries directly): as many as
# candle would pick, one a core.
export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-$(nproc)}"

# Each step prints the seconds since the start, so a slow CI run shows where its time went.
step() { printf '\n==> %s (at %d s)\n' "$*" "$SECONDS"; }

step "setup (scripts/setup.sh)"
bash scripts/setup.sh

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo clippy (all targets, -D warnings)"
cargo clippy --workspace --all-targets -- -D warnings
# wasm/tests/node.rs only exists on wasm32.
cargo clippy -p pthink-wasm --target wasm32-unknown-unknown --all-targets --release -- -D warnings

step "cargo test --release"
cargo test --workspace --release

step "two replicas behind nginx (tests/replicas.rs, deploy/nginx.conf)"
# --workspace, as above: `-p pthink` would resolve other features and rebuild much of the tree.
cargo test --workspace --release --test replicas -- --ignored

step "schemathesis against a live server (server/tests/schemathesis/run.sh, about 2 minutes)"
bash server/tests/schemathesis/run.sh

step "benches in test mode"
cargo test --workspace --release --benches

step "wasm build of the browser demo (wasm/build.sh: simd128, wasm-bindgen, wasm-opt)"
bash wasm/build.sh

step "wasm bindings under Node (wasm-bindgen-test)"
CARGO_TARGET_WASM32_UNKNOWN_UNKNOWN_RUNNER=wasm-bindgen-test-runner \
  cargo test -p pthink-wasm --target wasm32-unknown-unknown --release --test node

# `pthink serve --web` from target/release/pthink, which the cargo test step above built
# (a separate `cargo build -p pthink` would resolve other features and rebuild the tree).
step "the browser demo in headless Chromium (wasm/tests/browser.mjs)"
node wasm/tests/browser.mjs

printf '\nall checks passed in %d s\n' "$SECONDS"
