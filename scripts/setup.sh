#!/usr/bin/env bash
# Set up prowam on a fresh machine: find a Python >= 3.12, make .venv, install the
# project with its pinned requirements (constraints.txt) and the dev extra.
#
#   bash scripts/setup.sh            # creates ./.venv
#   PROWAM_VENV=/path bash scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${PROWAM_VENV:-.venv}"

is_ok() {  # is_ok PYTHON -> true when it runs and is >= 3.12
  "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1
}

find_python() {
  local cand
  for cand in "${PYTHON:-}" python3.12 python3.13 python3.14 python3; do
    [ -n "$cand" ] || continue
    if command -v "$cand" >/dev/null 2>&1 && is_ok "$cand"; then command -v "$cand"; return 0; fi
  done
  # pyenv-installed interpreters that are not on PATH
  local root="${PYENV_ROOT:-$HOME/.pyenv}"
  for cand in $(ls -d "$root"/versions/3.1[2-9]* 2>/dev/null | sort -V); do
    if [ -x "$cand/bin/python" ] && is_ok "$cand/bin/python"; then echo "$cand/bin/python"; return 0; fi
  done
  return 1
}

if ! py="$(find_python)"; then
  echo "setup: no Python >= 3.12 found (looked for \$PYTHON, python3.12, python3.13, python3 on PATH and pyenv versions under ${PYENV_ROOT:-$HOME/.pyenv}); install one or set PYTHON=/path/to/python3.12" >&2
  exit 1
fi
echo "setup: using $py ($("$py" --version 2>&1))"
"$py" -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --upgrade pip
# prowam, then its two LeRobot plugins as distributions of their own (LeRobot's scripts import every
# installed distribution named lerobot_policy_* / lerobot_env_*, so they need no --*.discover_packages_path)
"$venv/bin/python" -m pip install --quiet -c constraints.txt -e ".[dev]" \
  -e plugins/lerobot_policy_prowam -e plugins/lerobot_env_prowam
"$venv/bin/python" -m pip check
echo "setup: done; activate with 'source $venv/bin/activate' or call $venv/bin/prowam"
