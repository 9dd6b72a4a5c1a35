"""Per-scene reconstruction sweeps: scenes x methods x seeds, on Ray or locally, resumable.

A job is one table cell of one seed: train nerfcast with a variant's gin file on a
scene (optionally on another image set, e.g. `relit_gt`, or on the scene relit by a
relight checkpoint first), render its test views and score them with eval against
the scene's own test views; or the nearest-training-view floor (no training).
Every job is one folder `OUT/<scene>/<job key>/` whose steps resume (launch.steps).

  python -m launch.sweep --scenes scenes/* --variants full no_reflections \\
      --out sweeps/s1 [--seeds 0 1] [--protocol full|illuminerf|robust|object] \\
      [--backend ray|local] [--address HOST:PORT] [--num_cpus N] [--retries 1] \\
      [--gin_bindings 'TrainConfig.max_steps = 2000'] [--image_set relit_gt] \\
      [--turntable METHOD] [--shard 0 --num-shards 1]
  python -m launch.sweep --out sweeps/s1 --combine      # tables + report of finished jobs

Backends: `ray` (the default when Ray is installed: `pip install -e 'launch[ray]'`)
starts a local Ray cluster, or joins an existing one with `--address` (its nodes
need this checkout and its environment), and runs each job as one Ray task with
a resource request (`--cpus_per_job`, `--memory_per_job_gb`, a GPU when the
cluster has one); `local` runs the jobs one after another in this process.
Either way a failed job is isolated: it is retried up to `--retries` times (not
when it failed on bad input, exit status 2: that fails the same way again), then
reported in `OUT/sweep_status.json`, the log and the report, and the other jobs
still finish and are combined. A job holds a lock on its folder while it runs and
skips itself once its results exist, so a rerun (after kill -9 too) redoes no
finished job, and each start is appended to the job's `attempts.jsonl`.
The sweep's settings (protocol, configs) are saved in `OUT/sweep.json`; a rerun
with other settings is refused, so one table never mixes protocols.
"""
from __future__ import annotations

import argparse
import dataclasses
import fcntl
import json
import os
import re
import socket
import sys
import time
from pathlib import Path

from eval import platforms
from eval.atomic import atomic_write_text
from eval.errors import InputError
from launch.prior import fit_prior
from launch.steps import StepFailed, python_module, run_step

REPO = Path(__file__).resolve().parents[2]
VARIANT_DIR = REPO / "gin_configs" / "nerfcast"
DEFAULT_BASE_CONFIGS = (str(VARIANT_DIR / "cpu_small.gin"),)
# --protocol -> eval's gin file (docs/eval.md, Protocols).
PROTOCOL_GIN = {"full": "full.gin", "illuminerf": "illuminerf.gin", "robust": "illuminerf_robust.gin",
                "object": "object.gin"}
NEAREST_VIEW = "nearest_view"  # the floor: no training
SWEEP_FILE = "sweep.json"
STATUS_FILE = "sweep_status.json"
BAD_INPUT = 2  # exit status of every CLI of the repo on bad input


@dataclasses.dataclass(frozen=True)
class Job:
  """One cell of one seed. Scored against `scene`'s test views whatever it trains on."""
  scene: Path
  variant: str                          # a gin_configs/nerfcast variant, or NEAREST_VIEW
  image_set: str | None = None          # fit this extra_images set instead of the frames' images
  relight_checkpoint: str | None = None  # relight the training views with this model first
  relight_group_size: int | None = None
  relight_steps: int | None = None  # None: the checkpoint's validated sampler steps
  # A nerfcast variant fitted to the raw views first (this job's settings and seed), whose renders
  # of the training views under the reference's light guide the relighting (relight.cli --prior).
  relight_prior: str | None = None
  seed: int = 0
  method: str | None = None             # the table's row label
  bindings: tuple[str, ...] = ()        # extra nerfcast gin bindings of this job
  order: int = 0                        # the row's position in the table (not part of the key)
  slug: str | None = None               # short folder name of the row (default: from the label)

  @property
  def label(self) -> str:
    if self.method:
      return self.method
    return self.variant + (f"+{self.image_set}" if self.image_set else "")

  @property
  def key(self) -> str:
    return f"{self.slug or re.sub(r'[^A-Za-z0-9_.+=-]+', '_', self.label)}-s{self.seed}"

  @property
  def name(self) -> str:
    return f"{self.scene.name}/{self.key}"

  def to_dict(self) -> dict:
    d = dataclasses.asdict(self)
    return {**d, "scene": str(self.scene), "bindings": list(self.bindings), "label": self.label}


@dataclasses.dataclass(frozen=True)
class Settings:
  """What every job of a sweep shares (saved in OUT/sweep.json)."""
  out: Path
  base_configs: tuple[str, ...] = DEFAULT_BASE_CONFIGS
  bindings: tuple[str, ...] = ()
  protocol: str = "full"
  turntable: str | None = None  # method label whose runs also render a turntable video
  turntable_frames: int = 24

  def to_dict(self) -> dict:
    return {"protocol": self.protocol, "base_configs": list(self.base_configs),
            "bindings": list(self.bindings)}


# ---------------------------------------------------------------------- planning


def check_scenes(scenes) -> list[Path]:
  """The scene folders, refused (InputError) when absent, repeated or none at all.

  A corrupt scene is not refused here: its job fails alone and is reported.
  """
  scenes = [Path(s) for s in scenes]
  if not scenes:
    raise InputError("--scenes", "no scene folders given")
  for s in scenes:
    if not s.is_dir():
      hint = " (a pattern that matched nothing?)" if any(c in str(s) for c in "*?[") else ""
      raise InputError(s, f"no such scene folder{hint}")
  names = [s.name for s in scenes]
  twice = sorted({n for n in names if names.count(n) > 1})
  if twice:
    raise InputError("--scenes", f"scene folder names must differ (jobs are named after them): {twice}")
  return scenes


def check_variant(variant: str) -> None:
  if variant != NEAREST_VIEW and not (VARIANT_DIR / f"{variant}.gin").exists():
    known = sorted(p.stem for p in VARIANT_DIR.glob("*.gin"))
    raise InputError(VARIANT_DIR / f"{variant}.gin", f"no such nerfcast variant (known: {known}, {NEAREST_VIEW})")


def plan(scenes: list[Path], variants: list[str], seeds=(0,), image_set: str | None = None) -> list[Job]:
  """Every (scene, variant, seed) in a fixed order (scene name, then variant, then seed)."""
  for v in variants:
    check_variant(v)
  return [Job(s, v, image_set=None if v == NEAREST_VIEW else image_set, seed=seed, order=k)
          for s in sorted(scenes, key=lambda p: p.name) for k, v in enumerate(variants)
          for seed in (seeds if v != NEAREST_VIEW else seeds[:1])]


def shard(jobs: list[Job], index: int, count: int) -> list[Job]:
  if not 0 <= index < count:
    raise ValueError(f"--shard must be in [0, {count}), got {index}")
  return [job for j, job in enumerate(jobs) if j % count == index]


def open_sweep(settings: Settings) -> None:
  """Creates OUT with its sweep.json, or checks that an existing sweep has the same settings.

  An existing folder that is not a sweep is refused: we never write into what we did not make.
  """
  out, path = settings.out, settings.out / SWEEP_FILE
  want = settings.to_dict()
  if path.exists():
    have = json.loads(path.read_text())
    diff = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v}
    if diff:
      raise InputError(path, "this sweep was started with other settings; use another --out or the same "
                             + "; ".join(f"{k}: {a!r} there, {b!r} now" for k, (a, b) in diff.items()))
    return
  if out.exists() and any(out.iterdir()):
    raise InputError(out, f"exists and is not a sweep folder (no {SWEEP_FILE}); refusing to write into it")
  atomic_write_text(path, json.dumps(want, indent=1))


# ---------------------------------------------------------------------- one job


def job_dir(settings: Settings, job: Job) -> Path:
  return settings.out / job.scene.name / job.key


def results_path(settings: Settings, job: Job) -> Path:
  return job_dir(settings, job) / "eval" / "results.json"


def finished(settings: Settings, job: Job) -> bool:
  d = job_dir(settings, job)
  return (d / ".steps" / "eval.done").exists() and results_path(settings, job).exists()


class JobLock:
  """An exclusive flock on the job folder: two runs of one job never overlap (the kernel
  drops it when its holder dies, kill -9 included)."""

  def __init__(self, folder: Path):
    folder.mkdir(parents=True, exist_ok=True)
    self.file = open(folder / ".lock", "a")

  def __enter__(self):
    fcntl.flock(self.file, fcntl.LOCK_EX)
    return self

  def __exit__(self, *exc):
    fcntl.flock(self.file, fcntl.LOCK_UN)
    self.file.close()


def record_attempt(folder: Path) -> None:
  """Appends one line per start of the job (an audit log: which runs did the work)."""
  line = json.dumps({"start": time.time(), "host": socket.gethostname(), "pid": os.getpid()}) + "\n"
  with open(folder / "attempts.jsonl", "a") as f:
    f.write(line)


def run_job(job: Job, settings: Settings) -> Path:
  """Runs one job to its results.json (resuming its steps); returns that path.

  Raises StepFailed / InputError / any error of an in-process step on failure.
  """
  folder = job_dir(settings, job)
  with JobLock(folder):
    if finished(settings, job):
      return results_path(settings, job)
    record_attempt(folder)
    atomic_write_text(folder / "job.json", json.dumps(job.to_dict(), indent=1))
    preds = _predict(job, settings, folder)
    protocol_gin = REPO / "gin_configs" / "eval" / PROTOCOL_GIN[settings.protocol]
    run_step(folder, "eval", python_module("eval.cli", "--scene", job.scene, "--pred", f"{job.label}={preds}",
                                           "--out", folder / "eval", "--gin_file", protocol_gin,
                                           "--overwrite"),  # the job's own folder (locked): a killed eval's rerun
             outputs=[results_path(settings, job)])
  return results_path(settings, job)


def _predict(job: Job, settings: Settings, folder: Path) -> Path:
  """The job's test-view predictions folder (the floor, or train + render)."""
  if job.variant == NEAREST_VIEW:
    preds = folder / "preds"

    def nearest():
      from launch.baselines import nearest_view
      nearest_view(job.scene, preds, image_set=job.image_set)
    run_step(folder, "nearest_view", nearest)
    return preds
  # Jobs of a sweep share JAX's persistent compilation cache (the caller's, when it set
  # one): scenes of one size and variant compile the same steps, so only the first job pays.
  cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str((settings.out / ".jax_cache").absolute())
  env = {"JAX_COMPILATION_CACHE_DIR": cache}
  train_scene = _relit_scene(job, settings, folder, env) if job.relight_checkpoint else job.scene
  run_dir = folder / "run"
  run_step(folder, "train", _train_command(job, settings, train_scene, run_dir, job.variant, job.image_set), env=env)
  frames = settings.turntable_frames if settings.turntable == job.label else 0
  render_dir = folder / "render"
  run_step(folder, "render", python_module("nerfcast.render_cli", "--run", run_dir, "--scene", job.scene,
                                           "--out", render_dir, "--turntable_frames", frames), env=env)
  return render_dir / "test_preds"


def _train_command(job: Job, settings: Settings, scene: Path, run_dir: Path, variant: str,
                   image_set: str | None) -> list[str]:
  cmd = python_module("nerfcast.train", "--scene", scene, "--out", run_dir, "--no_progress",
                      "--gin_configs", *settings.base_configs, VARIANT_DIR / f"{variant}.gin",
                      "--gin_bindings", *settings.bindings, *job.bindings,
                      f"TrainConfig.seed = {job.seed}", f"DataConfig.seed = {job.seed}")
  return cmd + (["--image_set", image_set] if image_set else [])


def _relit_scene(job: Job, settings: Settings, folder: Path, env: dict) -> Path:
  relit = folder / "relit"
  cmd = python_module("relight.cli", "relight", "--checkpoint", job.relight_checkpoint, "--scene", job.scene,
                      "--out", relit, "--seed", job.seed, "--no-progress")
  if job.relight_prior:
    prior = folder / "prior"
    _, views = fit_prior(folder, _train_command(job, settings, job.scene, prior, job.relight_prior, None), prior,
                         job.scene, env)
    cmd += ["--prior", views]
  if job.relight_steps:
    cmd += ["--steps", job.relight_steps]
  if job.relight_group_size:
    cmd += ["--group-size", job.relight_group_size]
  run_step(folder, "relight", cmd, outputs=[relit / "scene.json"])
  return relit


# ---------------------------------------------------------------------- many jobs


def retryable(error: BaseException) -> bool:
  """Bad input fails the same way every time; anything else (a crash, a lost node) may not."""
  if isinstance(error, InputError):
    return False
  return not (isinstance(error, StepFailed) and error.code == BAD_INPUT)


def error_text(error: BaseException) -> str:
  return f"{type(error).__name__}: {error}"


def error_summary(error_text: str) -> str:
  """One line: the failed command's own `error:` message when it printed one."""
  lines = error_text.splitlines() or [""]
  return next((ln for ln in reversed(lines) if ln.startswith("error:")), lines[0])


class Status:
  """Each job's outcome, saved atomically in OUT/sweep_status.json after every change."""

  def __init__(self, out: Path):
    self.path = out / STATUS_FILE
    self.jobs = json.loads(self.path.read_text())["jobs"] if self.path.exists() else {}

  def set(self, job: Job, state: str, attempts: int, error: str | None = None) -> None:
    self.jobs[job.name] = {"state": state, "attempts": attempts, "error": error, "time": time.time()}
    atomic_write_text(self.path, json.dumps({"jobs": self.jobs}, indent=1))

  def failed(self) -> dict:
    return {n: j for n, j in self.jobs.items() if j["state"] == "failed"}


def _settle(job: Job, attempt: int, error: BaseException | None, retries: int, status: Status) -> bool:
  """Records an attempt's outcome; True when the job should run again."""
  if error is None:
    status.set(job, "done", attempt)
    print(f"== done: {job.name}", flush=True)
    return False
  again = attempt <= retries and retryable(error)
  status.set(job, "retrying" if again else "failed", attempt, error_text(error))
  print(f"== {'retry' if again else 'FAILED'} ({attempt} attempt{'s' * (attempt > 1)}): {job.name}: "
        f"{error_summary(error_text(error))}", flush=True)
  return again


def run_local(jobs: list[Job], settings: Settings, retries: int, status: Status) -> None:
  for k, job in enumerate(jobs):
    print(f"== job {k + 1}/{len(jobs)}: {job.name}", flush=True)
    attempt = 0
    while True:
      attempt += 1
      try:
        run_job(job, settings)
        error = None
      except Exception as e:  # noqa: BLE001 - a failed job is isolated and reported
        error = e
      if not _settle(job, attempt, error, retries, status):
        break


@dataclasses.dataclass(frozen=True)
class RayOptions:
  address: str | None = None        # an existing cluster; None starts a local one
  num_cpus: int | None = None       # the local cluster's CPUs (default: all)
  cpus_per_job: float = 1.0
  memory_per_job_gb: float = 2.0
  gpus_per_job: float | None = None  # None: 1 when the cluster has GPUs, else 0


def _ray_task(job: Job, settings: Settings) -> str:
  return str(run_job(job, settings))


def run_ray(jobs: list[Job], settings: Settings, retries: int, status: Status, options: RayOptions) -> None:
  import ray
  if options.address:
    try:
      ray.init(address=options.address)
    except (ConnectionError, RuntimeError) as e:
      raise InputError(f"--address {options.address}", f"cannot join a Ray cluster there ({e})") from None
  else:
    ray.init(address="local", num_cpus=options.num_cpus, include_dashboard=False)  # a new cluster, ours
  total = ray.cluster_resources()
  gpus = options.gpus_per_job
  if gpus is None:
    gpus = 1.0 if total.get("GPU", 0) > 0 else 0.0
  want = {"CPU": options.cpus_per_job, "memory": options.memory_per_job_gb * 2**30, "GPU": gpus}
  short = {k: v for k, v in want.items() if v > total.get(k, 0)}
  if short:  # Ray would wait for such a node forever
    ray.shutdown()
    raise InputError("--cpus_per_job/--memory_per_job_gb/--gpus_per_job",
                     f"a job asks for {short}, more than the cluster has ({total})")
  # Retries are counted here (not by Ray) so that bad input is not retried and every
  # attempt is reported; max_retries=0 also covers a worker that died.
  task = ray.remote(_ray_task).options(num_cpus=options.cpus_per_job, num_gpus=gpus, max_retries=0,
                                       memory=int(options.memory_per_job_gb * 2**30))
  print(f"ray: {total}; {len(jobs)} jobs, each {options.cpus_per_job} CPU, "
        f"{options.memory_per_job_gb} GB, {gpus} GPU", flush=True)
  pending = {task.remote(job, settings): (job, 1) for job in jobs}
  try:
    while pending:
      [ref], _ = ray.wait(list(pending), num_returns=1)
      job, attempt = pending.pop(ref)
      try:
        ray.get(ref)
        error = None
      except ray.exceptions.RayTaskError as e:
        error = e.cause if isinstance(e.cause, BaseException) else e
      except ray.exceptions.RayError as e:  # the worker or its node died
        error = e
      if _settle(job, attempt, error, retries, status):
        pending[task.remote(job, settings)] = (job, attempt + 1)
  finally:
    ray.shutdown()


# ---------------------------------------------------------------------- combine


def combine(out: Path, *, turntable: str | None = None) -> Path | None:
  """Tables (eval.tables, mean and spread over seeds) and report.html over the finished jobs."""
  from launch import sweep_report
  return sweep_report.write_tables_and_report(out, turntable=turntable)


def main(argv=None) -> int:
  platforms.skip_absent_tpu()  # before any job or evaluation starts JAX here
  p = argparse.ArgumentParser(prog="python -m launch.sweep", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--scenes", nargs="*", type=Path, default=[])
  p.add_argument("--variants", nargs="*", default=["full"],
                 help=f"gin_configs/nerfcast variants, and/or {NEAREST_VIEW} (the floor)")
  p.add_argument("--seeds", nargs="+", type=int, default=[0])
  p.add_argument("--out", type=Path, required=True)
  p.add_argument("--gin_configs", nargs="*", default=list(DEFAULT_BASE_CONFIGS),
                 help="base nerfcast gin files (default: the checkout's cpu_small.gin)")
  p.add_argument("--gin_bindings", nargs="*", default=[])
  p.add_argument("--image_set", default=None)
  p.add_argument("--protocol", choices=sorted(PROTOCOL_GIN), default="full")
  p.add_argument("--turntable", default=None, metavar="METHOD", help="render this method's turntable video")
  p.add_argument("--turntable_frames", type=int, default=Settings.turntable_frames,
                 help="frames of that turntable video")
  p.add_argument("--shard", type=int, default=0)
  p.add_argument("--num-shards", type=int, default=1)
  p.add_argument("--combine", action="store_true", help="only tabulate finished jobs")
  add_backend_args(p)
  args = p.parse_args(argv)
  try:
    if args.combine:
      combine(args.out)  # eval prints the table
      return 0
    check_turntable_frames(args.turntable_frames)
    settings = Settings(args.out, tuple(map(str, args.gin_configs)), tuple(args.gin_bindings), args.protocol,
                        args.turntable, args.turntable_frames)
    check_gin_files(settings.base_configs)
    jobs = plan(check_scenes(args.scenes), args.variants, args.seeds, args.image_set)
    jobs = shard(jobs, args.shard, args.num_shards)
  except (InputError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return BAD_INPUT
  return run_sweep(jobs, settings, args)


def check_turntable_frames(frames: int) -> None:
  if frames < 2:
    raise InputError("--turntable_frames", f"a turntable video needs at least 2 frames, got {frames}")


def check_gin_files(paths) -> None:
  for g in paths:
    if not Path(g).exists():
      raise InputError(g, "no such gin config file")


def add_backend_args(p: argparse.ArgumentParser) -> None:
  p.add_argument("--backend", choices=("ray", "local"), default=None,
                 help="default: ray when installed, else local")
  p.add_argument("--address", default=None, help="an existing Ray cluster (default: start a local one)")
  p.add_argument("--num_cpus", type=int, default=None, help="CPUs of the local Ray cluster (default: all)")
  p.add_argument("--cpus_per_job", type=float, default=1.0)
  p.add_argument("--memory_per_job_gb", type=float, default=2.0)
  p.add_argument("--gpus_per_job", type=float, default=None, help="default: 1 when the cluster has GPUs")
  p.add_argument("--retries", type=int, default=1, help="retries of a failed job (not on bad input)")


def backend_of(args) -> str:
  if args.backend:
    return args.backend
  import importlib.util
  return "ray" if importlib.util.find_spec("ray") else "local"


def run_sweep(jobs: list[Job], settings: Settings, args, *, title: str | None = None, notes=(),
              annotate=None) -> int:
  """Runs the jobs (skipping finished ones), then tables and report; 1 if any job failed.

  args: the parsed backend flags (add_backend_args) and `shard`, `num_shards`;
  annotate(results) -> notes for the report, computed from the combined results."""
  try:
    open_sweep(settings)
  except InputError as e:
    print(f"error: {e}", file=sys.stderr)
    return BAD_INPUT
  status = Status(settings.out)
  todo = [j for j in jobs if not finished(settings, j)]
  for j in jobs:
    if j not in todo and status.jobs.get(j.name, {}).get("state") != "done":
      status.set(j, "done", status.jobs.get(j.name, {}).get("attempts", 1))
  backend = backend_of(args)
  where = f" on shard {args.shard}/{args.num_shards}" if getattr(args, "num_shards", 1) > 1 else ""
  print(f"{len(jobs)} jobs ({len(jobs) - len(todo)} already finished){where}, "
        f"backend {backend}, protocol {settings.protocol}", flush=True)
  if todo and backend == "ray":
    try:
      run_ray(todo, settings, args.retries, status,
              RayOptions(args.address, args.num_cpus, args.cpus_per_job, args.memory_per_job_gb, args.gpus_per_job))
    except InputError as e:
      print(f"error: {e}", file=sys.stderr)
      return BAD_INPUT
  elif todo:
    run_local(todo, settings, args.retries, status)
  from launch import sweep_report
  sweep_report.write_tables_and_report(settings.out, turntable=settings.turntable, title=title,
                                       notes=notes, annotate=annotate)  # eval prints the table
  failed = {n: j for n, j in status.failed().items() if n in {job.name for job in jobs}}
  for name, j in failed.items():
    print(f"FAILED {name} after {j['attempts']} attempt(s): {error_summary(j['error'])}", file=sys.stderr)
  print(f"{len(jobs) - len(failed)} of {len(jobs)} jobs finished, {len(failed)} failed", flush=True)
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
