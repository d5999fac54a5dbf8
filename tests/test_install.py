"""relloc as a user installs it: a wheel in a fresh environment outside the checkout, and files
readable by others as the umask says."""

import os
import shutil
import stat
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from test_cli import check_demo

from relloc.cli import main

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_a_wheel_installed_outside_the_checkout_runs_the_demo(tmp_path):
    """The wheel (built as an index would serve it) holds the scenario files: `relloc demo` runs
    from a fresh virtual environment in a folder of its own, and shows filter against smoother.
    The dependencies come from this environment's site-packages (a .pth line), so that the test
    downloads nothing but the build backend; relloc itself only from the wheel."""
    source = tmp_path / "source"  # a copy of what the repository holds: no build/ left over from earlier builds
    for name in ("relloc", "scenarios"):
        shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, source / name)
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(wheels), str(source)],
                   check=True, capture_output=True, text=True)
    (wheel,) = wheels.glob("relloc-*.whl")
    env_dir = tmp_path / "env"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], check=True)
    python = env_dir / "bin" / "python"
    site = Path(subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    (site / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index",
                    "--quiet", str(wheel)], check=True, capture_output=True, text=True)
    work = tmp_path / "user"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = subprocess.run([python, "-c", "import relloc.sim.scenario as s; print(s.SCENARIO_DIR)"], cwd=work,
                           env=env, check=True, capture_output=True, text=True).stdout.strip()
    assert Path(where).is_relative_to(site) and (Path(where) / "paper-mhekf.toml").is_file(), where
    run = subprocess.run([env_dir / "bin" / "relloc", "demo"], cwd=work, env=env, capture_output=True, text=True)
    check_demo(run, work / "relloc-demo")


def test_outputs_are_readable_as_the_umask_says(tmp_path):
    """Written atomically through a temporary file, yet with the mode a plain open() gives."""
    old = os.umask(0o022)
    try:
        assert main(["simulate", "paper-single", "--seed", "1", "--out", str(tmp_path / "a")]) == 0
        os.umask(0o077)
        assert main(["simulate", "paper-single", "--seed", "1", "--out", str(tmp_path / "b")]) == 0
    finally:
        os.umask(old)
    for name in ("log.csv", "truth.csv"):
        assert stat.S_IMODE((tmp_path / "a" / name).stat().st_mode) == 0o644, name
        assert stat.S_IMODE((tmp_path / "b" / name).stat().st_mode) == 0o600, name
