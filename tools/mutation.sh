#!/usr/bin/env bash
# Mutation testing of the core modules (mutmut, unit tests only), one module at a time, at low
# priority: tools/mutation.sh [MODULE ...] [--sample N] [--seed S] [--jobs J] [--out DIR].
# See tools/mutation.py for what it does and what it writes (runs/mutation/ by default).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
exec nice -n 19 python "$here/mutation.py" "$@"
