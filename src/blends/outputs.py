"""A command's outputs as one set: built in a hidden sibling folder and swapped in whole.

A reader of the output folder sees the previous complete set or the new complete set,
never a mix, and an interrupted run (an exception, SIGINT, SIGTERM) leaves no temporary
files: the staging folder is removed on the way out, and the swap itself runs with
SIGINT and SIGTERM held back. :func:`raise_on_sigterm` turns SIGTERM into an exception
so that this cleanup runs (Python's default for SIGTERM is to die on the spot). A run
killed outright (SIGKILL, power loss) cannot clean up: its staging folder names the host
and process, and the next set written to the same folder removes it once that process is
gone.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

# A folder holding one of these is a previous output set that a new run may replace.
SET_MARKERS = ("summary.json", "blends_model.json", "metrics.json")
_HELD = {signal.SIGINT, signal.SIGTERM}
# Read once at import: os.umask can only be read by setting it.
_UMASK = os.umask(0o022)
os.umask(_UMASK)


class OutputError(ValueError):
    """An output folder that must not be written (inside the input, or foreign files)."""


class Terminated(SystemExit):
    """SIGTERM received: unwinds like an interrupt, exit status 128 + 15."""


def raise_on_sigterm() -> None:
    def handler(signum, _frame):
        raise Terminated(128 + signum)

    signal.signal(signal.SIGTERM, handler)


def check_out_dir(out_dir: str | os.PathLike, *inputs: str | os.PathLike,
                  overwrite: bool = True) -> Path:
    """``out_dir`` resolved; refused when it lies inside (or is) an input folder, when it
    holds files that are not a previous output set, or (without ``overwrite``) when it
    holds a previous set."""
    out = Path(out_dir).resolve()
    for given in inputs:
        src = Path(given).resolve()
        if out == src or src in out.parents:
            raise OutputError(f"--out {out_dir}: inside the input {given}; write the outputs "
                              "elsewhere so the run folder stays as it was recorded")
    if out.exists():
        if not out.is_dir():
            raise OutputError(f"--out {out_dir}: exists and is not a folder")
        entries = [p.name for p in out.iterdir()]
        previous = any(m in entries for m in SET_MARKERS)
        if entries and not previous:
            shown = ", ".join(sorted(entries)[:3])
            raise OutputError(f"--out {out_dir}: holds other files ({shown}); expected a new "
                              "or empty folder, or a previous output of blends, which is "
                              "replaced as a whole")
        if previous and not overwrite:
            raise OutputError(f"--out {out_dir}: holds a previous output; pass --overwrite to "
                              "replace it")
    return out


@contextlib.contextmanager
def _signals_held():
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _host() -> str:
    return socket.gethostname().replace(".", "_")


def _process_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # another user's process
        return False
    return False


def remove_stale_stages(out: Path) -> list[Path]:
    """Remove the staging folders of ``out`` that runs on this host left when they were
    killed outright (their process is gone); returns them. A folder of a live process, of
    another host (a shared file system) or without a process in its name is left."""
    removed = []
    for stage in out.parent.glob(f".{out.name}.*.tmp"):
        parts = stage.name[len(out.name) + 2:].split(".")
        if (len(parts) == 4 and parts[0] == _host() and parts[1].isdigit()
                and _process_gone(int(parts[1]))):
            shutil.rmtree(stage, ignore_errors=True)
            removed.append(stage)
    return removed


@contextlib.contextmanager
def output_set(out_dir: str | os.PathLike) -> Iterator[Path]:
    """Yield a staging folder beside ``out_dir``; on success it replaces ``out_dir``."""
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_stages(out)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.{_host()}.{os.getpid()}.",
                                  suffix=".tmp", dir=out.parent))
    try:
        yield stage
        os.chmod(stage, 0o777 & ~_UMASK)  # mkdtemp makes 0700
        with _signals_held():
            if out.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old",
                                            dir=out.parent))
                os.rename(out, old / out.name)
                try:
                    os.rename(stage, out)
                except BaseException:
                    os.rename(old / out.name, out)
                    raise
                finally:
                    shutil.rmtree(old, ignore_errors=True)
            else:
                os.rename(stage, out)
    finally:
        shutil.rmtree(stage, ignore_errors=True)

