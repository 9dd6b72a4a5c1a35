"""A sweep's tables and report.html, from the job folders launch.sweep leaves.

Per job `OUT/<scene>/<key>/`: job.json (what it is), eval/results.json (its scores),
run/run_info.json (the skips that fired), run/metrics.csv (PSNR against seconds),
render/turntable.mp4, relit/ (the relit training views). Seeds of one method are
merged into one row, mean and spread (eval.tables); failures come from
OUT/sweep_status.json. Everything goes to OUT/tables/, each file atomically.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import subprocess
import textwrap
from html import escape
from pathlib import Path

import numpy as np

from eval import cli as eval_cli
from eval import imageio
from eval import report as report_lib
from eval import scene as scene_lib
from eval.atomic import atomic_path, atomic_write_text
from eval.errors import InputError

METRIC_KEYS = ("psnr", "ssim", "lpips")
SAMPLE_INPUTS = 3


@dataclasses.dataclass
class JobRecord:
  folder: Path
  job: dict
  results: dict | None

  @property
  def label(self) -> str:
    return self.job["label"]

  @property
  def seed(self) -> int:
    return int(self.job.get("seed", 0))

  @property
  def scene_name(self) -> str:
    return self.folder.parent.name

  def run_file(self, name: str) -> Path:
    return self.folder / "run" / name


def collect(out: Path) -> list[JobRecord]:
  """Every job folder of the sweep (finished or not), in plan order."""
  records = []
  for job_file in sorted(out.glob("*/*/job.json")):
    results_file = job_file.parent / "eval" / "results.json"
    results = eval_cli.load_results(results_file) if results_file.exists() else None
    records.append(JobRecord(job_file.parent, json.loads(job_file.read_text()), results))
  return sorted(records, key=lambda r: (r.scene_name, r.job.get("order", 0), r.label, r.seed))


def merged_results(records: list[JobRecord]) -> list[dict]:
  """One results dict per scene; each method's mean is over its seeds, listed in "seeds"."""
  scenes: dict[str, dict] = {}
  for r in records:
    if r.results is None:
      continue
    # Named after the job folders' scene: two folders may hold scenes of one scene.json name.
    merged = scenes.setdefault(r.scene_name, {**r.results, "methods": {},
                                              "scene": {**r.results["scene"], "name": r.scene_name}})
    for method, res in r.results["methods"].items():
      entry = merged["methods"].setdefault(method, {"predictions": res.get("predictions"), "seeds": []})
      entry["seeds"].append({"seed": r.seed, **{k: res["mean"].get(k) for k in METRIC_KEYS}})
  for merged in scenes.values():
    for entry in merged["methods"].values():
      entry["mean"] = {k: _mean([s[k] for s in entry["seeds"]]) for k in METRIC_KEYS}
  return list(scenes.values())


def _mean(values):
  values = [v for v in values if v is not None]
  return float(np.mean(values)) if values else None


# ---------------------------------------------------------------------- figures


def image_grid(scene_records: list[JobRecord], path: Path) -> Path | None:
  """The paper's figure layout for one scene: reference and sample inputs, the same views
  relit (when a job relit them), then on test view 0 each method and the ground truth."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  first = scene_records[0]
  scene = scene_lib.load_scene(first.job["scene"], require_test=True)
  train = scene_lib.load_split(scene, "train", color_space="srgb")
  samples = _sample_views(len(train.names), scene.reference_index)
  top = [("reference", train.images[scene.reference_index])]
  top += [(f"input {train.names[k]}", train.images[k]) for k in samples]
  relit = next((r.folder / "relit" for r in scene_records if (r.folder / "relit" / "scene.json").exists()), None)
  if relit is not None:
    relit_split = scene_lib.load_split(scene_lib.load_scene(relit), "train", color_space="srgb")
    top += [(f"relit {relit_split.names[k]}", relit_split.images[k]) for k in samples]
  test = scene_lib.load_split(scene, "test", color_space="srgb")
  bottom = []
  for r in scene_records:
    pred = Path(next(iter(r.results["methods"].values()))["predictions"]) if r.results else None
    if pred is not None and r.seed == scene_records[0].seed and (pred / f"{test.names[0]}.png").exists():
      bottom.append((r.label, imageio.read_image(pred / f"{test.names[0]}.png")[..., :3]))
  bottom.append((f"ground truth {test.names[0]}", test.images[0]))
  cols = max(len(top), len(bottom))
  fig, axes = plt.subplots(2, cols, figsize=(1.9 * cols, 5.0), squeeze=False, layout="constrained")
  for row, cells in zip(axes, (top, bottom)):
    for ax, cell in zip(row, cells + [None] * (cols - len(cells))):
      ax.axis("off")
      if cell is not None:
        ax.imshow(np.clip(cell[1], 0, 1), interpolation="nearest")
        ax.set_title(textwrap.fill(cell[0], 20), fontsize=7)
  fig.suptitle(f"{scene.name} ({scene.material_class}): inputs (top), test view predictions (bottom)", fontsize=9)
  _save(fig, path)
  plt.close(fig)
  return path


def _sample_views(count: int, reference: int) -> list[int]:
  others = [k for k in range(count) if k != reference]
  picks = np.linspace(0, len(others) - 1, min(SAMPLE_INPUTS, len(others))).round().astype(int)
  return [others[i] for i in picks] if others else []


def psnr_curves(scene_records: list[JobRecord], path: Path) -> Path | None:
  """Test PSNR against training seconds, one colour per method (every seed drawn);
  methods without training (the floor) as a dashed level."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, ax = plt.subplots(figsize=(7, 4))
  colours, drawn = {}, False
  for r in scene_records:
    label = None if r.label in colours else r.label  # one legend entry per method, not per seed
    colour = colours.setdefault(r.label, f"C{len(colours) % 10}")
    rows = _metric_rows(r.run_file("metrics.csv"))
    if rows:
      ax.plot([x for x, _ in rows], [y for _, y in rows], "o-", color=colour, label=label, ms=3, lw=1)
      drawn = True
    elif r.results:
      psnr = next(iter(r.results["methods"].values()))["mean"]["psnr"]
      ax.axhline(psnr, color=colour, ls="--", lw=1, label=label)
      drawn = True
  if not drawn:
    plt.close(fig)
    return None
  ax.set_xlabel("training seconds")
  ax.set_ylabel("test PSNR (dB)")
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7)
  ax.set_title(f"{scene_records[0].scene_name}: test PSNR against training seconds")
  fig.tight_layout()
  _save(fig, path)
  plt.close(fig)
  return path


def _metric_rows(path: Path) -> list[tuple[float, float]]:
  if not path.exists():
    return []
  with open(path, newline="") as f:
    return [(float(r["train_seconds"]), float(r["test_psnr"])) for r in csv.DictReader(f)
            if r.get("test_psnr") not in ("", None)]


def _save(fig, path: Path) -> None:
  with atomic_path(path) as tmp:
    fig.savefig(tmp, dpi=100, format="png")


def webm(mp4: Path, path: Path) -> Path:
  """The video re-encoded as VP9 WebM (every browser plays it; H.264 needs licensed codecs)."""
  import imageio_ffmpeg
  with atomic_path(path) as tmp:
    proc = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", "-i", str(mp4),
                           "-c:v", "libvpx-vp9", "-b:v", "0", "-crf", "32", "-an", "-f", "webm", str(tmp)],
                          capture_output=True, text=True)
    if proc.returncode:
      raise InputError(mp4, f"cannot re-encode the video: {proc.stderr.strip()[-300:]}")
  return path


# ---------------------------------------------------------------------- sections


def skips_html(records: list[JobRecord]) -> str:
  """Every skip that fired, per job (from its run_info.json)."""
  rows = []
  for r in records:
    info_path = r.run_file("run_info.json")
    skips = json.loads(info_path.read_text()).get("skips", []) if info_path.exists() else []
    rows += [(r.scene_name, r.label, r.seed, s) for s in skips]
  if not rows:
    return "<p>No skip fired in any job.</p>"
  trs = "".join(f"<tr><td>{escape(a)}</td><td>{escape(b)}</td><td>{c}</td><td>{escape(d)}</td></tr>"
                for a, b, c, d in rows)
  return f'<table class="skips"><tr><th>Scene</th><th>Method</th><th>Seed</th><th>Skip</th></tr>{trs}</table>'


def failures_html(out: Path) -> str | None:
  status_file = out / "sweep_status.json"
  if not status_file.exists():
    return None
  failed = {n: j for n, j in json.loads(status_file.read_text())["jobs"].items() if j["state"] == "failed"}
  if not failed:
    return None
  items = "".join(f"<li><b>{escape(n)}</b> after {j['attempts']} attempt(s): <pre>{escape(j['error'] or '')}</pre></li>"
                  for n, j in failed.items())
  return f'<ul class="failures">{items}</ul>'


def write_tables_and_report(out: Path, *, turntable: str | None = None, title: str | None = None,
                            notes=(), annotate=None) -> Path | None:
  """OUT/tables/{table.md,csv,tex}, scenes/<scene>.json and report.html; the table.md path.

  annotate(results) -> more notes for the page, from the merged results."""
  out = Path(out)
  records = collect(out)
  results = merged_results(records)
  tables = out / "tables"
  failures = failures_html(out)
  if not results:
    print(f"no finished jobs under {out}")
    return None
  scene_files = []
  for res in results:
    path = tables / "scenes" / f"{res['scene']['name']}.json"
    atomic_write_text(path, json.dumps(res, indent=1))
    scene_files.append(path)
  # tables/ is the sweep's own folder (its scenes/ written just above): --overwrite writes into it.
  code = eval_cli.main(["--combine", *map(str, scene_files), "--out", str(tables), "--overwrite"])
  if code:
    raise InputError(tables, "eval could not combine the sweep's results")
  figures, videos, missing = [], [], []
  for res in results:
    name = res["scene"]["name"]
    try:
      scene_figures, scene_videos = _scene_figures(tables, name, [r for r in records if r.scene_name == name],
                                                   turntable)
    except (InputError, OSError) as e:  # e.g. the scene folder moved since: the tables still stand
      missing.append(f"figures of scene {name} left out: {e}")
      continue
    figures += scene_figures
    videos += scene_videos
  sections = [("Skips that fired", skips_html(records))]
  if failures:
    sections.insert(0, ("Failed jobs", failures))
  settings = json.loads((out / "sweep.json").read_text()) if (out / "sweep.json").exists() else {}
  done = sum(r.results is not None for r in records)
  notes = [f"{done} of {len(records)} started jobs finished; protocol {settings.get('protocol', '?')}; "
           f"nerfcast configs {settings.get('base_configs', '?')} {settings.get('bindings', '')}", *notes,
           *(annotate(results) if annotate else ()), *missing]
  report_lib.write_report(tables / "report.html", title or f"sweep {out.name}", results, figures, notes,
                          sections, videos)
  return tables / "table.md"


def _scene_figures(tables: Path, name: str, scene_records: list[JobRecord], turntable: str | None):
  """(figures, videos) of one scene: its image grid, PSNR curves and turntable."""
  grid = image_grid([r for r in scene_records if r.results], tables / "grids" / f"{name}.png")
  figures = [(f"{name}: reference and sample inputs, relit inputs; each method and the ground truth", grid)]
  curves = psnr_curves(scene_records, tables / "curves" / f"{name}.png")
  if curves:
    figures.append((f"{name}: test PSNR against training seconds per method", curves))
  video = _turntable(scene_records, turntable)
  videos = []
  if video is not None:
    videos.append((f"{name}: turntable of {video[0].label} (seed {video[0].seed})",
                   webm(video[1], tables / "videos" / f"{name}.webm")))
  return figures, videos


def _turntable(scene_records: list[JobRecord], method: str | None):
  """(record, turntable.mp4) of the chosen method (lowest seed), or of the first job that has one."""
  for r in scene_records:
    mp4 = r.folder / "render" / "turntable.mp4"
    if mp4.exists() and (method is None or r.label == method):
      return r, mp4
  return None
