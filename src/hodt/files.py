"""What hodt writes: atomic files, output places checked before any work, OS errors in one line.

A writer fills ``NAME.tmp`` next to the target and renames it over the target; when the writer
fails (a full disk, a permission error, an interruption) the temporary file is removed and the
target keeps its previous contents, so the last good checkpoint stays valid. hodt writes regular
files and folders only: a device, socket or FIFO where it would write is refused, never replaced;
a symbolic link is written through (its target is what changes). A command holds a lock on its
output while it works, so a second command on the same output is refused (``lock_output``).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import stat
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hodt.errors import UserError

# torch's and h5py's writers report a failed write as a RuntimeError; these phrases mark one
_WRITE_FAILURES = ("unexpected pos", "file write failed", "unable to extend file", "write failed",
                   "errno = ")


def temporary_path(path: Path) -> Path:
    """Where the writer of ``path`` writes before the rename (``.tmp`` before the suffix, so that
    libraries that insist on a suffix, like ``np.savez``, keep it)."""
    path = Path(path)
    return path.with_name(f"{path.stem}.tmp{path.suffix}")


def _as_os_error(error: BaseException, path: Path) -> OSError | None:
    """``error`` as an ``OSError`` naming ``path`` when it is a failed write, else None."""
    if isinstance(error, OSError):
        if error.filename is not None and error.errno is not None:
            return None
        number = error.errno or _reported_errno(str(error))
        reason = os.strerror(number) if number else " ".join(str(error).split())
        return OSError(number, reason, str(path))
    if isinstance(error, RuntimeError) and any(text in str(error) for text in _WRITE_FAILURES):
        number = _reported_errno(str(error)) or _likely_cause(path)
        return OSError(number, os.strerror(number), str(path))
    return None


def _reported_errno(message: str) -> int | None:
    """The errno an HDF5 message quotes ("errno = 28"), if any."""
    code = re.search(r"errno = (\d+)", message)
    return int(code.group(1)) if code else None


def _likely_cause(path: Path) -> int:
    """The errno behind a failed write whose library did not say (torch's writer does not)."""
    try:
        import resource

        if resource.getrlimit(resource.RLIMIT_FSIZE)[0] != resource.RLIM_INFINITY:
            return errno.EFBIG
    except ImportError:  # not on every platform
        pass
    try:
        if shutil.disk_usage(path.parent).free < 2**26:
            return errno.ENOSPC
    except OSError:
        pass
    return errno.EIO


def special_kind(path: Path) -> str | None:
    """What ``path`` is when it is neither a regular file nor a folder ("a FIFO", ...), else None
    (also when nothing is there); a link counts as what it points at."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    kinds = ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
             (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"))
    return next((name for test, name in kinds if test(mode)), None)


def _refuse_special(path: Path, flag: str | None = None) -> None:
    kind = special_kind(path)
    if kind is not None:
        where = f"{flag} {path}" if flag else str(path)
        raise UserError(f"{where} is {kind}, not a regular file; hodt writes regular files and folders "
                        f"only and never replaces {kind}: choose another {flag or 'place'}")


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yields a temporary path to write; on success it replaces ``path``, on failure it is removed.

    A link is written through; a device, socket or FIFO at ``path`` is refused. A failed write
    surfaces as an ``OSError`` that names ``path``, whichever library wrote."""
    path = Path(os.path.realpath(path)) if Path(path).is_symlink() else Path(path)
    _refuse_special(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        yield tmp
        tmp.replace(path)
    except BaseException as error:
        tmp.unlink(missing_ok=True)
        converted = _as_os_error(error, path)
        if converted is not None:
            raise converted from error
        raise


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file's bytes, in hex."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def write_text(text: str, path: Path) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(data, path: Path) -> None:
    """JSON with two-space indentation; NaN is refused (a missing value is ``None``)."""
    write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", path)


def _first_existing(path: Path) -> Path:
    for candidate in (path, *path.parents):
        if candidate.exists():
            return candidate
    return Path(".")


def _check_place(folder: Path, flag: str, target: Path) -> None:
    """``folder`` (which need not exist yet) can hold what hodt writes for ``flag target``."""
    base = _first_existing(folder)
    if not base.is_dir():
        raise UserError(f"{flag} {target} lies under {base}, which is a file; choose another {flag}")
    try:
        with tempfile.TemporaryFile(dir=base):
            pass
    except OSError as error:
        reason = (error.strerror or str(error)).lower()
        raise UserError(f"{flag} {target}: cannot write in {base} ({reason}); choose another {flag}") \
            from None


def check_output_folder(path: Path, flag: str = "--out") -> None:
    """Refuse, before any work, a folder hodt could not write: a file, under a file, unwritable."""
    path = Path(path)
    _refuse_special(path, flag)
    if path.exists() and not path.is_dir():
        raise UserError(f"{flag} {path} is a file, not a folder; choose another {flag} or remove the file")
    _check_place(path, flag, path)


def check_output_file(path: Path, flag: str = "--out") -> None:
    """Refuse, before any work, a file hodt could not write: a folder, a device, socket or FIFO,
    under a file, unwritable; a link is checked as the file it points at."""
    path = Path(os.path.realpath(path)) if Path(path).is_symlink() else Path(path)
    _refuse_special(path, flag)
    if path.is_dir():
        raise UserError(f"{flag} {path} is a folder, not a file; give a file name such as {path / 'data.h5'}")
    _check_place(path.parent, flag, path)


try:
    import fcntl
except ImportError:  # not on Windows: outputs go unlocked there
    fcntl = None

# the output locks this process holds: (descriptor, lock file)
_HELD: list[tuple[int, Path]] = []


def lock_output(path: Path, *, part: str | None = None, flag: str = "--out") -> None:
    """Hold the lock of the output ``path`` (or of one ``part`` of it, such as a reproduction chain)
    until ``release_outputs``: a second hodt process that asks for it is refused in one line naming
    the holder's PID. The lock is ``flock`` on a file in the user's lock folder (``_lock_folder``)
    named after the output's real path, so the output itself is not touched and a lock left by a
    killed process is stale and taken over."""
    if fcntl is None:
        return
    key = str(Path(path).resolve()) + ("" if part is None else f"#{part}")
    lock = _lock_folder() / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.lock"
    while True:
        descriptor = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o600)
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(descriptor, 4096, 0).decode(errors="replace").strip() or "unknown"
            os.close(descriptor)
            raise UserError(f"{flag} {path} is being written by another hodt process (PID {holder}); wait "
                            f"for it to end or choose another {flag}") from None
        try:  # the holder before us may have removed the file between our open and our lock
            if os.stat(lock).st_ino == os.fstat(descriptor).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(descriptor)
    os.ftruncate(descriptor, 0)
    command = " ".join(Path(sys.argv[0]).name.split() + sys.argv[1:])
    os.pwrite(descriptor, f"{os.getpid()}: {command}\n".encode(), 0)
    _HELD.append((descriptor, lock))


def _lock_folder() -> Path:
    """``/tmp/hodt-locks-UID``: one folder per user, fixed so that commands started from any shell
    (or nohup, cron, a batch job) see each other's locks; refused if someone else owns it."""
    folder = Path("/tmp" if Path("/tmp").is_dir() else tempfile.gettempdir()) / f"hodt-locks-{os.getuid()}"
    folder.mkdir(mode=0o700, exist_ok=True)
    info = os.lstat(folder)
    if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid():
        raise UserError(f"the lock folder {folder} is not a folder of this user; remove it and run again")
    return folder


def release_outputs() -> None:
    """Let go of every output lock this process holds (``lock_output``)."""
    while _HELD:
        descriptor, lock = _HELD.pop()
        lock.unlink(missing_ok=True)
        os.close(descriptor)


_OS_ADVICE = {
    errno.ENOSPC: "free disk space",
    errno.EFBIG: "free disk space or lift the file-size limit (ulimit -f)",
    errno.EDQUOT: "free space within your disk quota",
    errno.EACCES: "choose another --out or fix its permissions",
    errno.EPERM: "choose another --out or fix its permissions",
    errno.EROFS: "choose an --out on a writable file system",
    errno.EISDIR: "a folder stands where hodt writes a file; move it or choose another --out",
    errno.ENOTDIR: "a file stands where hodt needs a folder; move it or choose another --out",
    errno.EEXIST: "something already stands there; move it or choose another --out",
}
_RETRYABLE = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EIO}


def describe_os_error(error: OSError, rerun: str = "") -> str:
    """One line: which path failed and why, and what to do. ``rerun``: how to continue afterwards."""
    where = f"{error.filename}: " if error.filename is not None else ""
    reason = error.strerror or " ".join(str(error).split()) or type(error).__name__
    advice = _OS_ADVICE.get(error.errno, "")
    if error.errno in _RETRYABLE and rerun:
        advice = f"{advice or 'fix the cause'}, then {rerun}"
    return f"{where}{reason}" + (f"; {advice}" if advice else "")


def available_memory() -> int | None:
    """Bytes this process can still allocate: MemAvailable, capped by a cgroup limit (None: unknown)."""
    limits = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                limits.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    limits.append(_cgroup_headroom())
    limits = [limit for limit in limits if limit is not None]
    if not limits:
        try:
            limits.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            return None
    return max(0, min(limits))


def _cgroup_headroom() -> int | None:
    """The cgroup's limit less what it holds, page cache aside (reclaimable); None without a limit."""
    cgroup = Path("/sys/fs/cgroup")
    try:
        cap = (cgroup / "memory.max").read_text().strip()
        if cap == "max":
            return None
        used = int((cgroup / "memory.current").read_text())
        stat = dict(line.split() for line in (cgroup / "memory.stat").read_text().splitlines())
        return int(cap) - used + int(stat.get("file", 0))
    except (OSError, ValueError):
        return None


def check_memory(estimate: int, what: str, advice: str) -> None:
    """Refuse, before allocating, work that needs more memory than the machine has available."""
    available = available_memory()
    if available is not None and estimate > available:
        raise UserError(f"{what} needs about {_gib(estimate)} of memory, {_gib(available)} is available; "
                        f"{advice}")


def _gib(size: int) -> str:
    return f"{size / 2**30:.1f} GiB" if size >= 2**28 else f"{size / 2**20:.0f} MiB"
