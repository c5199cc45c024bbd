"""One training run per run directory: `RunLock(run_dir).acquire()`, `release()`.

The lock is the file `<run_dir>/train.lock`, held with `flock` for the life of the run and
holding a JSON record of its holder (host, process id, boot id, process start time, command,
when it started). The kernel drops a `flock` when its process dies, however it dies, so a
crashed or killed run never leaves the directory stuck: the next start finds the lock free,
logs that it takes over the stale record (naming its host and process id) and goes on. A start
while the holder is alive is refused at once (`WorkdirBusyError`, the holder's host, process id,
command and start time in the message). A clean exit removes the file.

Where the file system has no `flock` (some FUSE and cluster file systems), the record decides:
a holder on this host is alive when its process id exists with the recorded start time (a
reused process id does not count); a holder on another host is alive while it keeps the file's
modification time fresh (a heartbeat every `HEARTBEAT_S` seconds; older than `STALE_S` is
stale). Evaluation and prediction never take the lock: they read only complete checkpoints.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import shlex
import socket
import sys
import threading
import time
from collections.abc import Callable

from absl import logging

from sbevnet_jax import errors

LOCK_FILE = "train.lock"
HEARTBEAT_S = 30.0      # how often a holder refreshes the file's modification time
STALE_S = 120.0         # without flock: a record of another host older than this is stale
_NO_FLOCK = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL)


class WorkdirBusyError(errors.CheckpointError):
  """Another training run holds this run directory (the message names its host and pid)."""


def _read_text(path: str) -> str:
  try:
    with open(path) as f:
      return f.read()
  except OSError:
    return ""


def _boot_id() -> str:
  return _read_text("/proc/sys/kernel/random/boot_id").strip()


def process_start_ticks(pid: int) -> int | None:
  """The start time of process `pid` in clock ticks since boot (None: no such process, or no
  /proc to ask)."""
  stat = _read_text(f"/proc/{int(pid)}/stat")
  if not stat:
    return None
  try:                       # the command name (field 2) may hold spaces: split after it
    return int(stat.rsplit(")", 1)[1].split()[19])
  except (IndexError, ValueError):
    return None


def this_process() -> dict:
  """The record this process writes into the lock file."""
  return {"host": socket.gethostname(), "pid": os.getpid(), "boot_id": _boot_id(),
          "start_ticks": process_start_ticks(os.getpid()),
          "command": shlex.join([os.path.basename(sys.executable)] + sys.argv),
          "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "started_at": time.time()}


def _pid_alive(pid: int) -> bool:
  try:
    os.kill(int(pid), 0)
  except ProcessLookupError:
    return False
  except PermissionError:         # someone else's process: it exists
    return True
  return True


def holder_alive(record: dict, mtime: float | None = None,
                 now: float | None = None) -> tuple[bool, str]:
  """Whether the holder a lock record names still runs, and why (without `flock`'s answer):
  on this host, its pid exists with the recorded start time and boot; on another host, the
  file was refreshed less than `STALE_S` seconds ago."""
  if record.get("host") != socket.gethostname():
    if mtime is None:
      return False, "no heartbeat"
    age = (time.time() if now is None else now) - mtime
    if age < STALE_S:
      return True, f"its heartbeat is {age:.0f} s old"
    return False, f"its last heartbeat is {age:.0f} s old (stale after {STALE_S:.0f} s)"
  pid = record.get("pid")
  if not isinstance(pid, int) or not _pid_alive(pid):
    return False, f"process {pid} is gone"
  if record.get("boot_id") and _boot_id() and record["boot_id"] != _boot_id():
    return False, "the host rebooted since"
  ticks = process_start_ticks(pid)
  if record.get("start_ticks") is not None and ticks is not None and \
      ticks != record["start_ticks"]:
    return False, f"process id {pid} now belongs to another process"
  return True, f"process {pid} is running"


def describe(record: dict) -> str:
  """'host H, pid P (started S: COMMAND)' of a lock record."""
  if not record:
    return "a process that left no record"
  text = f"host {record.get('host', '?')}, pid {record.get('pid', '?')}"
  extra = [x for x in (f"started {record['started']}" if record.get("started") else "",
                       record.get("command", "")) if x]
  return text + (f" ({': '.join(extra)})" if extra else "")


class RunLock:
  """The training lock of one run directory (see the module docstring)."""

  def __init__(self, run_dir: str, *, log: Callable[[str], None] = logging.warning):
    self.run_dir = run_dir
    self.path = os.path.join(run_dir, LOCK_FILE)
    self.log = log
    self.fd: int | None = None
    self.flock = False
    self.record: dict = {}
    self._stop = threading.Event()
    self._beat: threading.Thread | None = None
    self._created: list[str] = []       # folders `acquire` made, the run directory first

  # -- acquiring

  def acquire(self) -> RunLock:
    """Takes the lock, or raises `WorkdirBusyError` naming the live holder. A stale record
    (its process gone) is taken over with a warning naming it."""
    self._make_run_dir()
    for _ in range(5):
      fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
      try:
        locked = self._try_flock(fd)
        if locked is False:
          raise self._busy(self._read_record(), "it holds the lock")
        if locked and not self._same_file(fd):    # removed or replaced meanwhile: again
          os.close(fd)
          continue
        old = self._read_record(fd)
        if old and not self._mine(old):
          if not locked:
            alive, why = holder_alive(old, self._mtime())
            if alive:
              raise self._busy(old, why)
          else:                            # flock's answer: nobody holds it
            alive, why = holder_alive(old)
            if alive or old.get("host") != socket.gethostname():
              why = "it no longer holds the lock"
          self.log(f"{self.path}: taking over the stale training lock of {describe(old)}: "
                   f"{why}")
        self.fd, self.flock = fd, bool(locked)
        self._write(this_process())
        if not locked and not self._confirm():
          raise self._busy(self._read_record(), "it took the lock at the same moment")
        self._start_heartbeat()
        return self
      except BaseException:
        if self.fd is None:
          os.close(fd)
        else:
          self._close()
        self._remove_made_dirs()
        raise
    raise WorkdirBusyError(f"{self.path}: the lock file keeps being replaced; is another "
                           "training starting into this run directory?")

  def _make_run_dir(self) -> None:
    path, missing = os.path.abspath(self.run_dir), []
    while not os.path.isdir(path) and path != os.path.dirname(path):
      missing.append(path)
      path = os.path.dirname(path)
    os.makedirs(self.run_dir, exist_ok=True)
    self._created = missing

  def _remove_made_dirs(self) -> None:
    """A run that wrote nothing leaves no empty folders behind (a refused config)."""
    for path in self._created:
      try:
        os.rmdir(path)
      except OSError:
        break
    self._created = []

  @staticmethod
  def _try_flock(fd: int) -> bool | None:
    """True: locked; False: another process holds it; None: no flock on this file system."""
    try:
      fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
      return True
    except BlockingIOError:
      return False
    except OSError as e:
      if e.errno in (errno.EAGAIN, errno.EACCES):
        return False
      if e.errno in _NO_FLOCK:
        return None
      raise

  def _same_file(self, fd: int) -> bool:
    try:
      return os.stat(self.path).st_ino == os.fstat(fd).st_ino
    except FileNotFoundError:
      return False

  def _read_record(self, fd: int | None = None) -> dict:
    if fd is None:
      text = ""
      for _ in range(10):               # a holder may be between truncate and write
        text = _read_text(self.path)
        if text.strip():
          break
        time.sleep(0.05)
    else:
      os.lseek(fd, 0, os.SEEK_SET)
      text = os.read(fd, 1 << 16).decode("utf-8", "replace")
    try:
      record = json.loads(text)
    except json.JSONDecodeError:
      return {}
    return record if isinstance(record, dict) else {}

  def _mtime(self) -> float | None:
    try:
      return os.stat(self.path).st_mtime
    except FileNotFoundError:
      return None

  @staticmethod
  def _mine(record: dict) -> bool:
    me = this_process()
    return all(record.get(k) == me[k] for k in ("host", "pid", "start_ticks"))

  def _write(self, record: dict) -> None:
    self.record = record
    data = json.dumps(record, indent=1).encode()
    os.ftruncate(self.fd, 0)
    os.pwrite(self.fd, data, 0)
    os.fsync(self.fd)

  def _confirm(self) -> bool:
    """Without flock: two starts racing for a stale record both write it; the last one wins,
    and the other sees its record replaced."""
    time.sleep(0.2)
    return self._mine(self._read_record())

  def _busy(self, record: dict, why: str) -> WorkdirBusyError:
    return WorkdirBusyError(
        f"{self.run_dir} is in use by another training run: {describe(record)}; {why}. One "
        f"run per workdir: wait for it to finish, stop it (SIGTERM saves its step), or train "
        f"into another --workdir (if that process is gone, remove {self.path})")

  # -- holding

  def _start_heartbeat(self) -> None:
    def beat():
      while not self._stop.wait(HEARTBEAT_S):
        try:
          os.utime(self.path)
        except OSError:
          pass

    self._beat = threading.Thread(target=beat, name="run-lock-heartbeat", daemon=True)
    self._beat.start()

  def release(self) -> None:
    """Removes the lock file (if it is still this run's) and drops the lock."""
    if self.fd is None:
      return
    self._stop.set()
    try:
      if self._same_file(self.fd) and self._mine(self._read_record(self.fd)):
        os.unlink(self.path)
    except OSError:
      pass
    self._close()
    self._remove_made_dirs()

  def _close(self) -> None:
    fd, self.fd = self.fd, None
    if fd is not None:
      os.close(fd)

  def __enter__(self) -> RunLock:
    return self.acquire()

  def __exit__(self, *exc) -> None:
    self.release()
