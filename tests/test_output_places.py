"""Where hodt writes: regular files and folders only (a device, FIFO or socket is refused, never
replaced, ``--force`` included), through symbolic links, and one writer per output (a lock)."""

from __future__ import annotations

import os
import socket
import stat
import subprocess
import sys
import time

import h5py
import pytest

from hodt.cli import main

COLLECT = ["collect", "power", "--policy", "full_power", "--episodes", "1", "--slots", "20",
           "--set", "power.rings=1"]
BASELINES = ["baselines", "power", "--method", "full_power", "--set", "power.traffic.slots=20",
             "--set", "power.rings=1"]


def _special(kind: str, path) -> None:
    if kind == "character device":
        if os.geteuid() != 0:
            pytest.skip("making a device node needs root")
        os.mknod(path, stat.S_IFCHR | 0o600, os.makedev(1, 3))  # what /dev/null is
    elif kind == "FIFO":
        os.mkfifo(path)
    else:
        server = socket.socket(socket.AF_UNIX)
        server.bind(str(path))
        server.close()  # the socket file stays


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "d.h5"
    assert main([*COLLECT, "--out", str(path)]) == 0
    return path


def _mode(path) -> int:
    return stat.S_IFMT(os.lstat(path).st_mode)


@pytest.mark.parametrize("kind", ["character device", "FIFO", "socket"])
@pytest.mark.parametrize("command", [COLLECT, BASELINES, ["pretrain", "--dataset", "{d}"]],
                         ids=["collect", "baselines", "pretrain"])
def test_a_special_file_is_refused_and_kept(kind, command, dataset, tmp_path, capsys):
    node = tmp_path / "node"
    _special(kind, node)
    mode = _mode(node)
    argv = [word.replace("{d}", str(dataset)) for word in command]
    code = main([*argv, "--out", str(node), *(["--force"] if command[0] != "pretrain" else [])])
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and len(err) == 1 and f"is a {kind}" in err[0], err
    assert _mode(node) == mode  # still the device, FIFO or socket it was
    assert sorted(path.name for path in tmp_path.iterdir()) == ["node"]


def test_a_link_is_written_through(tmp_path, capsys):
    (tmp_path / "data").mkdir()
    link = tmp_path / "latest.h5"
    link.symlink_to(tmp_path / "data" / "full_power.h5")
    assert main([*COLLECT, "--out", str(link)]) == 0
    assert link.is_symlink() and (tmp_path / "data" / "full_power.h5").is_file()
    with h5py.File(link) as f:
        assert f.attrs["policy"] == "full_power"
    folder = tmp_path / "results"
    folder.symlink_to(tmp_path / "data", target_is_directory=True)
    assert main([*BASELINES, "--out", str(folder)]) == 0
    assert folder.is_symlink() and (tmp_path / "data" / "baselines.json").is_file()
    capsys.readouterr()


def test_a_second_writer_is_refused_while_the_first_holds_the_output(tmp_path, capsys):
    out = tmp_path / "d.h5"
    holder = subprocess.Popen(
        [sys.executable, "-c", f"import time; from hodt import files; files.lock_output({str(out)!r}); "
         "print('held', flush=True); time.sleep(120)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        code = main([*COLLECT, "--out", str(out)])
        err = capsys.readouterr().err.splitlines()
        assert code == 2 and len(err) == 1, err
        assert f"is being written by another hodt process (PID {holder.pid}:" in err[0]
        assert not out.exists()
    finally:
        holder.kill()
        holder.wait()
    time.sleep(0.1)
    assert main([*COLLECT, "--out", str(out)]) == 0  # the dead holder's lock is stale
    capsys.readouterr()
