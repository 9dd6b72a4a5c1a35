# Source from a checkout (or worktree) root: uses the shared .venv of /work/main
# or ./.venv, with this checkout's members first on the path.
_root=$(pwd)
export PYTHONPATH="$_root/eval:$_root/nerfcast:$_root/relight:$_root/datagen:$_root/launch${PYTHONPATH:+:$PYTHONPATH}"
if [ -x "$_root/.venv/bin/python" ]; then export PATH="$_root/.venv/bin:$PATH"; else export PATH="/work/main/.venv/bin:$PATH"; fi
export JAX_PLATFORMS=cpu
