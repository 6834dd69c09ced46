#!/usr/bin/env bash
# Run the whole test suite inside the h2df environment (source env.sh first).
# pytest's exit status 5 ("no tests collected") is a failure here, not a pass.
set -uo pipefail
cd "$(dirname "$0")/.."
: "${VIRTUAL_ENV:?source env.sh first (make test does)}"
eval "$(python -m h2df_common.dds)"   # DDS on loopback, as env.sh puts it (tests/conftest.py does it again)
python -m pytest "$@"
status=$?
if [ "$status" -eq 5 ]; then
    echo "run_tests: pytest collected no tests; that is a failure" >&2
    exit 1
fi
exit "$status"
