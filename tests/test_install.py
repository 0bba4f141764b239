"""A non-editable install is a real install: build the wheel, install it in a fresh venv, use it.

Truths: the wheel's own file list (no top-level ``app``, the dashboard as ``granmri_app``, the
examples as package data), and what the installed commands do in an empty folder with no
source tree on ``sys.path``: ``granmri examples`` writes the bundled examples, ``granmri
process`` fits one, ``granmri serve`` serves the bundled examples and stops on SIGTERM.

To stay fast and offline the venv gets no dependencies of its own: the wheel is installed with
``--no-deps``, and only afterwards a ``.pth`` file puts this interpreter's site-packages
(numpy, panel, ...) behind the venv's own (where granmri is found first).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import time
import tomllib
import urllib.request
import zipfile
from importlib import metadata
from pathlib import Path

import pytest
from conftest import REPO

#: What the wheel is built from (a copy, so parallel runs never share build/ folders).
_SOURCES = ("pyproject.toml", "README.md", "granmri_core", "app", "example_experiments")


def test_the_package_list_matches_the_tree():
    """pyproject lists packages explicitly (for the app/ mapping): none may be forgotten."""
    config = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"]
    listed = set(config["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts)
             for p in (REPO / "granmri_core").rglob("__init__.py")}
    data = REPO / "example_experiments"  # each folder of data is a (data-only) package
    found |= {".".join(("granmri_core", *d.relative_to(REPO).parts))
              for d in [data, *data.iterdir()] if d.is_dir() and d.name != "__pycache__"}
    assert found <= listed, found - listed
    assert config["setuptools"]["package-dir"] == {
        "granmri_app": "app", "granmri_core.example_experiments": "example_experiments"}
    assert "app" not in listed


def _build_backend_here() -> bool:
    """setuptools >= 77 (pyproject's build requirement) here: build offline, not isolated."""
    try:
        return int(metadata.version("setuptools").split(".")[0]) >= 77
    except (metadata.PackageNotFoundError, ValueError):
        return False


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    src = tmp_path_factory.mktemp("src")
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "build", "*.egg-info")
    for name in _SOURCES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        else:
            shutil.copy2(path, src / name)
    dist = tmp_path_factory.mktemp("dist")
    cmd = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(dist), str(src)]
    if _build_backend_here():  # else pip fetches the backend into an isolated env (cached)
        cmd.append("--no-build-isolation")
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    (whl,) = dist.glob("granmri-*.whl")
    return whl


@pytest.mark.slow
def test_the_wheel_installs_the_project_under_its_own_names(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        app_init = zf.read("granmri_app/__init__.py")
    tops = {n.split("/")[0] for n in names}
    assert tops == {"granmri_core", "granmri_app", f"{wheel.name.split('-py')[0]}.dist-info"}
    assert app_init == (REPO / "app" / "__init__.py").read_bytes()  # app/, not the dev shim
    assert {f"granmri_app/{p.name}" for p in (REPO / "app").glob("*.py")} <= set(names)
    data = {n.split("granmri_core/example_experiments/", 1)[1] for n in names
            if n.startswith("granmri_core/example_experiments/")}
    want = {str(p.relative_to(REPO / "example_experiments"))
            for p in (REPO / "example_experiments").rglob("*")
            if p.is_file() and "__pycache__" not in p.parts}
    assert data == want


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True,
                   timeout=120)
    python = root / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["PYTHONNOUSERSITE"] = "1"
    done = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install",
                           "-q", "--no-deps", "--no-index", "--no-cache-dir", str(wheel)],
                          capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stdout + done.stderr
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; "
                                "print(sysconfig.get_paths()['purelib'])"], env=env,
                               capture_output=True, text=True, check=True).stdout.strip())
    # dependencies from this interpreter, behind the venv's own site-packages (no .pth of
    # theirs runs, so an editable granmri there stays invisible)
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "zz_granmri_test_deps.pth").write_text("\n".join(sorted(deps)) + "\n")
    return {"bin": root / "bin", "site": site, "env": env}


def _run(venv, cwd, *argv, timeout=120):
    return subprocess.run([str(venv["bin"] / argv[0]), *argv[1:]], cwd=cwd, env=venv["env"],
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_installed_wheel_works_from_an_empty_folder(venv, tmp_path):
    served, empty = tmp_path / "served", tmp_path / "empty"
    served.mkdir()
    empty.mkdir()
    port = _free_port()
    # the server starts (Panel imports) while the other commands run
    with subprocess.Popen([str(venv["bin"] / "granmri"), "serve", "--port", str(port)],
                          cwd=served, env=venv["env"], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True) as proc:
        try:
            where = _run(venv, empty, "python", "-c",
                         "import importlib.util as u, granmri_core, granmri_app.state as s, "
                         "granmri_app.store as st; "
                         "print(granmri_core.__file__); print(s.__file__); "
                         "print(s.EXAMPLE_DIR); print(u.find_spec('app')); "
                         "print(sorted(st.DataStore().catalog.keys()))")
            assert where.returncode == 0, where.stderr
            core, state, examples, app, keys = where.stdout.splitlines()
            site = str(venv["site"])
            assert core.startswith(site) and state.startswith(site), where.stdout
            assert examples == f"{site}/granmri_core/example_experiments"
            assert app == "None" or not app.startswith(site)  # the wheel installs no `app`
            assert "d044_U17_mu01/dem_profile.csv" in keys, keys  # what serve offers

            wrote = _run(venv, empty, "granmri", "examples", "ex")
            assert wrote.returncode == 0, wrote.stderr
            assert (empty / "ex" / "d060_U41_mu05" / "experiment.h5").is_file()
            fit = _run(venv, empty, "granmri", "process", "ex/d060_U41_mu05/experiment.h5",
                       "-o", "profile.csv")
            assert fit.returncode == 0, fit.stderr
            assert (empty / "profile.csv").is_file() and (empty / "profile.csv.json").is_file()

            deadline = time.monotonic() + 120
            while True:  # until it listens; then one request (each one builds a session)
                with socket.socket() as sock:
                    if sock.connect_ex(("127.0.0.1", port)) == 0:
                        break
                assert proc.poll() is None and time.monotonic() < deadline
                time.sleep(0.2)
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=120) as r:
                html = r.read().decode()
            assert "granmri dashboard" in html
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=15)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 143, err
    assert f"serving the bundled examples in {examples}" in out, out
    assert list(served.iterdir()) == []
