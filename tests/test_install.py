"""A built wheel, installed in a fresh venv, runs ``rfvjax khepera`` and finds its package data.

The editable install the suite runs under reads every file from the source tree, so a data file
missing from ``[tool.setuptools.package-data]`` goes unnoticed there. Here the wheel is built
from a copy of the sources (no ``build/`` or ``*.egg-info`` left in the repository; an old
``rfvjax.egg-info/SOURCES.txt`` would also smuggle the data file into the wheel, so it is not
copied), installed with ``--no-deps --no-index`` into a new venv that sees the running venv's
dependencies through a plain path in a ``.pth`` file (the editable rfvjax there is not
importable: the ``.pth`` files of a plain path entry are not processed), and the console script
runs the ``apriori`` condition, the one that reads the shipped rule file, from a folder outside
the repository.
"""

import importlib.metadata
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = "rfvjax/tasks/khepera/data/apriori.json"
# Everything .gitignore keeps out of the repository, and .git: not part of a build.
NOT_SOURCES = (".git", ".venv", "venv", "build", "dist", "results", "*.egg-info", "__pycache__", ".hypothesis",
               ".pytest_cache", ".ipynb_checkpoints", ".whl", ".gl")
# The smallest job that still reads the a-priori rule file; XLA's cheapest compile (the answers
# do not matter here, and compiling is nearly all of the time).
KHEPERA = ["khepera", "--runs", "1", "--generations", "1", "--pop-size", "2", "--steps", "1", "--eval-steps", "1",
           "--chunk", "1", "--conditions", "apriori", "--no-progress"]
FAST_XLA = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "XLA_FLAGS")}
    return {**env, "PYTHONNOUSERSITE": "1", "JAX_PLATFORMS": "cpu", **extra}


def _run(cmd, cwd, timeout, **env) -> subprocess.CompletedProcess:
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=_env(**env), capture_output=True, text=True,
                       timeout=timeout, check=False)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} exited {r.returncode}\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
    return r


def _builds_without_isolation() -> bool:
    """Whether the running interpreter has the build backend pyproject.toml asks for, able to
    write wheels (setuptools >= 70.1, or the ``wheel`` package): then nothing is fetched."""
    from packaging.requirements import Requirement

    with open(ROOT / "pyproject.toml", "rb") as f:
        requires = tomllib.load(f)["build-system"]["requires"]
    for req in map(Requirement, requires):
        try:
            if not req.specifier.contains(importlib.metadata.version(req.name), prereleases=True):
                return False
        except importlib.metadata.PackageNotFoundError:
            return False
    return (importlib.util.find_spec("setuptools.command.bdist_wheel") is not None
            or importlib.util.find_spec("wheel") is not None)


def build_wheel(src: Path, dest: Path) -> Path:
    """The wheel of the sources in ``src`` (a copy: building writes build/ and *.egg-info there).
    Without the build backend here, pip fetches it as ``pip install -e .`` does; never the
    dependencies."""
    isolation = ["--no-build-isolation"] if _builds_without_isolation() else []
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", *isolation, "-w", dest, src.resolve()], dest, 600)
    (wheel,) = dest.glob("rfvjax-*.whl")
    return wheel


def fresh_venv(path: Path, wheel: Path) -> Path:
    """A new venv with ``wheel`` installed and the running interpreter's packages on its path;
    returns its bin folder."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", path], check=True, timeout=120)
    bin_ = path / ("Scripts" if os.name == "nt" else "bin")
    python = bin_ / "python"
    # Installed before the .pth exists, so pip sees an empty venv (not the editable rfvjax).
    _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", wheel], path, 300)
    purelib = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], path,
                        60).stdout.strip())
    outer = dict.fromkeys(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))
    (purelib / "_outer_dependencies.pth").write_text("".join(f"{p}\n" for p in outer))
    return bin_


@pytest.mark.slow
def test_wheel_in_a_fresh_venv_runs_khepera_and_finds_its_package_data(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*NOT_SOURCES))
    (tmp_path / "wheel").mkdir()
    wheel = build_wheel(src, tmp_path / "wheel")
    assert DATA in zipfile.ZipFile(wheel).namelist(), f"{wheel.name} lacks {DATA}: is it in package-data?"

    bin_ = fresh_venv(tmp_path / "venv", wheel)
    probe = ("import json, sys, sysconfig, rfvjax, rfvjax.tasks.khepera as k; print(json.dumps("
             "[sysconfig.get_paths()['purelib'], rfvjax.__file__, str(k.apriori_path()), "
             "[m for m in sys.modules if m.startswith('__editable__')]]))")
    where = json.loads(_run([bin_ / "python", "-c", probe], tmp_path, 300).stdout)
    site = Path(where[0]).resolve()
    assert Path(where[1]).resolve().is_relative_to(site), f"rfvjax imported from {where[1]}, not from {site}"
    assert Path(where[2]).resolve().is_relative_to(site) and Path(where[2]).is_file(), where[2]
    assert where[3] == [], f"the outer venv's editable finder was loaded: {where[3]}"

    _run([bin_ / "rfvjax", *KHEPERA, "--out", "OUT"], tmp_path, 1800, XLA_FLAGS=FAST_XLA)
    summary = json.loads((tmp_path / "OUT" / "summary.json").read_text())
    rules = Path(summary["protocol"]["apriori_rules"]).resolve()
    assert rules.is_relative_to(site) and rules.name == "apriori.json", rules
    assert set(summary["conditions"]) == {"apriori"}
    assert (tmp_path / "OUT" / "best_apriori.json").is_file()
