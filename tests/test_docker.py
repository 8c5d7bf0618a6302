"""The container files, checked without a Docker engine: hadolint on the Dockerfile, the compose file
against the Compose specification's schema, and what a deployment relies on in both. (The commands the
compose services run are run as plain processes in tests/integration/test_many_hosts.py.)"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
DOCKERFILE = ROOT / "docker" / "Dockerfile"
COMPOSE = ROOT / "docker" / "compose.yml"


def _tool(name: str) -> str:
    found = shutil.which(name) or shutil.which(name, path=str(Path(sys.executable).parent))
    if found is None:
        if os.environ.get("CI"):
            pytest.fail(f"{name} is not installed (scripts/bootstrap.sh --dev installs it)")
        pytest.skip(f"{name} is not installed")
    return found


def test_hadolint_finds_nothing_in_the_dockerfile():
    proc = subprocess.run([_tool("hadolint"), str(DOCKERFILE)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_compose_file_follows_the_compose_specification(tmp_path):
    check = [_tool("check-jsonschema"), "--builtin-schema", "vendor.compose-spec"]
    proc = subprocess.run([*check, str(COMPOSE)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    broken = yaml.safe_load(COMPOSE.read_text())
    broken["services"]["api"]["ports"] = "8000"  # the checker does catch a wrong file
    (tmp_path / "compose.yml").write_text(yaml.safe_dump(broken))
    assert subprocess.run([*check, str(tmp_path / "compose.yml")], capture_output=True).returncode != 0


def test_the_dockerfile_installs_dependencies_before_the_code_and_runs_unprivileged():
    lines = [ln.strip() for ln in DOCKERFILE.read_text().splitlines()]
    first_code = next(i for i, ln in enumerate(lines) if ln.startswith("COPY engine"))
    torch = next(i for i, ln in enumerate(lines) if ln.startswith("RUN pip install") and "torch==" in ln)
    deps = next(i for i, ln in enumerate(lines) if "pip install -r /tmp/requirements.txt" in ln)
    assert torch < deps < first_code  # torch in its own layer, then the rest, then the code
    assert sum(ln.startswith("FROM ") for ln in lines) >= 2  # multi-stage
    assert "USER 10001" in lines and "EXPOSE 8000" in lines
    assert any(ln.startswith("HEALTHCHECK") for ln in lines)
    text = DOCKERFILE.read_text()
    assert "10_nvidia.json" in text and "libEGL_nvidia.so.0" in text and "libgl1" in text
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {".git", ".venv"} <= set(ignored)


def test_the_compose_services_make_a_deployment():
    doc = yaml.safe_load(COMPOSE.read_text())
    services = doc["services"]
    assert {"redis", "minio", "minio-init", "api", "worker", "worker-cpu"} <= set(services)
    assert "--appendonly" in services["redis"]["command"] and services["redis"]["healthcheck"]
    env = doc["x-meshtex-env"]
    bucket = env["MESHTEX_STORAGE_URL"][len("s3://") :].split("/")[0]
    assert f"local/{bucket}" in services["minio-init"]["entrypoint"][-1]
    assert env["AWS_ENDPOINT_URL"] == "http://minio:9000" and env["MESHTEX_REDIS_URL"].startswith(
        "redis://redis:"
    )
    api = services["api"]
    assert api["command"][:3] == ["serve", "--host", "0.0.0.0"] and "8000:8000" in api["ports"]
    assert api["depends_on"]["redis"]["condition"] == "service_healthy"
    worker = services["worker"]
    assert worker["command"][0] == "worker"
    devices = worker["deploy"]["resources"]["reservations"]["devices"][0]
    assert devices["driver"] == "nvidia" and "graphics" in devices["capabilities"]
    assert any(v.endswith(":ro") and "huggingface" in v for v in worker["volumes"])
    assert services["worker-cpu"]["profiles"] == ["cpu"]
    # texture jobs prepare on the CPU service's queue and go on to the GPU worker's
    assert env["MESHTEX_PREP_QUEUE_NAME"]
    assert services["prep"]["command"][:3] == ["worker", "--queues", "prep"]
    assert services["prep"]["image"] == "meshtex:cpu" and "deploy" not in services["prep"]
    assert worker["command"][:3] == ["worker", "--queues", "gpu"]


def test_the_job_redis_never_evicts():
    command = yaml.safe_load(COMPOSE.read_text())["services"]["redis"]["command"]
    assert command[command.index("--maxmemory-policy") + 1] == "noeviction"
    assert "maxmemory-policy noeviction" in (ROOT / "docker" / "README.md").read_text()


def test_minio_aborts_unfinished_multipart_uploads():
    init = " ".join(yaml.safe_load(COMPOSE.read_text())["services"]["minio-init"]["entrypoint"])
    assert "mc mb --ignore-existing local/meshtex" in init
    assert "stale_uploads_expiry=24h" in init
    assert "AbortIncompleteMultipartUpload" in (ROOT / "docker" / "README.md").read_text()
