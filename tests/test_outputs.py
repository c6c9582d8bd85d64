"""Output sets: a run killed outright leaves a staging folder that the next run removes."""

import os
import subprocess
import sys

from blends.outputs import _host, output_set, remove_stale_stages


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_the_staging_folders_of_gone_processes_on_this_host_are_removed(tmp_path):
    out = tmp_path / "flight"
    dead = tmp_path / f".flight.{_host()}.{_dead_pid()}.abc123.tmp"
    alive = tmp_path / f".flight.{_host()}.{os.getpid()}.def456.tmp"
    elsewhere = tmp_path / f".flight.other-host.{_dead_pid()}.ghi789.tmp"
    unnamed = tmp_path / ".flight.jkl012.tmp"  # the old naming: no process to ask
    sibling = tmp_path / f".flight.v2.{_host()}.{_dead_pid()}.mno345.tmp"  # of "flight.v2"
    for folder in (dead, alive, elsewhere, unnamed, sibling):
        folder.mkdir()
        (folder / "ekf.csv").write_text("half")
    assert remove_stale_stages(out) == [dead]
    assert not dead.exists()
    assert all(f.exists() for f in (alive, elsewhere, unnamed, sibling))
    # Writing a set does the same first, and names its own stage after its process.
    (tmp_path / f".flight.{_host()}.{_dead_pid()}.pqr678.tmp").mkdir()
    with output_set(out) as stage:
        assert stage.name.startswith(f".flight.{_host()}.{os.getpid()}.")
        (stage / "summary.json").write_text("{}")
    stale = sorted(p.name for p in tmp_path.glob(".flight.*.tmp"))
    assert stale == sorted(f.name for f in (alive, elsewhere, unnamed, sibling))
    assert (out / "summary.json").exists()
