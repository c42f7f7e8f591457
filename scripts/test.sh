#!/usr/bin/env bash
# The project's test command (README): formatting, lints, the test suites, the benches in
# test mode (each runs once, no timing), and the wasm32 build of the crates that must run in a
# browser. Installs the rustup pieces it needs; safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

rustup component add rustfmt clippy >/dev/null 2>&1 || true
rustup target add wasm32-unknown-unknown >/dev/null

step() { printf '\n==> %s\n' "$*"; }

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo clippy (all targets, -D warnings)"
cargo clippy --workspace --all-targets --all-features -- -D warnings

step "cargo test --release"
cargo test --workspace --all-features --release

step "benches in test mode"
cargo test --workspace --all-features --release --benches

step "wasm32 build of pthink-sim and pthink-runtime (simd128; flags in .cargo/config.toml)"
cargo build -p pthink-sim -p pthink-runtime --target wasm32-unknown-unknown --release

printf '\nall checks passed\n'
