#!/usr/bin/env bash
# On every TPU VM worker of a slice (launch.tpu runs it from the shipped checkout):
# a venv with the pinned packages and libtpu, the members installed, and the run
# bucket mounted with gcsfuse so that all workers write one orbax checkpoint folder.
#   bash scripts/tpu_vm_setup.sh BUCKET MOUNT
set -euo pipefail
bucket=$1 mount=$2
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q -c requirements/constraints.txt -r requirements/base.txt -r requirements/tpu.txt
.venv/bin/python -m pip install -q --no-deps --config-settings editable_mode=compat -e eval -e relight -e launch
if ! command -v gcsfuse >/dev/null 2>&1; then
  repo="gcsfuse-$(lsb_release -c -s)"
  echo "deb [signed-by=/usr/share/keyrings/cloud.google.asc] https://packages.cloud.google.com/apt $repo main" \
    | sudo tee /etc/apt/sources.list.d/gcsfuse.list >/dev/null
  curl -fsSL https://packages.cloud.google.com/apt/doc/apt-key.gpg | sudo tee /usr/share/keyrings/cloud.google.asc >/dev/null
  sudo apt-get update -q && sudo apt-get install -y -q gcsfuse
fi
if ! mountpoint -q "$mount"; then
  sudo mkdir -p "$mount" && sudo chown "$(id -u):$(id -g)" "$mount"
  gcsfuse --implicit-dirs "$bucket" "$mount"
fi
