#!/usr/bin/env bash
# The fuzzed parsers at bench size (issue 17 item 7): tests/fuzz_parsers.rs
# with 10 000 cases per property (CI runs the same suite with 500). Prints
# cargo's per-test results and the wall time.
#
#   bash bench/fuzz.sh [CASES]
set -euo pipefail
cd "$(dirname "$0")/.."
cases="${1:-10000}"
start=$(date +%s)
PROPTEST_CASES="$cases" cargo test --release --test fuzz_parsers -- --test-threads 1 2>&1 | tee /dev/stderr | grep -E "^test |test result" >/dev/null
echo "fuzz: $cases cases per property in $(( $(date +%s) - start )) s"
