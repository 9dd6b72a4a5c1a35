"""launch.tpu: the dry-run command set of a TPU slice (no cloud here), its errors, --run
against a gcloud stand-in (preemption), the local mesh's commands (its real 2 x 4 run is
tests/relight/test_multihost.py), and pod_sizing reading TPU reports."""
import json
import shlex
import subprocess
import sys

import pytest

from launch import tpu

TPU_REPORT = {  # what relight.cli size --target v5p:2x2x1 --fsdp 2 writes (the fields read)
    "target": "v5p:2x2x1", "chips": 4, "devices": 4, "mesh": {"data": 2, "fsdp": 2}, "per_device_batch": 2,
    "frames": 64, "unet_config": {"remat": True}, "fits": True, "compile_seconds": 778.0,
    "per_device_memory": {"peak_estimate_bytes": 30 * 2 ** 30}, "est_step_seconds": 1.5,
    "flops_per_device": 1.5e14}


def dry_run(tmp_path, *extra, report=TPU_REPORT):
  path = tmp_path / "report.json"
  path.write_text(json.dumps(report))
  argv = ["--topology", "v5p-64", "--zone", "us-east5-a", "--project", "proj", "--bucket", "gs://bkt/runs",
          "--report", str(path), "--dry-run", *extra, "--", "--gin_configs", "gin_configs/relight/paper.gin",
          "--gin_bindings", "train.dataset = '/mnt/run/data'"]
  return subprocess.run([sys.executable, "-m", "launch.tpu", *argv], capture_output=True, text=True, timeout=120)


def commands(stdout):
  return [shlex.split(line) for line in stdout.splitlines() if line and not line.startswith("#")]


def test_dry_run_command_set_for_v5p_64(tmp_path):
  proc = dry_run(tmp_path)
  assert proc.returncode == 0, proc.stderr
  cmds = commands(proc.stdout)
  scope = ["--project=proj", "--zone=us-east5-a"]
  create, state, archive, scp, install, start, logs, done, delete = cmds
  assert create[:5] == ["gcloud", "compute", "tpus", "queued-resources", "create"]
  assert create[5] == "mvrelight-v5p-64" and "--node-id=mvrelight-v5p-64" in create
  assert "--accelerator-type=v5p-64" in create and "--runtime-version=v2-alpha-tpuv5" in create
  assert all(s in c for c in (create, state, scp, install, start, logs, done, delete) for s in scope)
  assert state[3:5] == ["queued-resources", "describe"] and "--format=value(state.state)" in state
  assert archive[:2] == ["git", "-C"] and archive[-1] == "HEAD"
  assert scp[3:5] == ["tpu-vm", "scp"] and "--worker=all" in scp
  command = lambda c: next(a for a in c if a.startswith("--command="))[len("--command="):]
  assert "--worker=all" in install and "scripts/tpu_vm_setup.sh bkt /mnt/run" in command(install)
  assert "--worker=all" in start
  train = shlex.split(command(start).split("nohup ", 1)[1].split(" >", 1)[0])
  assert command(start).endswith("& echo $! > ~/train.pid")  # a relaunch stops this trainer first
  assert train[:4] == [".venv/bin/python", "-m", "launch.tpu", "--worker"]
  assert "--coordinator" not in train  # jax.distributed reads the TPU environment there
  # v5p-64 = 32 chips; the report's 2 scenes per chip and fsdp 2; the user's bindings kept.
  bindings = train[train.index("--gin_bindings") + 1:train.index("--out")]
  assert bindings == ["train.dataset = '/mnt/run/data'", "train.batch_size = 64", "train.fsdp = 2"]
  assert train[-2:] == ["--out", "/mnt/run/runs/mvrelight-v5p-64"]
  assert "--worker=0" in logs and "tail -n +1 -F ~/train.log" in command(logs)
  assert "test -f /mnt/run/runs/mvrelight-v5p-64/run.json" in command(done)
  assert delete[3:5] == ["queued-resources", "delete"] and "--force" in delete
  assert "32 chips, 8 hosts" in proc.stdout and "mesh data=16 fsdp=2" in proc.stdout


def test_spot_and_accelerator_from_topology_name_and_a_views_split(tmp_path):
  # A report whose compile split each scene's frames over 2 chips: the trainer gets the
  # same split, and the global batch is 2 scenes per 2 chips x 32 chips.
  split = dict(TPU_REPORT, mesh={"data": 1, "fsdp": 2, "views": 2})
  proc = dry_run(tmp_path, "--spot", "--name", "job1", report=split)
  assert proc.returncode == 0, proc.stderr
  create = commands(proc.stdout)[0]
  assert "--spot" in create and create[5] == "job1"
  start = next(c for c in commands(proc.stdout) if any("nohup" in a for a in c))
  assert "train.batch_size = 32" in " ".join(start) and "train.views = 2" in " ".join(start)
  assert "mesh data=8 fsdp=2 views=2" in proc.stdout


@pytest.mark.parametrize("report, message", [
    (dict(TPU_REPORT, target="v6e:2x2"), "sized for v6e chips, not the v5p slice"),
    (dict(TPU_REPORT, fits=False), "does not fit a v5p chip"),
    ({"mesh": {"data": 8, "fsdp": 1}}, "not a TPU sizing report"),
])
def test_a_report_that_does_not_apply_is_refused(tmp_path, report, message):
  proc = dry_run(tmp_path, report=report)
  assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr


def test_bad_topology_and_missing_flags_are_errors():
  proc = subprocess.run([sys.executable, "-m", "launch.tpu", "--topology", "v5p-7", "--zone", "z", "--project",
                         "p", "--bucket", "gs://b"], capture_output=True, text=True, timeout=120)
  assert proc.returncode == 2 and "unknown TPU target 'v5p-7'" in proc.stderr and "Traceback" not in proc.stderr
  proc = subprocess.run([sys.executable, "-m", "launch.tpu", "--topology", "v5p-64"], capture_output=True,
                        text=True, timeout=120)
  assert proc.returncode == 2 and "needs --zone, --project, --bucket" in proc.stderr


def test_local_commands_name_every_process():
  # The trainer's own multi-host flags (the local 2 x 4 run itself: tests/relight/test_multihost.py).
  out = tpu.local_commands(2, 4, "RUN", ["--gin_configs", "x.gin"], 1234)
  assert [env for env, _ in out] == [{"JAX_PLATFORMS": "cpu", "JAX_NUM_CPU_DEVICES": "4"}] * 2
  for i, (_, argv) in enumerate(out):
    assert argv[1:] == ["-m", "relight.train", "--coordinator", "127.0.0.1:1234", "--num_processes", "2",
                        "--process_id", str(i), "--gin_configs", "x.gin", "--out", "RUN"]


# ----------------------------------------------------------------------------- pod_sizing


def test_pod_sizing_reads_a_tpu_report_as_it_is():
  from launch import pod_sizing
  q = pod_sizing.plan(TPU_REPORT, chips=64)  # the compiled slice's per-chip figures, 64 chips
  assert q["source"] == "tpu compiler" and q["fits"] and q["slice"] == "64 x v5p (v5p-128)"  # gcloud counts cores
  assert q["mesh"] == {"data": 32, "fsdp": 2} and q["global_batch"] == 128 and q["hosts"] == 16
  assert q["per_chip_bytes"] == 30 * 2 ** 30 and q["est_step_seconds"] == 1.5
  # 30 GiB is over 80% of a v5e chip's 16 GiB: the same step sized on v5e would not fit.
  small = pod_sizing.plan(dict(TPU_REPORT, target="v5e:2x2"))
  assert not small["fits"] and "over 80% of the chip's 16 GiB" in small["reason"]
  oom = pod_sizing.plan(dict(TPU_REPORT, fits=False, needed_bytes=40 * 2 ** 30, per_device_memory=None))
  assert not oom["fits"] and "ran out of HBM" in oom["reason"]
  rows = pod_sizing.table([TPU_REPORT, dict(TPU_REPORT, frames=8)], chips=64).splitlines()
  assert rows[2].startswith("| 64 x v5p (v5p-128) | 8 | data=32 fsdp=2 | yes | 2 | 30.00 | yes | 1.5 | - | 778 |")
  assert rows[3].startswith("| 64 x v5p (v5p-128) | 64 |")
  # A scene's frames split over 2 chips ('views'): half a scene per chip, half the global batch.
  # The roofline: 1.5e14 FLOPs at v5p's 459 TFLOP/s (0.327 s) against 2.765e12 bytes at its
  # 2,765 GB/s HBM (1 s): memory-bound, 1 s.
  split_report = dict(TPU_REPORT, mesh={"data": 1, "fsdp": 2, "views": 2}, bytes_accessed_per_device=2.765e12)
  split = pod_sizing.plan(split_report, chips=64)
  assert split["mesh"] == {"data": 16, "fsdp": 2, "views": 2} and split["views"] == 2
  assert split["global_batch"] == 64 and split["scenes_per_chip"] == 1
  assert split["roofline_step_seconds"] == pytest.approx(1.0)
  assert pod_sizing.plan(dict(split_report, bytes_accessed_per_device=1e9))["roofline_step_seconds"] == (
      pytest.approx(1.5e14 / 459e12))  # compute-bound
  row = pod_sizing.table([split_report], chips=64).splitlines()[2]
  assert row.startswith("| 64 x v5p (v5p-128) | 64 | data=16 fsdp=2 views=2 | yes | 1 | 30.00 | yes | 1.5 | 1 |")


FAKE_GCLOUD = r'''#!/usr/bin/env python3
"""gcloud/git stand-in at the process boundary: logs each call; the slice is preempted once."""
import fcntl, json, os, sys
path = os.environ["FAKE_CLOUD_STATE"]
lock = open(path + ".lock", "w")
fcntl.flock(lock, fcntl.LOCK_EX)  # the log stream runs beside the polls
s = json.load(open(path)) if os.path.exists(path) else {"slice": None, "starts": 0, "log": []}
argv = [os.path.basename(sys.argv[0])] + sys.argv[1:]
s["log"].append(argv)
rc, out = 0, ""
if argv[0] == "gcloud" and argv[4:5] == ["create"]:
  s["slice"] = "ACTIVE"
elif argv[0] == "gcloud" and argv[4:5] == ["describe"]:
  rc, out = (1, "") if s["slice"] is None else (0, s["slice"])
  if s["slice"] == "ACTIVE" and s["starts"] == 1 and not s.get("preempted"):
    s["slice"], s["preempted"] = "SUSPENDED", True  # preempted while the first attempt trains
elif argv[0] == "gcloud" and argv[4:5] == ["delete"]:
  s["slice"] = None
elif argv[0] == "gcloud" and any(a.startswith("--command=") and "launch.tpu --worker" in a for a in argv):
  s["starts"] += 1
elif argv[0] == "gcloud" and any(a.startswith("--command=test -f") for a in argv):
  rc = 0 if s["starts"] >= 2 else 1  # the resumed run finishes
json.dump(s, open(path, "w"))
print(out)
sys.exit(rc)
'''


def test_run_recreates_the_slice_on_preemption_and_resumes(tmp_path):
  bin_dir = tmp_path / "bin"
  bin_dir.mkdir()
  for name in ("gcloud", "git"):
    (bin_dir / name).write_text(FAKE_GCLOUD)
    (bin_dir / name).chmod(0o755)
  state = tmp_path / "cloud.json"
  env = dict(__import__("os").environ, PATH=f"{bin_dir}:{__import__('os').environ['PATH']}",
             FAKE_CLOUD_STATE=str(state))
  proc = subprocess.run([sys.executable, "-m", "launch.tpu", "--topology", "v5e:2x2", "--zone", "z", "--project", "p",
                         "--bucket", "gs://b", "--run", "--poll-seconds", "0", "--", "--gin_configs", "x.gin"],
                        capture_output=True, text=True, timeout=120, env=env)
  assert proc.returncode == 0, proc.stdout + proc.stderr
  log = json.loads(state.read_text())["log"]
  verb = lambda c: (c[0], c[4] if c[0] == "gcloud" else c[3])
  kinds = [verb(c) for c in log]
  creates = [i for i, k in enumerate(kinds) if k == ("gcloud", "create")]
  deletes = [i for i, k in enumerate(kinds) if k == ("gcloud", "delete")]
  starts = [i for i, c in enumerate(log) if any(a.startswith("--command=") and "launch.tpu --worker" in a for a in c)]
  assert len(creates) == 2 and len(starts) == 2 and len(deletes) == 2  # preempted once, then finished
  assert creates[0] < starts[0] < deletes[0] < creates[1] < starts[1] < deletes[1]
  # Each attempt ships the code again (a recreated slice is bare); the run folder is the same.
  assert sum(k == ("git", "archive") for k in kinds) == 2
  assert "preempted; recreating and resuming" in proc.stdout
  run_dirs = {a for i in starts for a in log[i] if "/mnt/run/mvrelight-v5litepod-4" in a}
  assert len(run_dirs) == 1
