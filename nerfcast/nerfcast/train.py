"""Fit a NeRF-Casting field to a scene, data-parallel over a device mesh.

  python -m nerfcast.train --scene DIR --out RUN_DIR \
      --gin_configs gin_configs/nerfcast/cpu_small.gin [--gin_bindings 'TrainConfig.max_steps = 500'] \
      [--image_set relit_gt]

The ray batch is sharded over the mesh's 'data' axis and the model and
optimizer state are replicated (eval.sharding); one jitted step takes the
state with in/out NamedShardings and donates it. The step's rng is
fold_in(seed, step) and the data order a pure function of (seed, step)
(nerfcast.data), so a run is reproducible and a resumed run identical to an
uninterrupted one. SIGTERM (eval.stop) writes a checkpoint after the step under way
and exits 0; after kill -9 the next start resumes from the latest checkpoint.

A run folder holds:
  config.gin          the resolved (operative) gin config, and config_all.gin: every binding parsed
  run_info.json       scene, image set, devices, the skips applied (nerfcast.skips)
  checkpoints/        orbax: model state, optimizer state, step, data-iterator state, clocks
  metrics.csv         test-view PSNR/SSIM (LPIPS at the end) against steps and seconds
  psnr_vs_time.png    test PSNR against training seconds and against steps
Seconds: `train_seconds` counts the training steps only (compilation
included, evaluation and checkpointing excluded), the clock budgets use;
`wall_seconds` counts everything since the run first started. Both survive a
resume.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import io
import json
import logging
import math
import sys
import time
from pathlib import Path

import gin
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import nnx
from tqdm import tqdm

from eval.atomic import atomic_path, atomic_write_text, check_output_dir
from eval import compile_level
from eval import metrics as eval_metrics
from eval import gin_files
from eval import sharding
from eval.errors import InputError, run_cli
from eval.stop import StopFlag
from nerfcast import compile_options
from nerfcast import data as data_lib
from nerfcast import losses as losses_lib
from nerfcast import model as model_lib
from nerfcast import render_views
from nerfcast import skips as skips_lib

log = logging.getLogger(__name__)

CSV_FIELDS = ("step", "train_seconds", "wall_seconds", "train_loss", "train_psnr",
              "test_psnr", "test_ssim", "test_lpips")


class GinConfigError(InputError):
  """A gin config file or binding could not be applied; says which and why."""


@gin.configurable
@dataclasses.dataclass(frozen=True)
class TrainConfig:
  max_steps: int = 1000
  batch_size: int = 1024
  lr_init: float = 1e-2
  lr_final: float = 1e-3
  lr_warmup_steps: int = 50
  adam_b1: float = 0.9
  adam_b2: float = 0.99
  adam_eps: float = 1e-15       # Zip-NeRF's: hash-grid entries see rare, tiny gradients
  grad_max_norm: float | None = None
  seed: int = 0
  num_devices: int | None = None   # None: all devices
  compute_dtype: str = "float32"   # "bfloat16": bf16 compute, f32 parameters
  checkpoint_every: int = 200
  keep_checkpoints: int = 2
  eval_every: int = 200            # 0: only at the end
  eval_views: int | None = None    # test views in periodic evals (None: all; the final eval uses all)
  eval_lpips: bool = True          # LPIPS in the final eval (eval.lpips)
  eval_at_end: bool = True         # full test-view eval after the last step
  render_chunk: int = 4096
  log_every: int = 10
  max_train_seconds: float | None = None  # stop once the training clock passes this

  def __post_init__(self):
    if self.max_steps < 1 or self.batch_size < 1:  # 0 steps would "finish" an untrained run
      raise ValueError(f"TrainConfig needs max_steps >= 1 and batch_size >= 1, got {self.max_steps}, {self.batch_size}")
    if self.compute_dtype not in ("float32", "bfloat16"):
      raise ValueError(f"TrainConfig.compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
    if self.lr_init <= 0 or self.lr_final <= 0:
      raise ValueError(f"TrainConfig learning rates must be positive, got {self.lr_init}, {self.lr_final}")


def parse_gin(config_files=(), bindings=()) -> None:
  """Parses gin files and bindings; raises GinConfigError naming the culprit."""
  try:
    gin_files.parse_gin(config_files, bindings, bindings_flag="--gin_bindings")
  except InputError as e:
    raise GinConfigError(e.path, e.problem) from None


def configs_from_gin(image_set: str | None = None) -> dict:
  """Builds every configurable dataclass from the parsed gin config.

  Values are checked when the dataclasses are built (their __post_init__), so
  a binding of the right name but a bad value is reported here, as a GinConfigError.
  """
  try:
    configs = {"train": TrainConfig(), "data": data_lib.DataConfig(), "skip": skips_lib.SkipConfig(),
               "model": model_lib.NerfCastConfig()}
  except (ValueError, TypeError) as e:
    raise GinConfigError("--gin_configs/--gin_bindings", f"bad value in the gin config: {e}") from None
  if image_set is not None:
    configs["data"] = dataclasses.replace(configs["data"], image_set=image_set)
  return configs


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
  warmup = max(int(config.lr_warmup_steps), 1)
  decay = optax.exponential_decay(config.lr_init, max(config.max_steps - warmup, 1),
                                  config.lr_final / config.lr_init)
  schedule = optax.join_schedules([optax.linear_schedule(0.0, config.lr_init, warmup), decay], [warmup])
  adam = optax.adam(schedule, b1=config.adam_b1, b2=config.adam_b2, eps=config.adam_eps)
  if config.grad_max_norm:
    return optax.chain(optax.clip_by_global_norm(config.grad_max_norm), adam)
  return adam


def fit_to_scene(model_config, data: data_lib.SceneData):
  """Sets the model's box and background from the scene (fields it lacks are left alone).

  The box is the scene bounds' box enlarged about its centre by DataConfig.bounds_margin;
  the background is the colour the images were composited over.
  """
  names = {f.name for f in dataclasses.fields(model_config)}
  changes = {}
  if {"box_min", "box_max"} <= names:
    lo, hi = data.box()
    changes["box_min"], changes["box_max"] = tuple(map(float, lo)), tuple(map(float, hi))
  if "background_rgb" in names and data.has_masks:
    changes["background_rgb"] = tuple(map(float, data.config.background))
  return dataclasses.replace(model_config, **changes)


def init_model(model_config, num_images: int, reference_index: int, train_config: TrainConfig):
  """(model, optimizer) at their initial values, made by one jitted program.

  Built eagerly, every initializer and optimizer buffer is a program of its own (about 50
  small compiles: 5.5-5.8 s of a cold train or render process on 2 cores, against 3.8-4.4 s
  for the one program, which the persistent compilation cache then keeps for the next).
  The program runs once: compile_options.init_options picks its options by the values it
  writes (fast to compile at CPU sizes, fast to run at paper sizes)."""
  graphdefs = {}

  def build():
    model = model_lib.NerfCastModel(model_config, num_images, reference_index,
                                    rngs=nnx.Rngs(train_config.seed))
    optimizer = nnx.Optimizer(model, make_optimizer(train_config), wrt=nnx.Param)
    # The graphdefs are static: kept from the trace (jax.jit returns arrays only; a new
    # `build` per call, so every call traces and fills them).
    (graphdefs["model"], model_state), (graphdefs["opt"], opt_state) = nnx.split(model), nnx.split(optimizer)
    return model_state, opt_state

  lowered = jax.jit(build).lower()
  num_values = sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(lowered.out_info))
  model_state, opt_state = lowered.compile(compiler_options=compile_options.init_options(num_values))()
  return nnx.merge(graphdefs["model"], model_state), nnx.merge(graphdefs["opt"], opt_state)


class Trainer:
  """Model, optimizer, data and jitted step of one run (in-process API; main() wraps it)."""

  def __init__(self, scene_dir, *, run_dir=None, train_config: TrainConfig | None = None,
               model_config=None, data_config: data_lib.DataConfig | None = None,
               skip_config: skips_lib.SkipConfig | None = None, load_test: bool = True):
    self.config = train_config or TrainConfig()
    self.run_dir = Path(run_dir) if run_dir is not None else None
    base_model_config = model_config if model_config is not None else model_lib.NerfCastConfig()
    # The run keeps its visual hull (HULL_CACHE) so a resume or a render does not carve again;
    # it is written once the run folder is known to be this run's (save_hull_cache).
    self.data = data_lib.SceneData(scene_dir, data_config, load_test=load_test,
                                   hull_cache=self.run_dir / HULL_CACHE if self.run_dir else None)
    self.model_config, self.skips = skips_lib.apply_skips(base_model_config, self.data, skip_config)
    self.model_config = fit_to_scene(self.model_config, self.data)
    bounded = getattr(self.model_config, "bounded_box", self.data.bounded)
    if bounded != self.data.bounded:  # near/far follow the model's choice
      self.data.set_bounded(bounded)
    if getattr(self.model_config, "hull_normal_prior", False):
      if not self.model_config.reflections:  # no d': the prior would shape nothing the colour reads
        self.model_config = dataclasses.replace(self.model_config, hull_normal_prior=False)
        log.info("reflections off: no hull normal prior")
      elif self.data.hull is None:
        why = ("no visual hull (no masks, or DataConfig.hull_resolution = 0): predicted normals "
               "without the hull prior")
        self.model_config = dataclasses.replace(self.model_config, hull_normal_prior=False)
        log.warning("skip: %s", why)
        self.skips = [*self.skips, why]
      else:
        self.data.set_hull_normals(True)
    if self.data.hull_skip:
      self.skips = [*self.skips, self.data.hull_skip]
    self.mesh = sharding.make_mesh(self.config.num_devices)
    sharding.check_batch_size(self.config.batch_size, self.mesh)
    self.compute_dtype = jnp.dtype(self.config.compute_dtype)
    model, optimizer = init_model(self.model_config, self.data.num_images, self.data.reference_index,
                                  self.config)
    self.model_graphdef, model_state = nnx.split(model)
    self.opt_graphdef, opt_state = nnx.split(optimizer)
    self.state = sharding.replicate({"model": model_state, "opt": opt_state}, self.mesh)
    self.step = 0
    self.clocks = {"train_seconds": 0.0, "wall_seconds": 0.0}
    self.batches = data_lib.RayBatches(self.data, self.config.batch_size,
                                       local=sharding.local_batch_slice(self.config.batch_size))
    self._train_step = self._make_train_step()
    self._compiled_step = None  # compiled at the first step, for the steps the run has left
    self._render_chunk = None
    self._ckpt = None

  # ------------------------------------------------------------------ jitted step
  def _make_train_step(self):
    model_gd, opt_gd, model_config = self.model_graphdef, self.opt_graphdef, self.model_config
    compute_dtype = self.compute_dtype
    rep, batch_sh = sharding.replicated(self.mesh), sharding.batch_sharding(self.mesh)

    @functools.partial(jax.jit, in_shardings=(rep, batch_sh, rep), out_shardings=(rep, rep),
                       donate_argnums=0, compiler_options=compile_options.COMPILER_OPTIONS)
    def train_step(state, batch, rng):
      model = nnx.merge(model_gd, state["model"])
      optimizer = nnx.merge(opt_gd, state["opt"])

      def loss_fn(model):
        outputs = model(batch, rng=rng, train=True, compute_dtype=compute_dtype)
        return losses_lib.compute_losses(outputs, batch, model_config)

      (loss, stats), grads = nnx.value_and_grad(loss_fn, has_aux=True)(model)
      optimizer.update(model, grads)
      stats = dict(stats)
      stats["loss"] = loss
      stats["train_psnr"] = stats["psnr"]
      return {"model": nnx.state(model), "opt": nnx.state(optimizer)}, stats

    return train_step

  def lower_train_step(self, batch, rng):
    """The train step lowered for (state, batch, rng): jax.stages.Lowered."""
    return self._train_step.lower(self.state, batch, rng)

  def compile_train_step(self, batch, rng):
    """The train step compiled for these arguments, at -O0 when the steps left add up to at
    most compile_options.SMALL_RUN_FLOPS (XLA's cost estimate times the steps)."""
    lowered = self.lower_train_step(batch, rng)
    steps = max(self.config.max_steps - self.step, 1)
    return compile_level.compile_for_run(lowered, self.mesh.devices.flat[0].platform, steps,
                                         compile_options.SMALL_RUN_FLOPS)

  @property
  def model_state(self):
    return self.state["model"]

  def step_rng(self, step: int):
    return jax.random.fold_in(jax.random.key(self.config.seed), step)

  def train_step(self) -> dict:
    """One step on the next batch; returns the step's stats (device arrays)."""
    batch = sharding.global_batch(self.mesh, next(self.batches))
    rng = sharding.replicate(self.step_rng(self.step), self.mesh)
    if self._compiled_step is None:
      self._compiled_step = self.compile_train_step(batch, rng)
    self.state, stats = self._compiled_step(self.state, batch, rng)
    self.step += 1
    return stats

  # ------------------------------------------------------------------ evaluation
  def render_test(self, views=None) -> dict:
    test = self.data.test
    if self._render_chunk is None:
      self._render_chunk = render_views.make_render_chunk(self.model_graphdef, self.mesh, self.compute_dtype)
    idx = np.arange(len(test.names)) if views is None else np.asarray(views)
    rays = {k: v[idx] for k, v in test.rays.items()}
    return render_views.render_images(self._render_chunk, self.model_state, rays, self.mesh,
                                    self.config.render_chunk)

  def evaluate(self, views=None, *, lpips: bool = False) -> dict:
    """Mean test-view metrics (in display sRGB, [0, 1]) over `views` (default all)."""
    test = self.data.test
    idx = np.arange(len(test.names)) if views is None else np.asarray(views)
    pred = self.render_test(idx)["rgb"]
    space = self.data.config.color_space
    per_image = eval_metrics.image_metrics(render_views.to_display(pred, space), render_views.to_display(test.rgb[idx], space), lpips=lpips)
    return {k: float(np.mean(v)) for k, v in per_image.items()}

  # ------------------------------------------------------------------ checkpoints
  def checkpoint_manager(self) -> ocp.CheckpointManager:
    if self._ckpt is None:
      options = ocp.CheckpointManagerOptions(max_to_keep=self.config.keep_checkpoints,
                                             enable_async_checkpointing=False, create=True)
      self._ckpt = ocp.CheckpointManager((self.run_dir / "checkpoints").absolute(), options=options)
    return self._ckpt

  def save(self) -> None:
    pure = nnx.to_pure_dict(nnx.State({"model": self.state["model"], "opt": self.state["opt"]}))
    meta = {"step": self.step, "data": self.batches.state(), "clocks": self.clocks}
    mgr = self.checkpoint_manager()
    if mgr.latest_step() == self.step:
      return
    mgr.save(self.step, args=ocp.args.Composite(state=ocp.args.StandardSave(pure),
                                                 meta=ocp.args.JsonSave(meta)), force=True)
    mgr.wait_until_finished()
    log.info("checkpoint saved at step %d", self.step)

  def restore(self, step: int | None = None) -> bool:
    """Restores the latest (or given) checkpoint; False if there is none."""
    mgr = self.checkpoint_manager()
    if step is not None and step not in mgr.all_steps():
      raise InputError(self.run_dir / "checkpoints", f"no checkpoint of step {step} "
                                                     f"(saved steps: {sorted(mgr.all_steps()) or 'none'})")
    step = mgr.latest_step() if step is None else step
    if step is None:
      return False
    target = nnx.to_pure_dict(nnx.State({"model": self.state["model"], "opt": self.state["opt"]}))
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
    restored = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                         meta=ocp.args.JsonRestore()))
    state = nnx.State({"model": self.state["model"], "opt": self.state["opt"]})
    nnx.replace_by_pure_dict(state, restored["state"])
    self.state = sharding.replicate({"model": state["model"], "opt": state["opt"]}, self.mesh)
    meta = restored["meta"]
    self.step = int(meta["step"])
    self.batches.restore(meta["data"])
    self.clocks = {k: float(v) for k, v in meta["clocks"].items()}
    log.info("restored checkpoint of step %d", self.step)
    return True

  @classmethod
  def from_run(cls, run_dir, scene_dir, *, num_devices=None, step=None) -> Trainer:
    """Rebuilds a run's trainer from its saved gin config and restores a checkpoint."""
    run_dir = Path(run_dir)
    config_path = run_dir / "config_all.gin"
    if not config_path.exists():
      raise InputError(config_path, "not a nerfcast run folder (no saved gin config)")
    try:
      info = json.loads((run_dir / RUN_INFO).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
      raise InputError(run_dir / RUN_INFO, f"cannot read the run's info ({e})") from None
    # The run's bindings are read into the configs and then cleared: a caller in the same
    # process (a sweep's evaluation, a report) would otherwise build its own NerfCastConfig()
    # with this run's values as defaults.
    parse_gin([config_path])
    try:
      train_config = TrainConfig()
      if num_devices is not None:
        train_config = dataclasses.replace(train_config, num_devices=num_devices)
      data_config = dataclasses.replace(data_lib.DataConfig(), image_set=info.get("image_set"))
      trainer = cls(scene_dir, run_dir=run_dir, train_config=train_config, data_config=data_config)
    finally:
      gin.clear_config()
    if not trainer.restore(step):
      raise InputError(run_dir / "checkpoints", "run has no checkpoint")
    trainer.data.save_hull_cache()
    return trainer


# ---------------------------------------------------------------------- metrics log


def read_metrics(path: Path) -> list[dict]:
  if not path.exists():
    return []
  with open(path, newline="") as f:
    return list(csv.DictReader(f))


def write_metrics(path: Path, rows: list[dict]) -> None:
  buf = io.StringIO()
  writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore")
  writer.writeheader()
  for row in rows:
    writer.writerow({k: row.get(k, "") for k in CSV_FIELDS})
  atomic_write_text(path, buf.getvalue())


def plot_metrics(rows: list[dict], path: Path, title: str = "") -> None:
  """Test PSNR against training seconds and against steps (matplotlib, Agg)."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  rows = [r for r in rows if r.get("test_psnr") not in ("", None)]
  if not rows:
    return
  fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
  for ax, key, label in ((axes[0], "train_seconds", "training seconds"), (axes[1], "step", "steps")):
    ax.plot([float(r[key]) for r in rows], [float(r["test_psnr"]) for r in rows], "o-")
    ax.set_xlabel(label)
    ax.set_ylabel("test PSNR (dB)")
    ax.grid(alpha=0.3)
  fig.suptitle(title)
  fig.tight_layout()
  with atomic_path(path) as tmp:
    fig.savefig(tmp, dpi=100, format="png")
  plt.close(fig)


# ---------------------------------------------------------------------- the run

RUN_INFO = "run_info.json"
HULL_CACHE = "hull.npz"  # the run's visual hull (nerfcast.hull.write_cache), beside the checkpoints
# run_info entries a checkpoint's shapes and meaning depend on; a resume must not change them.
RESUME_KEYS = ("image_set", "num_train_images", "reference_index", "optimizer", "model_config")


def run_info(trainer: Trainer, scene_dir) -> dict:
  """What run_info.json records about a run (see the module doc)."""
  model_config = trainer.model_config
  return {"scene": str(scene_dir), "image_set": trainer.data.config.image_set, "skips": trainer.skips,
          "devices": [str(d) for d in trainer.mesh.devices.reshape(-1)], "processes": jax.process_count(),
          "num_train_images": trainer.data.num_images, "reference_index": trainer.data.reference_index,
          "optimizer": {"grad_max_norm": repr(trainer.config.grad_max_norm)},
          "model_config_class": type(model_config).__name__,
          "model_config": {k: repr(v) for k, v in dataclasses.asdict(model_config).items()}}


def _differences(saved, now, label: str) -> list[str]:
  """'label: run has X, now Y' for each entry that differs (dicts compared entry by entry)."""
  if isinstance(saved, dict) and isinstance(now, dict):
    return [d for key in sorted(set(saved) | set(now))
            for d in _differences(saved.get(key, "(unset)"), now.get(key, "(unset)"), f"{label}.{key}")]
  return [] if saved == now else [f"{label}: run has {saved}, now {now}"]


def check_resume_config(run_dir: Path, info: dict) -> None:
  """Refuses to resume a run with another model or data config, naming what differs.

  Runs without a checkpoint (nothing to resume) or a run_info.json pass;
  entries an older run did not record are not compared.
  """
  path, checkpoints = run_dir / RUN_INFO, run_dir / "checkpoints"
  if not path.exists() or not checkpoints.is_dir() or not any(p.name.isdigit() for p in checkpoints.iterdir()):
    return
  try:
    saved = json.loads(path.read_text())
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise InputError(path, f"cannot read the run's saved config ({e}); use a new --out") from None
  labels = {"model_config": info["model_config_class"], "optimizer": "TrainConfig"}
  differ = [d for key in RESUME_KEYS if key in saved
            for d in _differences(saved[key], info[key], labels.get(key, key))]
  if differ:
    raise InputError(run_dir, "cannot resume: this config differs from the run's saved one ("
                     + "; ".join(differ) + "); use a new --out, or the run's own config (config.gin)")


def train(scene_dir, run_dir, *, image_set: str | None = None, progress: bool = True,
          overwrite: bool = False) -> dict:
  """A full run from the parsed gin config; resumes from run_dir's checkpoints if present.

  Returns the final test metrics (empty without test frames, or when a SIGTERM stopped
  the run: it then writes a checkpoint after the step under way and returns).
  """
  with StopFlag() as stop:
    return _train(scene_dir, run_dir, image_set, progress, stop, overwrite)


def _train(scene_dir, run_dir, image_set, progress, stop: StopFlag, overwrite: bool = False) -> dict:
  run_dir = Path(run_dir)
  configs = configs_from_gin(image_set)
  data_config = configs["data"]
  if run_dir.exists() and not run_dir.is_dir():
    raise InputError(run_dir, "run folder path is a file; choose another --out")
  trainer = Trainer(scene_dir, run_dir=run_dir, data_config=data_config, train_config=configs["train"],
                    model_config=configs["model"], skip_config=configs["skip"])
  config = trainer.config
  info = run_info(trainer, scene_dir)
  # A resumed run must be the same run: compare before anything in run_dir is touched.
  check_resume_config(run_dir, info)
  # New, empty, or a run (its RUN_INFO, written first): never write over someone else's files.
  # Checked by process 0 only: the others may already see its first files in a shared folder.
  if jax.process_index() == 0:
    check_output_dir(run_dir, RUN_INFO, overwrite, overwrite_does="write into it")
  run_dir.mkdir(parents=True, exist_ok=True)
  atomic_write_text(run_dir / RUN_INFO, json.dumps(info, indent=1))
  trainer.data.save_hull_cache()
  resumed = trainer.restore()
  atomic_write_text(run_dir / "config.gin", gin.operative_config_str())
  atomic_write_text(run_dir / "config_all.gin", gin.config_str())
  metrics_path = run_dir / "metrics.csv"
  # Rows written after the checkpoint we resumed from belong to the lost future: drop them.
  rows = [r for r in read_metrics(metrics_path) if resumed and int(r["step"]) <= trainer.step]
  has_test = trainer.data.test is not None
  eval_views = None
  if has_test and config.eval_views is not None:
    eval_views = np.linspace(0, len(trainer.data.test.names) - 1, min(config.eval_views, len(trainer.data.test.names))).round().astype(int)

  wall_start = time.perf_counter() - trainer.clocks["wall_seconds"]
  last = {"train_loss": float("nan"), "train_psnr": float("nan")}

  def record(final: bool) -> dict:
    trainer.clocks["wall_seconds"] = time.perf_counter() - wall_start
    row = {"step": trainer.step, **{k: f"{v:.3f}" for k, v in trainer.clocks.items()},
           "train_loss": f"{last['train_loss']:.6g}", "train_psnr": f"{last['train_psnr']:.4f}"}
    result = {}
    if has_test and (config.eval_at_end or not final):
      result = trainer.evaluate(None if final else eval_views, lpips=final and config.eval_lpips)
      row.update({f"test_{k}": f"{v:.5f}" for k, v in result.items()})
    if rows and int(rows[-1]["step"]) == trainer.step:
      rows.pop()
    rows.append(row)
    write_metrics(metrics_path, rows)
    plot_metrics(rows, run_dir / "psnr_vs_time.png", f"{Path(scene_dir).name}: {run_dir.name}")
    return result

  bar = tqdm(total=config.max_steps, initial=trainer.step, desc="train", disable=not progress,
             dynamic_ncols=True, mininterval=1.0)
  stopped = _train_loop(trainer, config, bar, record, last, wall_start, eval_views, stop)
  bar.close()
  if stopped:  # SIGTERM: checkpointed; the next start resumes from it (no final eval)
    trainer.clocks["wall_seconds"] = time.perf_counter() - wall_start
    trainer.save()
    log.warning("SIGTERM: wrote checkpoint at step %d; exiting", trainer.step)  # shown at any log level
    return {}
  final_metrics = record(final=True)
  trainer.save()
  if final_metrics:
    log.info("final test metrics at step %d: %s", trainer.step, final_metrics)
  return final_metrics


def _train_loop(trainer, config, bar, record, last, wall_start, eval_views, stop) -> bool:
  """Steps until max_steps, the clock budget or a SIGTERM (then True); `last` is updated in place."""
  rays_per_s = 0.0
  while trainer.step < config.max_steps:
    if config.max_train_seconds is not None and trainer.clocks["train_seconds"] >= config.max_train_seconds:
      log.info("training clock budget of %.0f s reached at step %d", config.max_train_seconds, trainer.step)
      break
    t0 = time.perf_counter()
    stats = trainer.train_step()
    if trainer.step % config.log_every == 0 or trainer.step == config.max_steps:
      stats = jax.device_get(stats)
      last.update(train_loss=float(stats["loss"]), train_psnr=float(stats["train_psnr"]))
      if not np.isfinite(last["train_loss"]):
        raise FloatingPointError(f"loss is {last['train_loss']} at step {trainer.step}")
    else:
      jax.block_until_ready(stats["loss"])
    dt = time.perf_counter() - t0
    trainer.clocks["train_seconds"] += dt
    rays_per_s = config.batch_size / dt if rays_per_s == 0 else 0.9 * rays_per_s + 0.1 * config.batch_size / dt
    bar.update(1)
    bar.set_postfix(loss=f"{last['train_loss']:.4f}", psnr=f"{last['train_psnr']:.2f}", rays_s=f"{rays_per_s:.0f}")
    if config.eval_every and trainer.step % config.eval_every == 0 and trainer.step < config.max_steps:
      result = record(final=False)
      if result:
        bar.write(f"step {trainer.step}: test " + " ".join(f"{k}={v:.4f}" for k, v in result.items()))
    if config.checkpoint_every and trainer.step % config.checkpoint_every == 0:
      trainer.clocks["wall_seconds"] = time.perf_counter() - wall_start
      trainer.save()
    if stop.agreed():
      return True
  return False


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m nerfcast.train", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--scene", required=True, help="scene folder (eval scene format)")
  parser.add_argument("--out", required=True, help="run folder (resumed if it holds checkpoints)")
  parser.add_argument("--overwrite", action="store_true",
                      help="write into an existing --out that is not a run folder (files of the same name are replaced)")
  parser.add_argument("--gin_configs", nargs="*", default=[], help="gin config files, in order")
  parser.add_argument("--gin_bindings", nargs="*", default=[], help="extra bindings, e.g. 'TrainConfig.max_steps = 10'")
  parser.add_argument("--image_set", default=None,
                      help="fit an extra_images set of the training frames (e.g. relit_gt) instead of their own images")
  parser.add_argument("--no_progress", action="store_true", help="no tqdm bar")
  parser.add_argument("--coordinator", default=None, help="host:port for jax.distributed (multi-host)")
  parser.add_argument("--num_processes", type=int, default=None)
  parser.add_argument("--process_id", type=int, default=None)
  args = parser.parse_args(argv)
  logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
  logging.getLogger("absl").setLevel(logging.WARNING)
  if args.coordinator:
    jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)

  def run():
    parse_gin(args.gin_configs, args.gin_bindings)
    print(json.dumps(train(args.scene, args.out, image_set=args.image_set, progress=not args.no_progress,
                           overwrite=args.overwrite)))

  return run_cli(run)


if __name__ == "__main__":
  sys.exit(main())
