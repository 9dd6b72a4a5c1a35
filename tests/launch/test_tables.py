"""launch.tables: the rows of Tables 1, 3 and 5, input checks, and a tiny Table 1 end to end
(a 32 px datagen scene, the shipped relighting model at 2 sampler steps, 4 nerfcast steps,
one seed) through launch.sweep, eval.tables and the report. The spread over seeds is
eval.tables' (tests/eval/test_tables_cli.py::test_spread_over_seeds)."""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from eval import toy_scene
from launch import sweep, tables

ROOT = Path(__file__).resolve().parents[2]
GIN = [str(ROOT / "gin_configs/nerfcast/cpu_small.gin"), str(ROOT / "gin_configs/nerfcast/test_tiny.gin")]
# One test-view evaluation (the last step's: a point per method on the PSNR-against-seconds
# plot) and one checkpoint per run: the test is about the table's plumbing.
TINY = ["TrainConfig.max_steps = 4", "TrainConfig.batch_size = 64", "TrainConfig.eval_every = 4",
        "TrainConfig.checkpoint_every = 4", "TrainConfig.eval_lpips = False", "TrainConfig.num_devices = 1"]


def test_rows_of_the_three_tables():
  scenes = [Path("s/b"), Path("s/a")]
  t1 = tables.plan_table(1, scenes, [0, 1], tables.CHECKPOINT, 20)
  assert len(t1) == 2 * (4 * 2 + 1)  # four trained rows x two seeds, the floor once, per scene
  by_slug = {j.slug: j for j in t1 if j.scene.name == "a" and j.seed == 0}
  assert by_slug["raw-appearance"].variant == "appearance_embedding" and by_slug["raw-appearance"].image_set is None
  assert by_slug["raw-none"].variant == "no_embedding"
  assert by_slug["ours"].variant == "full" and by_slug["ours"].relight_checkpoint == str(tables.CHECKPOINT)
  assert by_slug["oracle"].image_set == "relit_gt" and by_slug["oracle"].relight_checkpoint is None
  assert by_slug["nearest"].variant == sweep.NEAREST_VIEW
  assert [j.scene.name for j in t1][:1] == ["a"] and len({j.key for j in t1 if j.scene.name == "a"}) == 9
  t3 = tables.plan_table(3, scenes, [0], tables.CHECKPOINT, 20)
  # N views relit jointly, each group also holds the reference: relight's group size is N + 1.
  assert [(j.method, j.relight_group_size) for j in t3 if j.scene.name == "a"] == [
      ("ours, N = 1", 2), ("ours, N = 2", 3), ("ours, N = 4", 5), ("ours, N = 8", 9)]
  t5 = tables.plan_table(5, scenes, [0], tables.CHECKPOINT, 20)
  assert {j.image_set for j in t5} == {"relit_perturbed"}
  assert [j.variant for j in t5 if j.scene.name == "a"] == ["no_embedding", "appearance_embedding", "full"]


def test_every_row_label_reaches_eval_whole(tmp_path):
  # The sweep hands eval.cli `--pred LABEL=FOLDER`; Table 3's labels hold '=' themselves.
  from eval.cli import parse_pred  # noqa: PLC0415
  for table in (1, 3, 5):
    for job in tables.plan_table(table, [tmp_path], [0], tables.CHECKPOINT, 20):
      assert parse_pred(f"{job.label}={tmp_path}") == (job.label, tmp_path), job.label


def test_a_scene_without_the_needed_set_is_refused_first(tmp_path):
  toy_scene.write_toy_scene(tmp_path / "toy", num_train=3, num_test=1, size=16)
  out = tmp_path / "t5"
  proc = subprocess.run([sys.executable, "-m", "launch.tables", "--table", "5", "--scenes", str(tmp_path / "toy"),
                         "--out", str(out), "--backend", "local"], capture_output=True, text=True)
  assert proc.returncode == 2 and "scene.json" in proc.stderr and "'relit_perturbed'" in proc.stderr
  assert "Traceback" not in proc.stderr and not out.exists()


def test_a_turntable_of_one_frame_is_refused(tmp_path, capsys):
  assert tables.main(["--table", "1", "--out", str(tmp_path / "t"), "--turntable_frames", "1"]) == sweep.BAD_INPUT
  assert "--turntable_frames" in capsys.readouterr().err and not (tmp_path / "t").exists()


def test_claims_say_which_orderings_hold():
  res = {"scene": {"name": "a", "material_class": "shiny"}, "protocol": {"name": "full"},
         "methods": {"shading emb. (relit_perturbed)": {"mean": {"psnr": 20.0}},
                     "no embedding (relit_perturbed)": {"mean": {"psnr": 21.0}},
                     "appearance emb. (relit_perturbed)": {"mean": {"psnr": 19.0}}}}
  text = tables.claims_markdown(5, [res], (1, 2))
  assert "shiny: shading >= none: does NOT hold (shading emb. (relit_perturbed) 20.00 vs" in text
  assert "shiny: none > appearance: holds" in text


@pytest.mark.slow
def test_tiny_table_1_end_to_end(tmp_path):
  if os.environ.get("CI") != "true":
    pytest.importorskip("mitsuba", reason="datagen's renderer (mitsuba) is not installed")
  import datagen
  scene = tmp_path / "shiny"
  datagen.builtin_scene("shiny_demo", scene, size=64, num_train=4, num_test=2, spp=4,  # the model serves 64 px
                        extra_sets=("relit_gt", "relit_perturbed"))
  out = tmp_path / "t1"
  argv = [sys.executable, "-m", "launch.tables", "--table", "1", "--scenes", str(scene), "--seeds", "0",
          "--out", str(out), "--backend", "local", "--relight_steps", "2", "--turntable_frames", "4",
          "--gin_configs", *GIN,
          "--gin_bindings", *TINY]
  # The five jobs compile the same tiny programs: the pytest run's persistent compilation cache
  # (the root conftest.py; every job's process inherits it) compiles them once.
  proc = subprocess.run(argv, capture_output=True, text=True, timeout=3000)
  assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
  table = (out / "tables" / "table.md").read_text()
  for row in tables.rows_of(1):
    assert f"| {row.method} |" in table, row.method
  rows = list(csv.DictReader(open(out / "tables" / "table.csv")))
  ours = next(r for r in rows if r["scene"] == "mean" and r["method"].startswith("ours"))
  assert ours["seeds"] == "0" and float(ours["psnr"]) > 0
  assert "multicolumn{3}{c}{Shiny}" in (out / "tables" / "table.tex").read_text()
  assert "ours beats the floor" in (out / "tables" / "claims.md").read_text()
  # The relit inputs came from the relighting model; the oracle and ours kept their embeddings.
  ours_dir = out / "shiny" / "ours-s0"
  relight = json.loads((ours_dir / "relit" / "scene.json").read_text())["provenance"]["relight"]
  # ... guided by the job's own reconstruction of the raw views (appearance emb.), rendered at them.
  assert relight["prior"] == str(ours_dir / "prior" / "render" / "train_preds")
  assert sorted(p.stem for p in Path(relight["prior"]).glob("*.png")) == [f"train_{k:03d}" for k in range(4)]
  assert "appearance_embedding" in json.loads((ours_dir / "prior" / "run_info.json").read_text())["model_config"]["appearance"]
  for slug in ("ours-s0", "oracle-s0"):
    info = json.loads((out / "shiny" / slug / "run" / "run_info.json").read_text())
    assert "shading_embedding" in info["model_config"]["appearance"]
    assert not any(s.startswith(("appearance", "cast_reflections")) for s in info["skips"])
  report = (out / "tables" / "report.html").read_text()
  assert report.count("<img ") == 2  # the scene's grid (inputs, relit inputs, methods) and PSNR curves
  assert "data:video/webm;base64," in report and "Table 1" in report
  # Rerun: every job is finished, nothing starts again.
  again = subprocess.run(argv, capture_output=True, text=True, timeout=600)
  assert again.returncode == 0 and "5 jobs (5 already finished)" in again.stdout
