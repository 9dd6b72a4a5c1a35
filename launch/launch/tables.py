"""The paper's Tables 1, 3 and 5 as sweeps: every cell a launch.sweep job, resumable.

  python -m launch.tables --table 1|3|5 --scenes scenes/* --seeds 0 1 --out tables/t1 \\
      [--checkpoint relight/checkpoints/cpu64] [--relight_steps STEPS] [--group_sizes 1 2 4 8] \\
      [--no_relight_prior] \\
      [--gin_configs gin_configs/nerfcast/cpu_small.gin] [--gin_bindings ...] \\
      [--protocol full|illuminerf|robust|object] [--backend ray|local] [--address ...] [--num_cpus N]

Rows (every nerfcast row is scored against the scene's own test views, seeds 0 1 ...):
* Table 1: NeRF-Casting + appearance embeddings on the raw inputs; NeRF-Casting without
  embeddings on the raw inputs; ours (training views relit by `--checkpoint`, its lookup
  guided by a reconstruction of the raw views with appearance embeddings, fitted in the job
  first, unless --no_relight_prior; then NeRF-Casting + shading embeddings); oracle (the ground-truth relit views `relit_gt`
  + shading embeddings); the nearest-training-view floor (no training; one run).
* Table 3: ours with the relighting model run on groups of N = 1, 2, 4, 8 views (N views
  relit jointly, each group also holding the reference: relight.cli --group-size N+1).
* Table 5: no, appearance and shading embeddings, all on `relit_perturbed` (ground-truth
  relit views of normal-perturbed geometry: relighting errors on purpose).
The tables (OUT/tables/table.{md,csv,tex}: standard and shiny column groups, PSNR/SSIM/LPIPS,
mean ± sd over seeds) and report.html come from eval.tables / eval.report, and
OUT/tables/claims.md says which of the paper's orderings the numbers show.
Scenes need the sets their rows fit (datagen `SceneConfig.extra_sets`): checked first.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from eval import platforms
from eval import scene as scene_lib
from eval.atomic import atomic_write_text
from eval.errors import InputError
from launch import prior as prior_lib
from launch import sweep

CHECKPOINT = sweep.REPO / "relight" / "checkpoints" / "cpu64"


@dataclasses.dataclass(frozen=True)
class Row:
  slug: str                        # the job folders' name
  method: str
  variant: str
  image_set: str | None = None
  relit: bool = False              # train on the views relit by the checkpoint
  relight_group: int | None = None  # N views per group besides the reference


def rows_of(table: int, group_sizes=(1, 2, 4, 8)) -> list[Row]:
  if table == 1:
    return [Row("raw-appearance", "NeRF-Casting + appearance emb. (raw)", "appearance_embedding"),
            Row("raw-none", "NeRF-Casting, no emb. (raw)", "no_embedding"),
            Row("ours", "ours (relit + shading emb.)", "full", relit=True),
            Row("oracle", "oracle (relit_gt + shading emb.)", "full", image_set="relit_gt"),
            Row("nearest", "nearest training view", sweep.NEAREST_VIEW)]
  if table == 3:
    return [Row(f"ours-N{n}", f"ours, N = {n}", "full", relit=True, relight_group=n) for n in group_sizes]
  if table == 5:
    return [Row("perturbed-none", "no embedding (relit_perturbed)", "no_embedding", image_set="relit_perturbed"),
            Row("perturbed-appearance", "appearance emb. (relit_perturbed)", "appearance_embedding",
                image_set="relit_perturbed"),
            Row("perturbed-shading", "shading emb. (relit_perturbed)", "full", image_set="relit_perturbed")]
  raise ValueError(f"--table must be 1, 3 or 5, got {table}")


# (better, worse, what the paper claims): orderings of group-mean PSNR each table checks.
CLAIMS = {
    1: [("ours (relit + shading emb.)", "NeRF-Casting + appearance emb. (raw)", "relighting beats appearance embeddings"),
        ("ours (relit + shading emb.)", "NeRF-Casting, no emb. (raw)", "relighting beats raw inputs"),
        ("oracle (relit_gt + shading emb.)", "ours (relit + shading emb.)", "the oracle bounds ours"),
        ("ours (relit + shading emb.)", "nearest training view", "ours beats the floor")],
    3: [],  # filled from the group sizes: larger N is better
    5: [("shading emb. (relit_perturbed)", "no embedding (relit_perturbed)", "shading >= none"),
        ("no embedding (relit_perturbed)", "appearance emb. (relit_perturbed)", "none > appearance")],
}


# What ours' relighting is guided by: the raw views' reconstruction with appearance embeddings
# (the Table 1 baseline's variant, fitted again in each ours job), rendered at the training views
# under the reference's light (relight.cli --prior; launch.demo does the same).
RELIGHT_PRIOR = prior_lib.VARIANT


def plan_table(table: int, scenes: list[Path], seeds, checkpoint: Path, relight_steps: int,
               group_sizes=(1, 2, 4, 8), relight_prior: str | None = RELIGHT_PRIOR) -> list[sweep.Job]:
  """Every (scene, row, seed) job; the floor once per scene (it has no randomness)."""
  jobs = []
  for scene in sorted(scenes, key=lambda p: p.name):
    for order, row in enumerate(rows_of(table, group_sizes)):
      for seed in (seeds[:1] if row.variant == sweep.NEAREST_VIEW else seeds):
        jobs.append(sweep.Job(
            scene, row.variant, image_set=row.image_set, seed=seed, method=row.method, order=order, slug=row.slug,
            relight_checkpoint=str(checkpoint) if row.relit else None,
            relight_group_size=None if row.relight_group is None else row.relight_group + 1,
            relight_steps=relight_steps, relight_prior=relight_prior if row.relit else None))
  return jobs


def check_inputs(jobs: list[sweep.Job], checkpoint: Path) -> None:
  """Refuses (InputError, naming the file) a scene without a set its rows fit, or a
  missing relighting checkpoint, before any job starts."""
  if any(j.relight_checkpoint for j in jobs) and not (checkpoint / "relight_export.json").exists():
    raise InputError(checkpoint / "relight_export.json", "no relighting checkpoint (give --checkpoint)")
  needed = {}
  for j in jobs:
    if j.image_set:
      needed.setdefault(j.scene, set()).add(j.image_set)
  for scene_dir, sets in needed.items():
    scene = scene_lib.load_scene(scene_dir)
    for name in sorted(sets):
      missing = [f.name for f in scene.frames_in("train") if name not in f.extra_images]
      if missing:
        raise InputError(scene.root / scene_lib.SCENE_FILE,
                         f"training frames {missing[:3]} have no {name!r} image (datagen SceneConfig.extra_sets)")


def claims_markdown(table: int, results: list[dict], group_sizes) -> str:
  """Each claimed ordering per split group: holds / does not, with the two mean PSNRs."""
  from eval import tables
  rows = [r for r in tables.scene_rows(results) if r["scene"] == tables.MEAN]
  claims = CLAIMS[table] or [(f"ours, N = {b}", f"ours, N = {a}", f"N = {b} beats N = {a}")
                             for a, b in zip(group_sizes, group_sizes[1:])]
  out = [f"# Table {table}: the paper's orderings in these numbers (mean PSNR over scenes and seeds)", ""]
  for group in tables.groups_of(rows):
    psnr = {r["method"]: r["psnr"] for r in rows if r["group"] == group}
    for better, worse, what in claims:
      if psnr.get(better) is None or psnr.get(worse) is None:
        out.append(f"* {group}: {what}: not measured")
        continue
      holds = psnr[better] >= psnr[worse]
      out.append(f"* {group}: {what}: {'holds' if holds else 'does NOT hold'} "
                 f"({better} {psnr[better]:.2f} vs {worse} {psnr[worse]:.2f} dB)")
  return "\n".join(out) + "\n"


def main(argv=None) -> int:
  platforms.skip_absent_tpu()  # before any job or evaluation starts JAX here
  p = argparse.ArgumentParser(prog="python -m launch.tables", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--table", type=int, required=True, choices=(1, 3, 5))
  p.add_argument("--scenes", nargs="*", type=Path, default=[])
  p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
  p.add_argument("--out", type=Path, required=True)
  p.add_argument("--checkpoint", type=Path, default=CHECKPOINT, help="relighting model (Tables 1, 3)")
  p.add_argument("--relight_steps", type=int, default=None,
                 help="relight sampler steps (default: the checkpoint's validated setting)")
  p.add_argument("--group_sizes", nargs="+", type=int, default=[1, 2, 4, 8], help="Table 3's N")
  p.add_argument("--no_relight_prior", action="store_true",
                 help="relight ours' views without the prior (a raw + appearance reconstruction guiding "
                      "the lookup; relight.cli --prior)")
  p.add_argument("--gin_configs", nargs="*", default=list(sweep.DEFAULT_BASE_CONFIGS))
  p.add_argument("--gin_bindings", nargs="*", default=[])
  p.add_argument("--protocol", choices=sorted(sweep.PROTOCOL_GIN), default="full")
  p.add_argument("--turntable", default=None, metavar="METHOD",
                 help="method whose turntable the report shows (default: ours / shading emb.)")
  p.add_argument("--turntable_frames", type=int, default=sweep.Settings.turntable_frames,
                 help="frames of that turntable video")
  sweep.add_backend_args(p)
  args = p.parse_args(argv)
  args.shard, args.num_shards = 0, 1
  try:
    if any(n < 1 for n in args.group_sizes):
      raise InputError("--group_sizes", f"N must be >= 1, got {args.group_sizes}")
    sweep.check_turntable_frames(args.turntable_frames)
    sweep.check_gin_files(args.gin_configs)
    jobs = plan_table(args.table, sweep.check_scenes(args.scenes), args.seeds, args.checkpoint,
                      args.relight_steps, tuple(args.group_sizes),
                      relight_prior=None if args.no_relight_prior else RELIGHT_PRIOR)
    check_inputs(jobs, args.checkpoint)
  except (InputError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return sweep.BAD_INPUT
  turntable = args.turntable or next(j.label for j in jobs if j.variant == "full")
  settings = sweep.Settings(args.out, tuple(map(str, args.gin_configs)), tuple(args.gin_bindings),
                            args.protocol, turntable, args.turntable_frames)
  claims = lambda results: [claims_markdown(args.table, results, tuple(args.group_sizes))]  # noqa: E731
  code = sweep.run_sweep(jobs, settings, args, title=f"Table {args.table}", annotate=claims,
                         notes=[f"Table {args.table}; seeds {args.seeds}; relighting model {args.checkpoint}"])
  write_claims(args.out, claims)
  return code


def write_claims(out: Path, claims) -> None:
  from launch import sweep_report
  results = sweep_report.merged_results(sweep_report.collect(out))
  if results:
    [text] = claims(results)
    atomic_write_text(out / "tables" / "claims.md", text)
    print(text)


if __name__ == "__main__":
  sys.exit(main())
