"""The first GPU run (``bench/gpu_first_run.sh``) must not rot unseen: its offline install into a clean
virtual environment over a stand-in for the GPU host's site packages, what it says when something is
missing, and its dry run on the CPU, every step and the report."""

from __future__ import annotations

import json
import os
import site
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "bench" / "gpu_first_run.sh"

pytestmark = pytest.mark.slow


def run_script(*args: str, env: dict, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", str(SCRIPT), *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
    )


def host_env(tmp: Path, wheels: Path, *, host_packages: bool = True) -> dict:
    """The GPU host as the script sees it: a base Python, its site packages (this environment's: torch
    and the rest, but not the project, whose editable finder is not read from there), no index."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PIP_", "VIRTUAL_ENV", "PYTHONPATH"))}
    env.update(PYTHON=sys._base_executable, GPU_VENV=str(tmp / "venv"), GPU_WHEELS=str(wheels))
    env["PIP_INDEX_URL"] = "http://127.0.0.1:9/simple"  # an index would not answer: offline or nothing
    if host_packages:
        env["PYTHONPATH"] = site.getsitepackages()[0]
    return env


@pytest.fixture(scope="module")
def gpu_host(tmp_path_factory):
    """A wheels folder with the project's wheel (built offline) and one pinned dependency the host
    has, and a venv the script made and installed into."""
    tmp = tmp_path_factory.mktemp("host")
    wheels = tmp / "whl"
    build = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "--no-index"]
    subprocess.run([*build, "-w", str(wheels), str(ROOT)], check=True, capture_output=True, timeout=300)
    import diffusers

    (wheels / "requirements.txt").write_text(f"diffusers=={diffusers.__version__}\n")
    env = host_env(tmp, wheels)
    proc = run_script("--dry-run", "--install-only", str(tmp / "out"), env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return tmp, env, proc.stdout


def test_the_offline_install_puts_the_project_in_a_clean_venv_and_keeps_the_hosts_torch(gpu_host):
    tmp, env, said = gpu_host
    assert "installing 1 wheels and the project" in said and "installed:" in said
    show = "import engine, torch; print(engine.__file__, torch.__file__)"
    python = str(tmp / "venv" / "bin" / "python")
    found = subprocess.run([python, "-P", "-c", show], env=env, capture_output=True, text=True, check=True)
    where = found.stdout.split()
    assert (
        where[0].startswith(str(tmp / "venv")) and "site-packages" in where[0]
    )  # the wheel, not the checkout
    assert where[1].startswith(site.getsitepackages()[0])  # the host's torch, untouched
    assert (tmp / "venv" / "bin" / "meshtex").is_file()


def test_what_the_host_lacks_is_named_and_nothing_is_fetched(tmp_path):
    wheels = tmp_path / "whl"
    wheels.mkdir()
    (wheels / "requirements.txt").write_text("no-such-package==1.0\n")
    bare = run_script(
        "--dry-run",
        "--install-only",
        str(tmp_path / "o1"),
        env=host_env(tmp_path, wheels, host_packages=False),
    )
    assert bare.returncode == 2 and "missing: torch" in bare.stdout and "installs none" in bare.stdout
    lacking = run_script("--dry-run", "--install-only", str(tmp_path / "o2"), env=host_env(tmp_path, wheels))
    assert lacking.returncode == 2 and f"the wheels in {wheels} do not install here" in lacking.stdout


def test_the_dry_run_runs_every_step_and_reports_each_as_it_ends(gpu_host):
    tmp, env, _ = gpu_host
    out = tmp / "dry"
    proc = run_script("--dry-run", str(out), env=env, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((out / "gpu_first_run.json").read_text())
    assert report["dry_run"] and report["verdict"] == "pass"
    steps = report["steps"]
    assert list(steps) == ["gpu_tests", "benchmark", "throughput", "real"]
    assert sum(s["timeout_s"] for s in steps.values()) <= 540  # 9 minutes of the 10
    # the gpu-marked tests were collected and skipped here (no GPU): on a GPU host that fails the run
    assert (
        steps["gpu_tests"]["status"] == "skipped (dry run: no GPU)"
        and steps["gpu_tests"]["tests"]["tests"] > 0
    )
    bench = steps["benchmark"]["result"]
    assert bench["failures"] == [] and bench["mesh"]["name"] == "cup"
    runs = {r["run"]: r for r in bench["runs"]}
    assert list(runs) == ["draft", "standard:8@40GiB"]
    assert runs["standard:8@40GiB"]["fill"]["views"] > 0  # the mesh needs fill views: standard's pass is in
    assert runs["standard:8@40GiB"]["memory_budget"] == "40GiB" and runs["draft"]["memory_budget"] == "auto"
    for run in runs.values():
        assert run["inversion"]["steps_run"] == run["params"]["invert_steps"] and run["wall_s"] > 0
        assert run["memory"]["budget_bytes"] > 0 and set(run["memory"]["stages"]) >= {"unet", "decode"}
    assert runs["draft"]["fill"]["views"] == 0 and runs["draft"]["params"]["quality"] == "draft"
    # the throughput ran where it was told (its jobs' manifests say so), T1 and T4 measured
    throughput = steps["throughput"]["result"]
    assert throughput["devices_used"] == ["cpu"] and throughput["t4_s"] > 0 and throughput["t1_s"] > 0
    assert steps["real"]["status"] == "skipped"  # no SD2-depth weights resolve here
