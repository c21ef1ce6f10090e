# Shared bits of the scripts in this folder; source it, don't run it.
#   HCRL_ROOT  repository root          HCRL_VENV  its virtual environment (.venv)
#   HCRL_PY    the venv's python        hcrl_log / hcrl_die  one-line messages on stderr
HCRL_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
HCRL_VENV="$HCRL_ROOT/.venv"
HCRL_PY="$HCRL_VENV/bin/python"

hcrl_log() { printf '%s\n' "$*" >&2; }
hcrl_die() { printf 'ERROR: %s\n' "$*" >&2; exit 1; }
