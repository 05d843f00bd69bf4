"""A signal to ``hodt reproduce``'s parent process alone (as a job scheduler, ``timeout`` or
``kill PID`` sends it) ends the chain processes with it, leaves no temporary file and no lock, and
the command it prints continues the run; a second reproduction into the same folder is refused
while the first runs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from test_reproduce import REPRODUCE

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc"),
]

CLI = "import sys; from hodt.cli import main; sys.exit(main(sys.argv[1:]))"


def _command(tiny_config, out: Path, iterations: int) -> list[str]:
    sets = tiny_config.but(**REPRODUCE).sets(
        **{"finetune.iterations": iterations, "reproduce.held_out_episodes": 0}
    )
    return ["reproduce", "power", "--out", str(out), *sets]


def _default_hangup() -> None:
    """The child starts with SIGHUP's default action, whatever pytest inherited (under ``nohup``
    it is ignored, and hodt keeps it ignored, as it should)."""
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


def _start(argv: list[str], cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-c", CLI, *argv],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_default_hangup,
    )


def _chains(out: Path) -> list[int]:
    """PIDs of the chain processes writing ``out``."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            words = (entry / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError):
            continue
        if b"hodt.reproduce.chains" in words and str(out).encode() in words:
            found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _wait_for(predicate, seconds: float, what: str):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def _running_reproduction(tiny_config, tmp_path: Path, iterations: int = 400):
    out = tmp_path / "out"
    parent = _start(_command(tiny_config, out, iterations), tmp_path)
    children = _wait_for(lambda: len(_chains(out)) == 2 and _chains(out), 180, "two chain processes")
    return out, parent, children


@pytest.mark.parametrize(
    "number", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT], ids=["SIGTERM", "SIGHUP", "SIGINT"]
)
def test_a_signal_to_the_parent_alone_ends_the_chains(tiny_config, tmp_path, number):
    out, parent, children = _running_reproduction(tiny_config, tmp_path)
    os.kill(parent.pid, number)
    _, err = parent.communicate(timeout=60)
    assert parent.returncode == 128 + number, err
    name = signal.Signals(number).name
    expected = "interrupted" if number == signal.SIGINT else f"stopped by {name}"
    assert f"hodt: {expected}; resume with hodt reproduce power --out {out}" in err
    _wait_for(lambda: not any(_alive(pid) for pid in children), 30, "the chains to end")
    assert not list(out.rglob("*.tmp*"))


def test_a_killed_parent_takes_its_chains_with_it(tiny_config, tmp_path):
    out, parent, children = _running_reproduction(tiny_config, tmp_path)
    os.kill(parent.pid, signal.SIGKILL)
    parent.communicate(timeout=30)
    _wait_for(lambda: not any(_alive(pid) for pid in children), 30, "the chains to end")


def test_the_printed_command_continues_and_a_second_writer_is_refused(tiny_config, tmp_path):
    out, parent, _ = _running_reproduction(tiny_config, tmp_path, iterations=40)
    second = subprocess.run(
        [sys.executable, "-c", CLI, *_command(tiny_config, out, 40)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert second.returncode == 2
    assert f"--out {out} is being written by another hodt process (PID {parent.pid}" in second.stderr
    os.kill(parent.pid, signal.SIGTERM)
    _, err = parent.communicate(timeout=60)
    rerun = err.strip().splitlines()[-1].partition("resume with ")[2].split()
    assert rerun[:2] == ["hodt", "reproduce"]
    finished = subprocess.run(
        [sys.executable, "-c", CLI, *rerun[1:]], cwd=tmp_path, capture_output=True, text=True, timeout=600
    )
    assert finished.returncode == 0, finished.stderr
    assert (out / "report.md").is_file()
