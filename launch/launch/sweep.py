"""Per-scene reconstruction sweeps: scenes x variants, sharded, resumable, tabulated.

A job is (scene, variant): train nerfcast with the variant's gin file on the scene
(optionally on another image set, e.g. `relit_gt` or a relight output scene),
render its test views, and score them with eval. Jobs are ordered by
(scene, variant) and host i of n takes every job j with j % n == i, so any host
split renders the same files; each step of a job is resumable (launch.steps).
When every job has results, `combine` writes one table over all scenes and an HTML
report (tables and every run's PSNR-against-time plot).

Backends: `local` runs jobs one after another in subprocesses (2-core machines);
`ray` submits each job as a Ray task (`pip install ray`; not installed here), with
the same job function, so a cluster sweep and a laptop sweep write the same tree.

  python -m launch.sweep --scenes scenes/* --variants full no_reflections \
      --out sweeps/s1 [--shard 0 --num-shards 1] [--backend local|ray] \
      [--gin_bindings 'TrainConfig.max_steps = 2000'] [--image_set relit_gt]
  python -m launch.sweep --out sweeps/s1 --combine      # table over finished jobs
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from eval.atomic import atomic_write_text
from launch.steps import python_module, run_step

VARIANT_DIR = Path("gin_configs/nerfcast")


@dataclasses.dataclass(frozen=True)
class Job:
  scene: Path
  variant: str

  @property
  def name(self) -> str:
    return f"{self.scene.name}/{self.variant}"


def plan(scenes: list[Path], variants: list[str]) -> list[Job]:
  """Every (scene, variant) pair in a fixed order (sorted by scene name, then variant)."""
  return [Job(s, v) for s in sorted(scenes, key=lambda p: p.name) for v in variants]


def shard(jobs: list[Job], index: int, count: int) -> list[Job]:
  if not 0 <= index < count:
    raise ValueError(f"--shard must be in [0, {count}), got {index}")
  return [job for j, job in enumerate(jobs) if j % count == index]


def run_job(job: Job, out: Path, base_configs: list[str], bindings: list[str],
            image_set: str | None, repo_root: Path) -> Path:
  """Train, render and evaluate one job; returns its results.json path."""
  job_dir = out / job.scene.name / job.variant
  variant_gin = repo_root / VARIANT_DIR / f"{job.variant}.gin"
  if not variant_gin.exists():
    raise FileNotFoundError(f"{variant_gin}: no such nerfcast variant")
  run_dir = job_dir / "run"
  train = python_module("nerfcast.train", "--scene", job.scene, "--out", run_dir, "--no_progress",
                        "--gin_configs", *base_configs, variant_gin)
  if bindings:
    train += ["--gin_bindings", *bindings]
  if image_set:
    train += ["--image_set", image_set]
  # Jobs of a sweep share JAX's persistent compilation cache: scenes of one size and
  # variant compile the same train and render steps, so only the first job pays.
  env = {"JAX_COMPILATION_CACHE_DIR": str((out / ".jax_cache").absolute())}
  run_step(job_dir, "train", train, env=env)
  render_dir = job_dir / "render"
  run_step(job_dir, "render", python_module("nerfcast.render_cli", "--run", run_dir, "--scene", job.scene,
                                            "--out", render_dir, "--turntable_frames", 0), env=env)
  results = job_dir / "eval" / "results.json"
  run_step(job_dir, "eval", python_module("eval.cli", "--scene", job.scene, "--pred",
                                          f"{job.variant}={render_dir / 'test_preds'}", "--out", job_dir / "eval"),
           outputs=[results])
  return results


def combine(out: Path) -> Path | None:
  """Merges each scene's per-variant results into one results.json per scene, then one table."""
  from eval import cli as eval_cli
  scene_results = []
  for scene_dir in sorted(p for p in out.iterdir() if p.is_dir() and not p.name.startswith(".")):
    merged = None
    for res_path in sorted(scene_dir.glob("*/eval/results.json")):
      res = eval_cli.load_results(res_path)
      if merged is None:
        merged = res
      else:
        merged["methods"].update(res["methods"])
    if merged is not None:
      path = out / "tables" / "scenes" / f"{scene_dir.name}.json"
      atomic_write_text(path, json.dumps(merged, indent=1))
      scene_results.append(path)
  if not scene_results:
    print(f"no finished jobs under {out}")
    return None
  eval_cli.main(["--combine", *map(str, scene_results), "--out", str(out / "tables")])
  from eval import report as report_lib
  plots = [(f"{p.parents[2].name} / {p.parents[1].name}: test PSNR against training seconds", p)
           for p in sorted(out.glob("*/*/run/psnr_vs_time.png"))]
  report_lib.write_report(out / "tables" / "report.html", f"sweep {out.name}",
                          [eval_cli.load_results(r) for r in scene_results], plots)
  return out / "tables" / "table.md"


def main(argv=None) -> None:
  p = argparse.ArgumentParser(prog="python -m launch.sweep", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--scenes", nargs="*", type=Path, default=[])
  p.add_argument("--variants", nargs="*", default=["full"])
  p.add_argument("--out", type=Path, required=True)
  p.add_argument("--gin_configs", nargs="*", default=["gin_configs/nerfcast/cpu_small.gin"])
  p.add_argument("--gin_bindings", nargs="*", default=[])
  p.add_argument("--image_set", default=None)
  p.add_argument("--shard", type=int, default=0)
  p.add_argument("--num-shards", type=int, default=1)
  p.add_argument("--backend", choices=("local", "ray"), default="local")
  p.add_argument("--combine", action="store_true", help="only tabulate finished jobs")
  args = p.parse_args(argv)
  repo_root = Path(__file__).resolve().parents[2]
  if not args.combine:
    jobs = shard(plan(args.scenes, args.variants), args.shard, args.num_shards)
    print(f"{len(jobs)} jobs on shard {args.shard}/{args.num_shards}")
    call = (args.out, args.gin_configs, args.gin_bindings, args.image_set, repo_root)
    if args.backend == "ray":
      import ray  # optional: only cluster sweeps need it
      ray.init(ignore_reinit_error=True)
      remote = ray.remote(run_job)
      ray.get([remote.remote(job, *call) for job in jobs])
    else:
      for k, job in enumerate(jobs):
        print(f"== job {k + 1}/{len(jobs)}: {job.name}")
        run_job(job, *call)
  table = combine(args.out)
  if table:
    print(table.read_text())


if __name__ == "__main__":
  main()
