"""atomic_dir never deletes what it did not write: a folder is replaced only when it is a
finished output of the same command (its marker), empty, or the caller says overwrite."""
import json

import pytest

from eval.atomic import atomic_dir, check_output_dir, claim_output_dir
from eval.errors import InputError

MARKER = "tool_complete.json"


def _write(out, text="new", **kwargs):
  with atomic_dir(out, MARKER, {"run": text}, **kwargs) as tmp:
    (tmp / "result.txt").write_text(text)


def _siblings(path):
  return sorted(p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}."))


def test_writes_the_marker_last_and_a_rerun_replaces_a_finished_output(tmp_path):
  out = tmp_path / "out"
  _write(out, "first")
  assert json.loads((out / MARKER).read_text()) == {"run": "first"}
  (out / "stale.txt").write_text("from the first run")
  _write(out, "second")
  assert (out / "result.txt").read_text() == "second" and not (out / "stale.txt").exists()
  assert _siblings(out) == []


def test_refuses_a_folder_of_someone_elses_files(tmp_path):
  out = tmp_path / "photos"
  out.mkdir()
  (out / "precious.jpg").write_text("years of work")
  with pytest.raises(InputError, match="--overwrite") as err:
    _write(out)
  assert err.value.path == str(out)
  assert sorted(p.name for p in out.iterdir()) == ["precious.jpg"] and _siblings(out) == []
  _write(out, overwrite=True)  # only when asked
  assert sorted(p.name for p in out.iterdir()) == sorted([MARKER, "result.txt"])


def test_refuses_an_unfinished_output_of_the_same_command(tmp_path):
  out = tmp_path / "out"
  out.mkdir()
  (out / "result.txt").write_text("half")  # no marker: a crash, or another tool's folder
  with pytest.raises(InputError, match=MARKER):
    _write(out)
  assert (out / "result.txt").read_text() == "half"


def test_an_empty_folder_is_filled(tmp_path):
  out = tmp_path / "empty"
  out.mkdir()
  _write(out)
  assert (out / "result.txt").read_text() == "new"


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_regular_file_in_the_way_is_refused_never_moved(tmp_path, overwrite):
  out = tmp_path / "notes.txt"
  out.write_text("keep me")
  with pytest.raises(InputError, match="not a folder"):
    _write(out, overwrite=overwrite)
  assert out.read_text() == "keep me"
  assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_a_path_under_a_file_is_refused(tmp_path):
  (tmp_path / "file").write_text("x")
  with pytest.raises(InputError, match="is a file"):
    check_output_dir(tmp_path / "file" / "out", MARKER)


def test_a_failure_inside_leaves_the_old_output_and_no_temporary(tmp_path):
  out = tmp_path / "out"
  _write(out, "good")
  with pytest.raises(RuntimeError):
    with atomic_dir(out, MARKER) as tmp:
      (tmp / "result.txt").write_text("half")
      raise RuntimeError("killed")
  assert (out / "result.txt").read_text() == "good" and _siblings(out) == []


def test_a_folder_that_appears_meanwhile_is_not_replaced(tmp_path):
  out = tmp_path / "out"
  with pytest.raises(InputError):
    with atomic_dir(out, MARKER) as tmp:
      (tmp / "result.txt").write_text("ours")
      out.mkdir()
      (out / "theirs.txt").write_text("written while we worked")
  assert sorted(p.name for p in out.iterdir()) == ["theirs.txt"] and _siblings(out) == []


def test_claim_marks_a_resumable_output_first_and_refuses_others(tmp_path):
  out = tmp_path / "run"
  claim_output_dir(out, ("run.json", "old_marker.csv"), marker_data={"by": "me"})
  assert json.loads((out / "run.json").read_text()) == {"by": "me"}
  (out / "partial.txt").write_text("half done")  # killed: a rerun resumes into it
  claim_output_dir(out, ("run.json", "old_marker.csv"))
  assert (out / "partial.txt").read_text() == "half done"
  legacy = tmp_path / "legacy"  # made before "run.json": the second marker names it
  legacy.mkdir()
  (legacy / "old_marker.csv").write_text("step\n")
  claim_output_dir(legacy, ("run.json", "old_marker.csv"))
  assert (legacy / "run.json").is_file() and (legacy / "old_marker.csv").read_text() == "step\n"
  theirs = tmp_path / "theirs"
  theirs.mkdir()
  (theirs / "notes.txt").write_text("mine")
  with pytest.raises(InputError, match="no run.json or old_marker.csv.*--overwrite to write into it"):
    claim_output_dir(theirs, ("run.json", "old_marker.csv"))
  assert sorted(p.name for p in theirs.iterdir()) == ["notes.txt"] and _siblings(theirs) == []
  claim_output_dir(theirs, "run.json", overwrite=True)
  assert sorted(p.name for p in theirs.iterdir()) == ["notes.txt", "run.json"]  # nothing removed


def test_a_marker_being_written_by_another_process_counts(tmp_path):
  """Dataset shards on several hosts start into one new folder: the first one's marker,
  still under atomic_path's temporary name, marks the folder as the command's own."""
  import threading  # noqa: PLC0415
  from eval.atomic import atomic_path  # noqa: PLC0415
  out = tmp_path / "dataset"
  out.mkdir()
  inside, release = threading.Event(), threading.Event()

  def first_shard():
    with atomic_path(out / "dataset_config.json") as tmp:
      tmp.write_text("{}")
      inside.set()
      release.wait(10)

  thread = threading.Thread(target=first_shard)
  thread.start()
  try:
    assert inside.wait(10) and [p.name for p in out.iterdir()] != []
    assert not (out / "dataset_config.json").exists()
    check_output_dir(out, "dataset_config.json")  # the second shard: no refusal
    with pytest.raises(InputError, match="no results.json"):
      check_output_dir(out, "results.json")  # another command's marker does not count
  finally:
    release.set()
    thread.join()
  assert (out / "dataset_config.json").is_file()


def test_float_at_least_takes_finite_numbers_at_the_bound_and_above_only():
  import argparse
  from eval.errors import float_at_least
  parse = float_at_least(0)
  assert parse("0") == 0.0 and parse("2.5") == 2.5
  for bad in ("-0.1", "nan", "inf", "-inf", "abc", ""):
    with pytest.raises(argparse.ArgumentTypeError):
      parse(bad)
  p = argparse.ArgumentParser()
  p.add_argument("--sigma", type=parse)
  with pytest.raises(SystemExit):
    p.parse_args(["--sigma", "-1"])
