"""bench/bench_nerfcast.py's own folder: an existing folder of other files is refused (no model is trained here)."""
import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bench():
  spec = importlib.util.spec_from_file_location("bench_nerfcast", ROOT / "bench" / "bench_nerfcast.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def _files(folder):
  return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_an_existing_out_of_other_files_is_refused_unless_overwrite(bench, tmp_path, capsys):
  other = tmp_path / "notes"
  other.mkdir()
  (other / "psnr_vs_time.csv").write_text("someone else's table\n")
  before = _files(other)
  rc = bench.main(["--out", str(other), "--scenes", "nope"])  # refused before any scene or model
  err = capsys.readouterr().err
  assert rc == 2 and "Traceback" not in err
  assert str(other) in err and bench.MARKER in err and "--overwrite" in err
  assert _files(other) == before
  # A file where the folder should be: refused too.
  (tmp_path / "file").write_text("x")
  assert bench.main(["--out", str(tmp_path / "file")]) == 2
  # The bench's own folder (a new one, or one it marked) is accepted, as is another with --overwrite.
  ours = tmp_path / "ours"
  bench.claim_out(ours, False, ["--out", str(ours)])
  assert json.loads((ours / bench.MARKER).read_text())["command"] == ["--out", str(ours)]
  bench.claim_out(ours, False, [])
  bench.claim_out(other, True, [])
  assert (other / bench.MARKER).is_file() and (other / "psnr_vs_time.csv").read_text() == "someone else's table\n"


def test_rules_are_selected_by_name_and_every_rule_fires_on_its_scene_s_image_set(bench):
  names = [r[0] for r in bench.SKIP_RULES]
  assert [r[0] for r in bench.selected_rules([])] == names
  assert [r[0] for r in bench.selected_rules(["normal field"])] == ["lit differently: no normal field"]
  assert [r[0] for r in bench.selected_rules(["no embeddings", "box"])] == [
      n for n in names if "no embeddings" in n or "box" in n]
  with pytest.raises(SystemExit, match="matches no rule"):
    bench.selected_rules(["no such rule"])
  # Every rule's scene is one the bench can make, fitted on an image set it knows.
  for rule in bench.SKIP_RULES:
    assert rule[1] in bench.BUILTIN_OF and rule[1] in bench.IMAGE_SET_OF, rule
  # shinyraw is shiny_demo's own (raw) views: the same rendered folder as "shiny".
  assert bench.BUILTIN_OF["shinyraw"] == bench.BUILTIN_OF["shiny"] and bench.IMAGE_SET_OF["shinyraw"] is None


def test_seconds_to_reach_interpolates_between_budget_points(bench):
  # Part 4's "seconds saved": a run at 20 dB after 30 s and 26 dB after 60 s reaches 23 dB
  # half-way between (45 s), 10 dB a third of the way from 0 dB at 0 s (15 s), 27 dB never.
  rows = [{"train_seconds": 30.0, "psnr": 20.0}, {"train_seconds": 60.0, "psnr": 26.0}]
  assert bench.seconds_to_reach(rows, 23.0) == pytest.approx(45.0)
  assert bench.seconds_to_reach(rows, 10.0) == pytest.approx(15.0)
  assert bench.seconds_to_reach(rows, 27.0) is None


def test_base_paper_layers_the_variants_on_zip_nerf_sizes(bench):
  # Part 1's `--base paper` is compared with camp_zipnerf at its defaults, so its model must be
  # Zip-NeRF's (the Zip-NeRF paper: 64/64/32 samples, 6 multisamples, 2^21-row tables, 10 levels
  # up to 8192); cpu_small is not.
  import gin
  from nerfcast import model as model_lib
  try:
    for base, zip_nerf in (("paper.gin", True), ("cpu_small.gin", False)):
      bench.BASE_CONFIG[0] = base
      bench._parse_variant("no_reflections")
      c = model_lib.NerfCastConfig()
      sizes = (tuple(c.num_samples), c.num_multisamples, c.grid_log2_table, c.grid_levels, c.grid_max_resolution)
      assert (sizes == ((64, 64, 32), 6, 21, 10, 8192)) == zip_nerf, (base, sizes)
      assert not c.reflections and not c.cast_reflections
  finally:
    bench.BASE_CONFIG[0] = "cpu_small.gin"
    gin.clear_config()


def test_a_killed_bench_leaves_no_run_behind(tmp_path):
  # Each run goes to a fresh worker process (in_fresh_process). Killed with kill -9 (or stopped
  # by a signal), the bench must take that worker with it, not leave it training on a core.
  import os
  import signal
  import subprocess
  import sys
  import time

  import psutil
  script = (f"import sys, time; sys.path.insert(0, {str(ROOT / 'bench')!r}); import bench_nerfcast; "
            "bench_nerfcast.in_fresh_process(time.sleep, 120)")
  parent = subprocess.Popen([sys.executable, "-c", script], env={**os.environ, "PYTHONUNBUFFERED": "1"})
  workers = []
  try:
    deadline = time.time() + 120
    while not workers:  # the worker that runs time.sleep (the spawn's resource tracker aside)
      assert parent.poll() is None and time.time() < deadline, "the bench's worker never started"
      workers = [p for p in psutil.Process(parent.pid).children()
                 if "spawn_main" in " ".join(p.cmdline())]
      time.sleep(0.2)
    time.sleep(3)  # past the worker's initializer (where it asks to die with its parent)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    gone, alive = psutil.wait_procs(workers, timeout=20)
    assert not alive, f"worker {[p.pid for p in alive]} outlived the killed bench"
  finally:
    for p in workers:
      if p.is_running():
        p.kill()
    if parent.poll() is None:
      parent.kill()
