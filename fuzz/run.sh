#!/usr/bin/env bash
# Builds every fuzz target and runs each for SECONDS (default 20) from its seed corpus.
# Exits non-zero when a target crashes (the input is left in fuzz/artifacts/<target>/).
# Skips (exit 0, with a message) when the nightly toolchain or cargo-fuzz is missing. The
# random seed is fixed (FUZZ_SEED, default 1) so a CI run is repeatable; set another for a new search.
#
#   bash fuzz/run.sh [SECONDS] [TARGET...]
#
# FUZZ_HEAVY=1 also builds and runs model_metadata and config_file (they pull Candle and the
# runtime crate, a much longer build). FUZZ_SANITIZER=address builds with ASan (default:
# none; the code is safe Rust, the targets check panics and invariants).
set -euo pipefail
cd "$(dirname "$0")"

seconds="${1:-20}"
shift || true

if ! rustup toolchain list 2>/dev/null | grep -q '^nightly'; then
  echo "fuzz/run.sh: skipped: no nightly toolchain (rustup toolchain install nightly)"
  exit 0
fi
if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
  echo "fuzz/run.sh: skipped: cargo-fuzz missing (cargo install cargo-fuzz --locked)"
  exit 0
fi

light=(frame_decoder vehicle_messages mission_server plan_files poses_csv)
heavy=(model_metadata config_file)
features=()
targets=("${light[@]}")
if [ "${FUZZ_HEAVY:-0}" = 1 ]; then
  targets+=("${heavy[@]}")
  features=(--features heavy)
fi
if [ $# -gt 0 ]; then
  targets=("$@")
fi
sanitizer="${FUZZ_SANITIZER:-none}"

cargo +nightly fuzz build -s "$sanitizer" "${features[@]}"

failed=()
for t in "${targets[@]}"; do
  # A scratch corpus: the committed seeds stay as they are.
  work="target/corpus-run/$t"
  mkdir -p "$work" "artifacts/$t"
  echo "== $t: ${seconds}s"
  if ! cargo +nightly fuzz run -s "$sanitizer" "${features[@]}" "$t" "$work" "corpus/$t" -- \
      -max_total_time="$seconds" -seed="${FUZZ_SEED:-1}" -rss_limit_mb=2048 -max_len=8192 -print_final_stats=1 \
      2>&1 | tail -n 25; then
    failed+=("$t")
  fi
done

if [ ${#failed[@]} -gt 0 ]; then
  echo "fuzz/run.sh: crashes in: ${failed[*]} (inputs in fuzz/artifacts/)"
  exit 1
fi
echo "fuzz/run.sh: ${#targets[@]} targets, ${seconds}s each, no crash"
