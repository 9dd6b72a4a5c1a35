"""The relighting's prior (relight.cli --prior) as resumable steps of a job folder.

A reconstruction of the raw views with per-image appearance codes, rendered at the training
views with the reference's code (nerfcast.render_cli --training_views): each view roughly as
under the reference's light, its materials in place, which guides the reference lookup.
launch.sweep's relit jobs and bench/bench_relight_quality.py --prior fit it so; launch.demo's
baseline run doubles as it (the same render flag).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from launch.steps import python_module, run_step

VARIANT = "appearance_embedding"  # the gin_configs/nerfcast variant the prior is fitted with
TRAINING_VIEWS = "train_preds"  # render_cli --training_views' folder: what --prior reads


def fit_prior(folder: Path, train_command: Sequence[str], run_dir: Path, scene: Path,
              env: dict | None = None) -> tuple[bool, Path]:
  """Steps "prior" (train_command, which fits the prior's run into run_dir) and "render_prior"
  (its training views rendered into run_dir/render) of `folder`, each skipped once done.
  -> (whether either step ran now, the folder of the renders)."""
  views = Path(run_dir) / "render" / TRAINING_VIEWS
  ran = run_step(folder, "prior", train_command, env=env)
  ran |= run_step(folder, "render_prior", python_module(
      "nerfcast.render_cli", "--run", run_dir, "--scene", scene, "--out", Path(run_dir) / "render",
      "--turntable_frames", 0, "--training_views"), env=env, outputs=[views])
  return ran, views
