#!/usr/bin/env bash
# Every test of the project: the Rust workspace (unit, integration, doc tests) in release mode,
# then the real-client Python tests (pymavlink, ...) against that same release binary.
# Creates the Python virtual environment in .venv on first use.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== cargo test --release --workspace"
cargo test --release --workspace

# `cargo test` built target/release/blimp for the CLI tests; build it only if it is missing.
if [ ! -x target/release/blimp ]; then
  echo "== cargo build --release --bin blimp"
  cargo build --release --bin blimp
fi

echo "== Python real-client tests"
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt
BLIMP_BIN="$PWD/target/release/blimp" .venv/bin/python -m pytest tests/python -q -p no:cacheprovider
