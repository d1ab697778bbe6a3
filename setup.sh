#!/usr/bin/env bash
# Idempotent bootstrap: a virtual environment in .venv with youla_mjx installed editable (extras viz, test),
# every package at the exact version of requirements.lock (the set the test suite passed with; pyproject.toml
# keeps the ranges). Needs only Python >= 3.11 (set PYTHON=/path/to/python3.x to pick one). The install is
# redone only when pyproject.toml or requirements.lock changed since the last one (their hash is kept in
# .venv), so a second run takes about a second.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"

VENV=.venv
STAMP=$VENV/.youla_mjx-install.sha256
PIP_STAMP=$VENV/.youla_mjx-pip-upgraded
PY=${PYTHON:-python3}
VERSION_CHECK='import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)'

if [[ ! -x $VENV/bin/python ]]; then
  if ! command -v "$PY" >/dev/null 2>&1; then
    echo "setup.sh: '$PY' not found; install Python >= 3.11 or set PYTHON=/path/to/python3.11+" >&2
    exit 1
  fi
  if ! "$PY" -c "$VERSION_CHECK"; then
    echo "setup.sh: need Python >= 3.11, but '$PY' is $("$PY" -V 2>&1); set PYTHON=/path/to/python3.11+" >&2
    exit 1
  fi
  echo "setup.sh: creating $VENV with $("$PY" -V 2>&1)" >&2
  "$PY" -m venv "$VENV"
elif ! "$VENV/bin/python" -c "$VERSION_CHECK"; then
  echo "setup.sh: $VENV has $("$VENV/bin/python" -V 2>&1), need >= 3.11; remove $VENV and run again" >&2
  exit 1
fi

LOG=$VENV/setup.log
pip_install() {  # pip's output goes to $LOG and is shown only when the install fails
  if ! "$VENV/bin/python" -m pip install --disable-pip-version-check "$@" >"$LOG" 2>&1; then
    cat "$LOG" >&2
    echo "setup.sh: 'pip install $*' failed (log above, also in $LOG)" >&2
    exit 1
  fi
}

if [[ ! -f $PIP_STAMP ]]; then
  pip_install --upgrade pip
  touch "$PIP_STAMP"
fi

HASH=$("$VENV/bin/python" -c 'import hashlib, sys; print(hashlib.sha256(b"".join(open(f, "rb").read() for f in sys.argv[1:])).hexdigest())' pyproject.toml requirements.lock)
if [[ ! -f $STAMP || $(<"$STAMP") != "$HASH" ]]; then
  echo "setup.sh: installing youla_mjx[viz,test] into $VENV at the versions of requirements.lock (new or changed)" >&2
  pip_install -c requirements.lock -e '.[viz,test]'
  echo "$HASH" >"$STAMP"
fi
