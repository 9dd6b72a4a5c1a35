"""Starts the relight trainer on a Cloud TPU slice, or on a local multi-process CPU mesh.

TPU slice (gcloud's queued resources + tpu-vm commands; `--dry-run` prints them, `--run`
executes them):

  python -m launch.tpu --topology v5p-64 --zone us-east5-a --project P --bucket gs://B/runs \\
      --report sizing.json --dry-run -- --gin_configs gin_configs/relight/paper.gin \\
      --gin_bindings "train.dataset = '/mnt/run/data'"

  1. queue the slice (queued-resources create), wait until it is ACTIVE;
  2. ship this checkout (git archive HEAD) to every worker, install it there
     (scripts/tpu_vm_setup.sh: a venv with requirements/base.txt + tpu.txt, the bucket
     mounted with gcsfuse at /mnt/run);
  3. start the trainer on every worker (`--worker`: jax.distributed initialises from the
     TPU environment, no coordinator is passed), its output in ~/train.log;
  4. stream worker 0's log; poll the slice; when it is preempted (SUSPENDED / FAILED) or
     gone, delete it and go to 1: the trainer resumes from the last orbax checkpoint in
     the run folder on the bucket; when the run has written run.json, delete the slice.

Per-chip batch and mesh: `--report` (relight.cli size --target ...) gives the per-chip
scenes, the fsdp factor and the views split its compile used (launch.pod_sizing checks
it fits); the global batch is per-chip scenes x chips / views. Without a report,
--per-chip-batch, --fsdp and --views.

Local mesh (n processes x m CPU devices on 127.0.0.1, for real; what the tests run):

  python -m launch.tpu --local 2x4 --out RUN --run -- --gin_configs gin_configs/relight/tiny_cpu.gin ...

Arguments after `--` go to `python -m relight.train` (the launcher adds --out, and the
batch/fsdp bindings on a slice).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
MOUNT = "/mnt/run"  # where every worker mounts the bucket (checkpoints must be shared)
RUNTIME = {"v4": "tpu-ubuntu2204-base", "v5p": "v2-alpha-tpuv5", "v5e": "v2-alpha-tpuv5-lite",
           "v6e": "v2-alpha-tpuv6e"}
PREEMPTED = {"SUSPENDED", "SUSPENDING", "FAILED"}  # queued-resource states that end a slice


# ----------------------------------------------------------------------------- TPU slice


@dataclass(frozen=True)
class SliceJob:
  topology: str           # accelerator type or topology name (relight.topology.parse_target)
  zone: str
  project: str
  bucket: str             # gs://bucket[/prefix]: the run folder lives under it
  name: str = ""
  trainer_args: tuple = ()
  per_chip_batch: int = 1  # scenes per group of `views` chips
  fsdp: int = 1
  spot: bool = False
  runtime_version: str = ""
  poll_seconds: int = 60
  views: int = 1           # a scene's frames split over this many chips

  @property
  def target(self):
    from relight.topology import parse_target
    return parse_target(self.topology)

  @property
  def slice_name(self) -> str:
    return self.name or f"mvrelight-{self.target.accelerator_type}"

  @property
  def bucket_name(self) -> str:
    return self.bucket.removeprefix("gs://").split("/", 1)[0]

  @property
  def run_dir(self) -> str:  # on every worker: gs://bucket/prefix/<slice> mounted at MOUNT
    prefix = self.bucket.removeprefix("gs://").partition("/")[2].strip("/")
    return "/".join(x for x in (MOUNT, prefix, self.slice_name) if x)

  def gcloud(self, *args) -> list[str]:
    return ["gcloud", "compute", "tpus", *args, f"--project={self.project}", f"--zone={self.zone}"]

  def ssh(self, command: str, worker: str = "all") -> list[str]:
    return self.gcloud("tpu-vm", "ssh", self.slice_name, f"--worker={worker}", f"--command={command}")


def tarball(job: SliceJob) -> str:
  return f"/tmp/{job.slice_name}.tar.gz"


def create_commands(job: SliceJob) -> list[list[str]]:
  t = job.target
  runtime = job.runtime_version or RUNTIME[t.kind]
  create = job.gcloud("queued-resources", "create", job.slice_name, f"--node-id={job.slice_name}",
                      f"--accelerator-type={t.accelerator_type}", f"--runtime-version={runtime}")
  return [create + (["--spot"] if job.spot else [])]


def state_command(job: SliceJob) -> list[str]:
  return job.gcloud("queued-resources", "describe", job.slice_name, "--format=value(state.state)")


def ship_commands(job: SliceJob) -> list[list[str]]:
  setup = f"bash scripts/tpu_vm_setup.sh {shlex.quote(job.bucket_name)} {MOUNT}"
  return [
      ["git", "-C", str(REPO), "archive", "--format=tar.gz", f"--output={tarball(job)}", "HEAD"],
      job.gcloud("tpu-vm", "scp", tarball(job), f"{job.slice_name}:mvrelight.tar.gz", "--worker=all"),
      job.ssh("set -e; mkdir -p ~/mvrelight && tar -xzf ~/mvrelight.tar.gz -C ~/mvrelight && "
              f"cd ~/mvrelight && {setup}"),
  ]


def trainer_argv(job: SliceJob) -> list[str]:
  """What every worker runs: the trainer, with this slice's batch and mesh bound."""
  batch = job.per_chip_batch * job.target.chips // job.views
  bindings = [f"train.batch_size = {batch}", f"train.fsdp = {job.fsdp}"]
  if job.views > 1:
    bindings.append(f"train.views = {job.views}")
  args = list(job.trainer_args)
  if "--gin_bindings" in args:  # ours go last: gin lets the later binding win
    i = args.index("--gin_bindings") + 1
    while i < len(args) and not args[i].startswith("--"):
      i += 1
    args[i:i] = bindings
  else:
    args += ["--gin_bindings", *bindings]
  return [".venv/bin/python", "-m", "launch.tpu", "--worker", "--", *args, "--out", job.run_dir]


def start_command(job: SliceJob) -> list[str]:
  """Starts the trainer in the background; a trainer this job started before (the launcher
  run again on a live slice) gets SIGTERM first, writes its checkpoint and exits."""
  train = " ".join(shlex.quote(a) for a in trainer_argv(job))
  stop_previous = ('if [ -f ~/train.pid ]; then pid=$(cat ~/train.pid); kill "$pid" 2>/dev/null; '
                   'while kill -0 "$pid" 2>/dev/null; do sleep 5; done; fi')
  return job.ssh(f"cd ~/mvrelight && {stop_previous}; nohup {train} > ~/train.log 2>&1 < /dev/null & "
                 "echo $! > ~/train.pid")


def logs_command(job: SliceJob) -> list[str]:
  return job.ssh("tail -n +1 -F ~/train.log", worker="0")


def done_command(job: SliceJob) -> list[str]:
  return job.ssh(f"test -f {job.run_dir}/run.json", worker="0")


def delete_command(job: SliceJob) -> list[str]:
  return job.gcloud("queued-resources", "delete", job.slice_name, "--force", "--quiet")


def command_set(job: SliceJob) -> list[tuple[str, list[str]]]:
  """(what, argv) in the order `--run` executes them (the watch loop repeats 1-4)."""
  steps = [("queue the slice", c) for c in create_commands(job)]
  steps.append(("poll until ACTIVE (then every poll: SUSPENDED/FAILED = preempted)", state_command(job)))
  steps += list(zip(("archive this checkout (HEAD)", "copy it to every worker",
                      "unpack and install it on every worker, mount the bucket"), ship_commands(job)))
  steps.append(("start the trainer on every worker (resumes from the last checkpoint)", start_command(job)))
  steps.append(("stream worker 0's log", logs_command(job)))
  steps.append(("finished? (run.json written by the trainer)", done_command(job)))
  steps.append(("on preemption: delete, then queue again from the top; at the end: delete",
                delete_command(job)))
  return steps


def print_dry_run(job: SliceJob, out=sys.stdout) -> None:
  t = job.target
  print(f"# {t.accelerator_type} ({t.topology}: {t.chips} chips, {t.hosts} hosts); "
        f"global batch {job.per_chip_batch * t.chips // job.views} scenes ({job.per_chip_batch / job.views:g} per chip), "
        f"mesh data={t.chips // (job.fsdp * job.views)} fsdp={job.fsdp}"
        + (f" views={job.views}" if job.views > 1 else "") + f"; run folder {job.bucket} -> {job.run_dir}", file=out)
  for k, (what, argv) in enumerate(command_set(job), 1):
    print(f"# {k}. {what}", file=out)
    print(shlex.join(argv), file=out)


def _state(job: SliceJob) -> str:
  proc = subprocess.run(state_command(job), capture_output=True, text=True)
  return proc.stdout.strip() if proc.returncode == 0 else "GONE"


def _check(argv: list[str]) -> None:
  print("+ " + shlex.join(argv), flush=True)
  subprocess.run(argv, check=True)


def run_slice(job: SliceJob) -> int:
  """Executes the command set; recreates and resumes on preemption until run.json exists."""
  try:
    return _run_slice(job)
  except subprocess.CalledProcessError as err:
    print(f"error: exit status {err.returncode} from: {shlex.join(err.cmd)}", file=sys.stderr)
    return 1
  except FileNotFoundError as err:
    print(f"error: {err.filename} not found (the Google Cloud SDK's gcloud, and git, are needed)",
          file=sys.stderr)
    return 1


def _run_slice(job: SliceJob) -> int:
  attempt = 0
  while True:
    attempt += 1
    print(f"[launch.tpu] attempt {attempt}: queueing {job.slice_name}", flush=True)
    if _state(job) == "GONE":
      for argv in create_commands(job):
        _check(argv)
    while (state := _state(job)) != "ACTIVE":
      if state in PREEMPTED:
        break
      time.sleep(job.poll_seconds)
    if state != "ACTIVE":
      _check(delete_command(job))
      continue
    for argv in ship_commands(job):
      _check(argv)
    _check(start_command(job))
    logs = subprocess.Popen(logs_command(job))
    try:
      while (state := _state(job)) == "ACTIVE":
        if subprocess.run(done_command(job)).returncode == 0:
          print("[launch.tpu] run finished (run.json); deleting the slice", flush=True)
          _check(delete_command(job))
          return 0
        time.sleep(job.poll_seconds)
    finally:
      logs.terminate()
    print(f"[launch.tpu] slice state {state}: preempted; recreating and resuming", flush=True)
    if state != "GONE":
      _check(delete_command(job))


def plan_from_report(path: str, topology: str) -> tuple[int, int, int]:
  """(per-chip batch, fsdp, views) of a TPU sizing report, after checking it applies and fits."""
  from launch import pod_sizing
  from relight.topology import parse_target
  from eval.errors import InputError
  try:
    report = json.loads(Path(path).read_text())
  except (OSError, ValueError) as err:
    raise InputError(path, f"not a readable sizing report ({err})") from None
  if "target" not in report:
    raise InputError(path, "not a TPU sizing report (made without --target): run "
                     "python -m relight.cli size --target ... first")
  target, report_target = parse_target(topology), parse_target(report["target"])
  if target.kind != report_target.kind:
    raise InputError(path, f"sized for {report_target.kind} chips, not the {target.kind} slice asked for")
  plan = pod_sizing.plan(report, chips=target.chips)
  if not plan["fits"]:
    raise InputError(path, f"the sized step does not fit a {target.kind} chip: {plan['reason']}")
  return plan["per_chip_batch"], plan["mesh"]["fsdp"], plan["views"]


# ----------------------------------------------------------------------------- local mesh


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def local_commands(processes: int, devices: int, out: str, trainer_args, port: int):
  """(env, argv) of each local process: the trainer, joining a jax.distributed job over
  127.0.0.1 through its own multi-host flags."""
  env = {"JAX_PLATFORMS": "cpu", "JAX_NUM_CPU_DEVICES": str(devices)}
  return [(env, [sys.executable, "-m", "relight.train", "--coordinator", f"127.0.0.1:{port}",
                 "--num_processes", str(processes), "--process_id", str(i),
                 *trainer_args, "--out", str(out)]) for i in range(processes)]


def local_logs(out) -> Path:
  return Path(out).with_name(Path(out).name + ".launch")


def run_local(processes: int, devices: int, out: str, trainer_args, timeout: float | None = None) -> int:
  """Runs the processes to the end; their output in OUT.launch/process_<i>.log (beside the
  run folder: the trainer claims OUT and refuses one that holds other files)."""
  logs = local_logs(out)
  logs.mkdir(parents=True, exist_ok=True)
  procs = []
  for i, (env, argv) in enumerate(local_commands(processes, devices, out, trainer_args, free_port())):
    with open(logs / f"process_{i}.log", "w") as log:
      procs.append(subprocess.Popen(argv, env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT))
  deadline = None if timeout is None else time.monotonic() + timeout
  timed_out = False
  try:
    while any(p.poll() is None for p in procs):
      if any(p.poll() not in (None, 0) for p in procs):
        break  # one process failed: the others would wait for it forever
      if deadline and time.monotonic() > deadline:
        timed_out = True
        break
      time.sleep(0.5)
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
        p.wait()
  codes = [p.returncode for p in procs]
  if timed_out:
    print(f"[launch.tpu] local processes stopped after {timeout:g} s; logs in {logs}", file=sys.stderr)
    return 1
  if any(codes):
    print(f"[launch.tpu] local processes exited with {codes}; logs in {logs}", file=sys.stderr)
    return 1
  return 0


# ----------------------------------------------------------------------------- worker


def worker(trainer_args) -> int:
  """One TPU VM worker of the job: joins jax.distributed (the TPU environment names the
  coordinator and this process), then runs the trainer."""
  import jax
  jax.distributed.initialize()
  from relight import train
  return train.main(list(trainer_args))


# ----------------------------------------------------------------------------- CLI


def parse_local(text: str) -> tuple[int, int]:
  m = re.fullmatch(r"(\d+)x(\d+)", text)
  if not m or int(m[1]) < 1 or int(m[2]) < 1:
    raise argparse.ArgumentTypeError(f"--local takes PROCESSESxDEVICES, e.g. 2x4; got {text!r}")
  return int(m[1]), int(m[2])


def main(argv=None) -> int:
  argv = list(sys.argv[1:] if argv is None else argv)
  trainer_args = argv[argv.index("--") + 1:] if "--" in argv else []
  own = argv[:argv.index("--")] if "--" in argv else argv
  p = argparse.ArgumentParser(prog="python -m launch.tpu", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  where = p.add_mutually_exclusive_group(required=True)
  where.add_argument("--topology", help="TPU slice: accelerator type (v5p-64) or topology (v5p:2x4x4)")
  where.add_argument("--local", type=parse_local, help="local CPU mesh: PROCESSESxDEVICES, e.g. 2x4")
  where.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
  p.add_argument("--zone")
  p.add_argument("--project")
  p.add_argument("--bucket", help="gs://bucket[/prefix] holding the run folder (checkpoints)")
  p.add_argument("--name", default="", help="slice name (default mvrelight-<accelerator type>)")
  p.add_argument("--report", help="TPU sizing report (relight.cli size --target): per-chip batch and fsdp")
  p.add_argument("--per-chip-batch", type=int, default=1)
  p.add_argument("--fsdp", type=int, default=1)
  p.add_argument("--views", type=int, default=1, help="split each scene's frames over this many chips")
  p.add_argument("--spot", action="store_true", help="spot capacity (preemptible)")
  p.add_argument("--runtime-version", default="")
  p.add_argument("--poll-seconds", type=int, default=60, help="--run: seconds between state polls")
  p.add_argument("--out", help="run folder (--local)")
  p.add_argument("--timeout", type=float, default=None,
                 help="--local --run: stop the processes after this many seconds (exit 1)")
  mode = p.add_mutually_exclusive_group()
  mode.add_argument("--dry-run", action="store_true", help="print the commands (the default)")
  mode.add_argument("--run", action="store_true", help="execute them")
  a = p.parse_args(own)
  if a.worker:
    return worker(trainer_args)
  if a.local:
    return _main_local(p, a, trainer_args)
  return _main_slice(p, a, trainer_args)


def _main_local(p, a, trainer_args) -> int:
  if not a.out:
    p.error("--local needs --out RUN")
  n, m = a.local
  if not a.run:
    for env, argv in local_commands(n, m, a.out, trainer_args, port=0):
      print(" ".join(f"{k}={v}" for k, v in env.items()), shlex.join(argv))
    return 0
  return run_local(n, m, a.out, trainer_args, timeout=a.timeout)


def _main_slice(p, a, trainer_args) -> int:
  from eval.errors import InputError
  missing = [f"--{k}" for k in ("zone", "project", "bucket") if not getattr(a, k)]
  if missing:
    p.error(f"a TPU slice needs {', '.join(missing)}")
  if not a.bucket.startswith("gs://"):
    p.error(f"--bucket must be a gs:// path, got {a.bucket!r}")
  try:
    from relight.topology import parse_target
    target = parse_target(a.topology)
    batch, fsdp, views = (plan_from_report(a.report, a.topology) if a.report
                          else (a.per_chip_batch, a.fsdp, a.views))
  except (ValueError, InputError) as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  if fsdp < 1 or views < 1 or target.chips % (fsdp * views):
    print(f"error: fsdp={fsdp} x views={views} does not divide the {target.chips} chips of {a.topology}",
          file=sys.stderr)
    return 2
  job = SliceJob(a.topology, a.zone, a.project, a.bucket.rstrip("/"), a.name, tuple(trainer_args), batch, fsdp,
                 a.spot, a.runtime_version, a.poll_seconds, views)
  if a.run:
    return run_slice(job)
  print_dry_run(job)
  return 0


if __name__ == "__main__":
  sys.exit(main())
