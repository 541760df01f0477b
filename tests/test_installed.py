"""The package installed from a wheel (not editable): the paper job and the bench run from
another folder, with the configs and the NumPy reference taken from the installed package."""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "gcjax", "plants_jax", "sweeps", "configs")


def _run(cmd, cwd, timeout=900):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["MPLBACKEND"] = "Agg"
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, (
        f"{cmd}: exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    )
    return proc.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(python of a fresh venv holding the wheel, a folder outside the source tree)."""
    tmp = tmp_path_factory.mktemp("installed")
    src = tmp / "src"
    src.mkdir()
    for name in SOURCES:  # build from a copy: no build/ left in the tree
        if (ROOT / name).is_dir():
            shutil.copytree(
                ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info")
            )
        else:
            shutil.copy2(ROOT / name, src / name)
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            str(src),
            "-w",
            str(tmp / "dist"),
        ],
        cwd=tmp,
    )
    (wheel,) = (tmp / "dist").glob("gcjax-*.whl")
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp)
    py = venv / "bin" / "python"
    site = Path(
        _run(
            [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp
        ).strip()
    )
    # the dependencies come from this environment's site-packages, placed after the venv's
    # own (a path in a .pth file is not a site dir: this env's editable finder stays out)
    here = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "_deps_from_test_env.pth").write_text("\n".join(sorted(here)) + "\n")
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(py),
            "install",
            "-q",
            "--no-deps",
            "--no-index",
            str(wheel),
        ],
        cwd=tmp,
    )
    work = tmp / "elsewhere"
    work.mkdir()
    return py, work, site


@pytest.mark.slow
def test_wheel_ships_configs_and_imports_from_site_packages(installed):
    py, work, site = installed
    out = _run(
        [
            str(py),
            "-c",
            "import gcjax.numpy_reference, sweeps; from sweeps import paper; "
            "p = paper.default_config('fwmav'); print(sweeps.__file__); print(p); "
            "print(p.is_file())",
        ],
        cwd=work,
    ).split()
    assert all(Path(x).is_relative_to(site) for x in out[:2]), out
    assert out[2] == "True"
    assert sorted(p.name for p in (site / "sweeps" / "configs").glob("*.toml")) == sorted(
        p.name for p in (ROOT / "configs").glob("*.toml")
    )


@pytest.mark.slow
def test_paper_job_quick_runs_installed(installed):
    py, work, _ = installed
    _run([str(py), "-m", "sweeps", "paper", "--plant", "fwmav", "--quick", "--quiet"], cwd=work)
    summary = json.loads((work / "runs" / "paper_fwmav" / "summary.json").read_text())
    assert summary


@pytest.mark.slow
def test_bench_quick_runs_installed(installed):
    py, work, _ = installed
    # the groups that read the installed NumPy reference, at tiny sizes (the others and
    # longer runs add only time: the suite must stay under 10 minutes on 2 cores)
    _run(
        [
            str(py),
            "-m",
            "sweeps",
            "bench",
            "--quick",
            "--repeats",
            "1",
            "--quiet",
            "--only",
            "update,reference",
            "--batches",
            "1",
            "--steps",
            "12",
            "--json",
            "bench.json",
        ],
        cwd=work,
    )
    rows = json.loads((work / "bench.json").read_text())["rows"]
    assert {r["group"] for r in rows} == {"update", "reference"}
    assert {r.get("workload") for r in rows if r["group"] == "reference"} >= {
        "update",
        "fwmav_averaged",
    }  # the NumPy controller and closed loop
