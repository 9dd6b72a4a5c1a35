"""The main job on the built-in scene: datagen -> relight -> nerfcast -> eval.

  python -m launch.demo --out runs/demo [--size 64] [--steps 600] [--batch_size 1024]
      [--protocol object|full|illuminerf]

1. datagen renders the built-in shiny scene (16 training views, each under a
   different lighting, 8 test views under the reference lighting).
2. nerfcast reconstructs the raw views with per-image appearance embeddings (NeRF-W
   style), the baseline, and renders the test views and, under the reference's
   embedding, the training views: the relighting's prior.
3. relight harmonizes the training views with the shipped CPU-scale model
   (`relight/checkpoints/cpu64`), its reference lookup guided by the prior's colours
   (relight.cli --prior); skipped, and said, if that checkpoint is absent.
4. nerfcast reconstructs from the harmonized views (NeRF-Casting + shading
   embedding), ours, and renders the test views.
5. eval scores every method (and a nearest-training-view floor), prints the table and
   writes `report.html` (tables, image grid, PSNR-against-time plots in one file).
   The protocol is `object` unless --protocol says otherwise (docs/eval.md), as in the
   paper's tables (docs/sweeps.md): the object over black with the test masks. The
   reconstructions are fitted with masks over a black background and cannot render the
   environment the test photos show behind the object; `full` scores that backdrop too.

Every step is resumable: rerunning the command skips what finished. An existing --out
that is not a demo folder (no demo.json) is refused unless --overwrite.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from eval import protocol as protocol_lib
from eval.atomic import claim_output_dir
from eval.errors import InputError, int_at_least, run_cli
from launch import prior as prior_lib
from launch.steps import StepFailed, python_module, run_step

REPO = Path(__file__).resolve().parents[2]
CHECKPOINT = REPO / "relight" / "checkpoints" / "cpu64"
# 600 steps of 1024 rays: about 2 minutes per reconstruction on 2 cores, where the cpu_small
# config's test PSNR has levelled off (bench/bench_nerfcast.py, docs/nerfcast.md).
STEPS, BATCH_SIZE = 600, 1024
DEMO_MARKERS = ("demo.json", ".steps")  # written first; .steps: demo folders from before demo.json


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m launch.demo", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--out", type=Path, default=Path("runs/demo"))
  p.add_argument("--size", type=int_at_least(8), default=64, help="image resolution of the built-in scene")
  p.add_argument("--steps", type=int_at_least(1), default=STEPS, help="nerfcast steps per run (CPU demo scale)")
  p.add_argument("--batch_size", type=int_at_least(1), default=BATCH_SIZE, help="nerfcast rays per step")
  p.add_argument("--checkpoint", type=Path, default=CHECKPOINT, help="relighting model checkpoint")
  p.add_argument("--protocol", choices=sorted(protocol_lib.PROTOCOLS), default="object",
                 help="eval protocol (default object: the object over black with the test masks)")
  p.add_argument("--overwrite", action="store_true",
                 help="write into an existing --out that is not a demo folder (files of the same name are replaced)")
  args = p.parse_args(argv)
  return run_cli(lambda: _run(args))


def _run(args) -> int:
  out = args.out.resolve()
  if out.exists() and not out.is_dir():
    raise InputError(out, "--out is a file; the demo writes a folder")
  # New, empty, or a demo folder (resumed: finished steps are skipped); never someone else's files.
  claim_output_dir(out, DEMO_MARKERS, args.overwrite, {"command": "launch.demo"})
  try:
    return _pipeline(args, out)
  except StepFailed as e:  # the step's own error is in its log, quoted in the message
    print(f"error: {e}", file=sys.stderr)
    return 1


def _pipeline(args, out: Path) -> int:
  start = time.time()
  scene_dir = out / "scene"

  def render_scene():
    import datagen
    datagen.builtin_scene("shiny_demo", scene_dir, size=args.size, progress=True)
  run_step(out, "datagen", render_scene, outputs=[scene_dir / "scene.json"])

  relit_dir = out / "relit"
  methods, plots = {}, {}
  bindings = [f"TrainConfig.max_steps = {args.steps}", f"TrainConfig.batch_size = {args.batch_size}"]

  def reconstruct(label, train_scene, variant, key, training_views=False):
    run_dir = out / "nerfcast" / key
    cmd = python_module("nerfcast.train", "--scene", train_scene, "--out", run_dir, "--no_progress",
                        "--gin_configs", REPO / "gin_configs/nerfcast/cpu_small.gin",
                        REPO / f"gin_configs/nerfcast/{variant}.gin")
    cmd += ["--gin_bindings", *bindings]
    run_step(out, f"nerfcast_{key}", cmd)
    # Test views are scored against the original scene's ground truth.
    render = python_module("nerfcast.render_cli", "--run", run_dir, "--scene", scene_dir, "--out", run_dir / "render")
    run_step(out, f"render_{key}", render + (["--training_views"] if training_views else []),
             outputs=[run_dir / "render" / prior_lib.TRAINING_VIEWS] if training_views else [])
    methods[label] = run_dir / "render" / "test_preds"
    plots[f"nerfcast {key}: test PSNR against training seconds and steps"] = run_dir / "psnr_vs_time.png"
    return run_dir

  # The baseline first: its renders of the training views under the reference's light are the
  # relighting's prior (the lookup's albedo guide: which material each pixel shows).
  baseline = reconstruct("raw + appearance emb.", scene_dir, prior_lib.VARIANT, prior_lib.VARIANT,
                         training_views=True)
  if (args.checkpoint / "relight_export.json").exists():  # what relight.cli loads
    relit_now = run_step(out, "relight_prior", python_module(
        "relight.cli", "relight", "--checkpoint", args.checkpoint, "--scene", scene_dir, "--out", relit_dir,
        "--prior", baseline / "render" / prior_lib.TRAINING_VIEWS), outputs=[relit_dir / "scene.json"])
    ours = "full_relit"
    if relit_now:  # new relit views (or a demo folder from before the prior): ours is fitted to them afresh
      for step in ("nerfcast", "render"):
        (out / ".steps" / f"{step}_{ours}.done").unlink(missing_ok=True)
      shutil.rmtree(out / "nerfcast" / ours, ignore_errors=True)  # the demo's own run
    reconstruct("ours (relit + shading emb.)", relit_dir, "full", ours)
    methods = {"ours (relit + shading emb.)": methods.pop("ours (relit + shading emb.)"), **methods}
  else:
    print(f"skip relight: no checkpoint at {args.checkpoint}; reconstructing from the raw views only")

  def nearest():
    from launch.baselines import nearest_view
    nearest_view(scene_dir, out / "nearest_view")
  run_step(out, "nearest_view", nearest)
  methods["nearest training view"] = out / "nearest_view"

  from eval import cli as eval_cli
  preds = [f"{m}={d}" for m, d in methods.items()]
  args_eval = ["--scene", str(scene_dir), "--out", str(out / "eval"), "--overwrite",  # the demo's own folder
               "--protocol", args.protocol]
  for spec in preds:
    args_eval += ["--pred", spec]
  print(f"\n== eval: test views of the built-in scene (protocol {args.protocol}) ==")
  code = eval_cli.main(args_eval)
  if code:
    return code
  from eval import report as report_lib
  figures = [("test views: ground truth, each method and its |error|", out / "eval" / "grid.png"),
             *plots.items()]
  page = report_lib.write_report(out / "report.html", "demo: built-in shiny scene",
                                 [eval_cli.load_results(out / "eval" / "results.json")],
                                 [(c, f) for c, f in figures if Path(f).exists()],
                                 notes=[f"methods: {', '.join(methods)}", f"protocol: {args.protocol}"])
  print(f"report: {page}")
  print(f"demo finished in {time.time() - start:.0f} s; outputs in {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
