# Source from a checkout (or worktree) root: uses the shared .venv of /work/main
# or ./.venv, with this checkout's members (pyproject.toml's workspace list) first
# on the path.
_root=$(pwd)
if [ -x "$_root/.venv/bin/python" ]; then export PATH="$_root/.venv/bin:$PATH"; else export PATH="/work/main/.venv/bin:$PATH"; fi
_members=$(python3 "$_root/scripts/members.py" "$_root") || return 1
export PYTHONPATH="$_members${PYTHONPATH:+:$PYTHONPATH}"
unset _members
export JAX_PLATFORMS=cpu
