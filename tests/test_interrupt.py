"""Interrupted or failing writes leave no partial output and no temporary file.

The CLI runs as a real subprocess; a test-only wrapper (below, not in the package) slows the
first HDF5 dataset creation or CSV write down *after* it has written into the temporary
output, so the signal arrives while the output is half written. SIGINT must give exit 130,
SIGTERM 143, one stderr line, and an output directory as empty as before.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import DATA as DATA_DIR

from granmri_core._atomic import atomic_path, atomic_paths
from granmri_core.cli import main
from granmri_core.errors import InputError

GOOD = DATA_DIR / "good"

#: Runs ``granmri ARGS`` with the first output write followed by a long sleep.
_SLOW_WRITER = r"""
import functools, signal, sys, time
# A shell that starts a job in the background (cmd &, cron, nohup, CI runners) sets SIGINT
# to "ignored" and children inherit it, so Python would install no KeyboardInterrupt
# handler: set Python's default handler explicitly, whatever the parent's disposition.
signal.signal(signal.SIGINT, signal.default_int_handler)
signal.signal(signal.SIGTERM, signal.SIG_DFL)
import h5py, pandas as pd

def slow(orig):
    @functools.wraps(orig)
    def wrapper(*args, **kwargs):
        out = orig(*args, **kwargs)
        print("WRITING", flush=True)
        time.sleep(60)
        return out
    return wrapper

h5py.Group.create_dataset = slow(h5py.Group.create_dataset)
pd.DataFrame.to_csv = slow(pd.DataFrame.to_csv)
from granmri_core.cli import main
sys.exit(main(sys.argv[1:]))
"""

BOX = ["--geometry", "box", "--box-min-mm", "-1", "0", "-1", "--box-max-mm", "1", "2", "1"]


def run_and_signal(argv: list[str], out: Path, signum: int,
                   timeout: float = 30.0) -> subprocess.CompletedProcess:
    """Start the slowed CLI, wait until it is writing its output, send ``signum``.

    The child is killed and its pipes are closed whatever happens (a failing assertion must
    not leak them: their ResourceWarning would later fail an unrelated test).
    """
    before = {p.name for p in out.iterdir()}
    with subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, *argv], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, cwd=out) as proc:
        try:
            line = proc.stdout.readline()  # blocks until the first write has happened
            assert line.strip() == "WRITING", (line, proc.stderr.read() if proc.poll() else "")
            temps = [p.name for p in out.iterdir() if p.name not in before]
            assert temps and all(n.startswith(".") and n.endswith(".tmp") for n in temps), temps
            assert any((out / n).stat().st_size > 0 for n in temps)  # it really is writing
            proc.send_signal(signum)
            stdout, stderr = proc.communicate(timeout=timeout)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return subprocess.CompletedProcess(argv, proc.returncode, stdout, stderr)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("scene") / "scene.h5"
    assert main(["synth", "idealised", "-o", str(path), "--particles", "20", "--seed", "1"]) == 0
    return path


CASES = {
    "import-dump": lambda out, scene: ["import-dump", str(GOOD / "box.dump"), "-o",
                                       str(out / "traj.h5"), "--window-ms", "0.3", *BOX],
    "average": lambda out, scene: ["average", str(GOOD / "traj.h5"), "-o", str(out / "dem.csv")],
    "process": lambda out, scene: ["process", str(GOOD / "signal.h5"), "-o",
                                   str(out / "profile.csv")],
    "import-signal": lambda out, scene: ["import-signal", str(GOOD / "export.npz"), "-o",
                                         str(out / "signal.h5")],
    "simulate": lambda out, scene: ["simulate", str(scene), "-o", str(out / "sim.h5"),
                                    "--steps", "8"],
}


@pytest.mark.parametrize("command, signum, code, word", [
    ("import-dump", signal.SIGINT, 130, "interrupted"),
    ("import-dump", signal.SIGTERM, 143, "terminated"),
    ("average", signal.SIGINT, 130, "interrupted"),
], ids=["import-dump-SIGINT", "import-dump-SIGTERM", "average-SIGINT"])
def test_signal_while_writing_leaves_nothing(command, signum, code, word, tmp_path, scene):
    out = tmp_path / "out"
    out.mkdir()
    run = run_and_signal(CASES[command](out, scene), out, signum)
    assert run.returncode == code, run.stderr
    assert run.stderr.count("\n") == 1 and word in run.stderr and "Traceback" not in run.stderr
    assert list(out.iterdir()) == []


@pytest.mark.parametrize("command", ["process", "import-signal", "simulate"])
def test_sigint_other_commands(command, tmp_path, scene):
    out = tmp_path / "out"
    out.mkdir()
    run = run_and_signal(CASES[command](out, scene), out, signal.SIGINT)
    assert run.returncode == 130, run.stderr
    assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr
    assert list(out.iterdir()) == []


def test_interrupt_keeps_the_previous_output(tmp_path):
    """A rerun interrupted mid-write leaves the previous complete output as it was."""
    out = tmp_path / "out"
    out.mkdir()
    argv = CASES["average"](out, None)
    assert main(argv) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    run = run_and_signal(argv, out, signal.SIGINT)
    assert run.returncode == 130
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


#: Runs one interrupt case and checks it saw SIGINT ignored on entry (as a background job).
_BACKGROUND_CASE = r"""
import signal, sys
from pathlib import Path
assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN, signal.getsignal(signal.SIGINT)
sys.path.insert(0, sys.argv[1])
from test_interrupt import CASES, run_and_signal
out = Path(sys.argv[2])
run = run_and_signal(CASES["average"](out, None), out, signal.SIGINT, timeout=20)
print(run.returncode, sorted(p.name for p in out.iterdir()), run.stderr.strip())
"""


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_interrupt_tests_work_in_a_background_job(tmp_path):
    """``cmd &`` in a script starts cmd with SIGINT ignored; the interrupt tests still work."""
    out = tmp_path / "out"
    out.mkdir()
    script = '"$0" -c "$1" "$2" "$3" & wait $!'
    run = subprocess.run(["bash", "-c", script, sys.executable, _BACKGROUND_CASE,
                          str(Path(__file__).parent), str(out)],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    code, files, err = run.stdout.split(" ", 2)
    assert (code, files) == ("130", "[]"), run.stdout
    assert "interrupted" in err


# --------------------------------------------------------------------------- atomic_paths
def test_files_written_together_appear_together(tmp_path, monkeypatch):
    """SIGINT between the renames of a CSV and its sidecar is held until both are in place."""
    real_replace = os.replace
    calls = []

    def replace_and_interrupt(src, dst):
        calls.append(dst)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)  # pending until the commit is over
            time.sleep(0.05)
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace_and_interrupt)
    a, b = tmp_path / "p.csv", tmp_path / "p.csv.json"
    # a suite started from a background shell inherits SIGINT ignored: this test needs
    # Python's own handler, whatever the parent shell set
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            with atomic_paths(a, b) as (ta, tb):
                ta.write_text("x\n")
                tb.write_text("{}\n")
    finally:
        signal.signal(signal.SIGINT, previous)
    assert len(calls) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.csv", "p.csv.json"]
    assert a.read_text() == "x\n" and b.read_text() == "{}\n"


def test_failed_block_leaves_neither(tmp_path):
    a, b = tmp_path / "p.csv", tmp_path / "p.csv.json"
    with pytest.raises(ZeroDivisionError):
        with atomic_paths(a, b) as (ta, tb):
            ta.write_text("x\n")
            tb.write_text("{}\n")
            _ = 1 / 0
    assert list(tmp_path.iterdir()) == []


def test_failed_rename_undoes_the_first(tmp_path, monkeypatch):
    real_replace = os.replace

    def second_fails(src, dst):
        if str(dst).endswith(".json"):
            raise OSError(28, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", second_fails)
    with pytest.raises(OSError, match="No space"):
        with atomic_paths(tmp_path / "p.csv", tmp_path / "p.csv.json") as (ta, tb):
            ta.write_text("x\n")
            tb.write_text("{}\n")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("target, match", [("missing/x.csv", "existing directory"),
                                           (".", "not a directory")])
def test_bad_targets_are_input_errors(tmp_path, target, match):
    with pytest.raises(InputError, match=match):
        with atomic_path(tmp_path / target):
            pass
    assert [p.name for p in tmp_path.iterdir()] == []


def test_cli_io_failure_is_one_line(tmp_path, capsys, monkeypatch):
    """An OSError of the system (here: disk full while writing) is one line and exit 1."""
    def full(*args, **kwargs):
        raise OSError(28, "No space left on device", str(tmp_path / "out.csv"))

    monkeypatch.setattr("pandas.DataFrame.to_csv", full)
    code = main(["average", str(GOOD / "traj.h5"), "-o", str(tmp_path / "out.csv")])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1 and "No space left on device" in err
    assert list(tmp_path.iterdir()) == []
