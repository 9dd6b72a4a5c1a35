"""launch.sweep through a real local Ray cluster (2 CPUs): a corrupt scene fails alone, and a
driver killed with kill -9 and rerun loses no job and repeats none.

Each sweep is a driver subprocess (`python -m launch.sweep --backend ray --num_cpus 2`), which
starts its own local cluster; jobs are the real train -> render -> eval pipeline at the
tiniest nerfcast config (test_tiny.gin, 16 px toy scenes, 4 steps).
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from eval.toy_scene import write_toy_scene

# A local Ray cluster / headless Chromium starts within its timeouts only on a machine that is
# not also running the rest of the suite: `make test` runs these after the parallel part.
pytestmark = pytest.mark.serial

if os.environ.get("CI") == "true":
  import ray  # noqa: F401  (CI installs the ray extra: missing is a failure, not a skip)
else:
  pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e 'launch[ray]')")

ROOT = Path(__file__).resolve().parents[2]
GIN = [str(ROOT / "gin_configs/nerfcast/cpu_small.gin"), str(ROOT / "gin_configs/nerfcast/test_tiny.gin")]
TINY = ["TrainConfig.max_steps = 4", "TrainConfig.batch_size = 64", "TrainConfig.eval_every = 0",
        "TrainConfig.checkpoint_every = 2", "TrainConfig.eval_lpips = False", "TrainConfig.num_devices = 1"]
VARIANT = "no_reflections"  # the cheapest to compile: these tests are about the sweep, not the model


def toy(root: Path, seed: int) -> Path:
  write_toy_scene(root, num_train=4, num_test=2, size=16, seed=seed)
  return root


def sweep_argv(out: Path, scenes, variants=(VARIANT,)) -> list[str]:
  # Each job asks for both CPUs, so jobs run one at a time and share compilations.
  # Each asks for 0.5 GB (what a 16 px job uses, with room): Ray counts the memory free when
  # the cluster starts, which other work on the box (a compile, the parallel tests) lowers.
  return [sys.executable, "-m", "launch.sweep", "--backend", "ray", "--num_cpus", "2", "--cpus_per_job", "2",
          "--memory_per_job_gb", "0.5", "--retries", "1",
          "--scenes", *map(str, scenes), "--variants", *variants, "--out", str(out),
          "--gin_configs", *GIN, "--gin_bindings", *TINY]


def starts(job_folder: Path) -> int:
  path = job_folder / "attempts.jsonl"
  return len(path.read_text().splitlines()) if path.exists() else 0


def test_a_corrupt_scene_fails_alone_and_is_reported(tmp_path):
  # The floor's jobs (no training: this test is about the sweep's failure handling; trained
  # jobs go through Ray in the kill -9 test) read every training image, as training does.
  good_a, good_b = toy(tmp_path / "a_good", 0), toy(tmp_path / "c_good", 1)
  corrupt = toy(tmp_path / "b_corrupt", 2)
  (corrupt / "images" / "train_001.png").write_bytes(b"not a png")
  out = tmp_path / "sweep"
  proc = subprocess.run(sweep_argv(out, [good_a, corrupt, good_b], ("nearest_view",)),
                        capture_output=True, text=True, timeout=600)
  log = proc.stdout + proc.stderr
  assert proc.returncode == 1, log[-3000:]
  status = json.loads((out / "sweep_status.json").read_text())["jobs"]
  assert all(status[f"{s}/nearest_view-s0"]["state"] == "done" for s in ("a_good", "c_good")), status
  name = "b_corrupt/nearest_view-s0"
  assert status[name]["state"] == "failed"
  assert "train_001.png" in status[name]["error"]
  assert status[name]["attempts"] == 1  # bad input: not retried
  assert starts(out / name) == 1
  assert f"FAILED {name}" in proc.stderr and "train_001.png: cannot open image" in proc.stderr
  assert "1 failed" in proc.stdout and "Traceback" not in log
  table = (out / "tables" / "table.md").read_text()
  assert "| a_good | nearest_view |" in table and "| c_good | nearest_view |" in table and "b_corrupt" not in table
  report = (out / "tables" / "report.html").read_text()
  assert "Failed jobs" in report and name in report


def _descendants(pid: int) -> list[psutil.Process]:
  try:
    return psutil.Process(pid).children(recursive=True)
  except psutil.NoSuchProcess:
    return []


def test_kill_9_of_the_driver_then_rerun_loses_no_job_and_repeats_none(tmp_path):
  scenes = [toy(tmp_path / f"s{k}", k) for k in range(3)]
  out = tmp_path / "sweep"
  argv = sweep_argv(out, scenes)
  jobs = [out / f"s{k}" / f"{VARIANT}-s0" for k in range(3)]
  done = lambda j: (j / ".steps" / "eval.done").exists()  # noqa: E731  (the job's completion marker)
  driver = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  orphans = []
  try:
    deadline = time.time() + 400
    while not any(done(j) for j in jobs):
      assert driver.poll() is None, "the sweep ended before it could be killed"
      assert time.time() < deadline, "no job finished in time"
      time.sleep(0.5)
    orphans = _descendants(driver.pid)  # the cluster it started: ours to clean up afterwards
    driver.send_signal(signal.SIGKILL)
    driver.wait()
  finally:
    if driver.poll() is None:
      driver.kill()
  done_at_kill = [j for j in jobs if done(j)]
  results_at_kill = {j: (j / "eval" / "results.json").read_bytes() for j in done_at_kill}
  assert 1 <= len(done_at_kill) < len(jobs), "the kill must land mid-sweep"
  try:
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600)
  finally:
    for p in orphans:  # a job of the killed driver that outlived it would have been waited for (job lock)
      if p.is_running():
        p.kill()
  assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
  assert "3 of 3 jobs finished, 0 failed" in proc.stdout
  # Lost none: every job has its results; the table has every scene.
  assert all((j / "eval" / "results.json").exists() for j in jobs)
  table = (out / "tables" / "table.md").read_text()
  assert all(f"| s{k} | {VARIANT} |" in table for k in range(3))
  # Repeated none: a job finished before the kill was not started again and its results are
  # untouched; a job cut off by the kill started at most once more.
  for j in done_at_kill:
    assert starts(j) == 1, j
    assert (j / "eval" / "results.json").read_bytes() == results_at_kill[j]
  for j in set(jobs) - set(done_at_kill):
    assert 1 <= starts(j) <= 2, j
  # A third run starts nothing at all.
  before = [starts(j) for j in jobs]
  again = subprocess.run(argv, capture_output=True, text=True, timeout=300)
  assert again.returncode == 0 and "3 jobs (3 already finished)" in again.stdout
  assert [starts(j) for j in jobs] == before


def test_a_request_the_cluster_cannot_meet_is_refused_not_waited_for(tmp_path):
  argv = sweep_argv(tmp_path / "sweep", [toy(tmp_path / "s", 0)])
  argv[argv.index("--cpus_per_job") + 1] = "4"  # the cluster has 2
  proc = subprocess.run(argv, capture_output=True, text=True, timeout=300)
  assert proc.returncode == 2 and "a job asks for {'CPU': 4.0}" in proc.stderr, proc.stderr[-2000:]
  assert "Traceback" not in proc.stderr


def _free_port() -> int:
  import socket
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _wait_for_port(port: int, head: subprocess.Popen, seconds: float = 180) -> None:
  import socket
  deadline = time.time() + seconds
  while True:
    assert head.poll() is None, "ray start exited"
    with socket.socket() as s:
      if s.connect_ex(("127.0.0.1", port)) == 0:
        return
    assert time.time() < deadline, "the Ray head never listened"
    time.sleep(1)


def test_address_joins_an_existing_cluster(tmp_path):
  # A cluster started apart from the sweep (`ray start --head --block`, ours to stop by pid);
  # the sweep joins it with --address, runs its job there and leaves the cluster running.
  # (Without Ray's token authentication: `ray start` and a client of this box disagree on
  # the token; a private test cluster on localhost does not need it.)
  port = _free_port()
  env = {**os.environ, "RAY_AUTH_MODE": "disabled"}
  ray_cli = Path(sys.executable).with_name("ray")
  head = subprocess.Popen([str(ray_cli), "start", "--head", "--block", f"--port={port}", "--num-cpus=2",
                           "--include-dashboard=false", "--disable-usage-stats"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
  try:
    scene = toy(tmp_path / "s", 0)
    argv = [sys.executable, "-m", "launch.sweep", "--backend", "ray", "--address", f"127.0.0.1:{port}",
            "--memory_per_job_gb", "0.5", "--scenes", str(scene), "--variants", "nearest_view",
            "--out", str(tmp_path / "sweep")]
    _wait_for_port(port, head)
    for _ in range(4):  # the GCS listens before the head node has registered: a join may come too early
      proc = subprocess.run(argv, capture_output=True, text=True, timeout=300, env=env)
      if "cannot join a Ray cluster there" not in proc.stderr:
        break
      time.sleep(10)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    assert "1 of 1 jobs finished, 0 failed" in proc.stdout and "Started a local Ray instance" not in proc.stderr
    assert head.poll() is None  # the sweep did not stop a cluster it did not start
    assert (tmp_path / "sweep" / "s" / "nearest_view-s0" / "eval" / "results.json").exists()
  finally:
    children = _descendants(head.pid)
    head.terminate()
    try:
      head.wait(timeout=60)
    except subprocess.TimeoutExpired:
      head.kill()
    for p in children:
      if p.is_running():
        p.kill()
