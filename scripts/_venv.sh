# Sourced by scripts/test and scripts/run: create or reuse .venv and install
# the project from pyproject.toml with the extra named in $1. Reinstalls only
# when pyproject.toml changes.
set -euo pipefail
_extra="${1:-}"
_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
_venv="${SWARMLOC_VENV:-$_root/.venv}"

_find_python() {
    for cand in "${PYTHON:-}" python3.11 python3.12 python3.13 python3; do
        [ -n "$cand" ] || continue
        if command -v "$cand" >/dev/null 2>&1 &&
            "$cand" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' 2>/dev/null; then
            echo "$cand"
            return 0
        fi
    done
    echo "swarmloc: needs Python >= 3.11 (set PYTHON=/path/to/python3.11)" >&2
    return 1
}

if [ ! -x "$_venv/bin/python" ]; then
    _py="$(_find_python)"
    echo "swarmloc: creating virtual environment $_venv with $_py" >&2
    "$_py" -m venv "$_venv"
fi
_stamp="$_venv/.swarmloc-install-${_extra:-base}"
_want="$(cat "$_root/pyproject.toml" | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$_stamp" 2>/dev/null || true)" != "$_want" ]; then
    echo "swarmloc: installing the project${_extra:+ with extra [$_extra]} into $_venv" >&2
    "$_venv/bin/python" -m pip install --quiet --upgrade pip >&2
    "$_venv/bin/python" -m pip install --quiet -e "$_root${_extra:+[$_extra]}" >&2
    echo "$_want" > "$_stamp"
fi
# Rerun collects usage data unless told not to; this writes its config file.
if [ -x "$_venv/bin/rerun" ] && ! grep -qs '"analytics_enabled":false' "${HOME}/.config/rerun/analytics.json"; then
    "$_venv/bin/rerun" analytics disable >/dev/null 2>&1 || true
fi
export PATH="$_venv/bin:$PATH"
