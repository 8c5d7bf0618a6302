"""Prepare, on a machine with the package registries, everything an air-gapped GPU host lacks for
``bench/gpu_first_run.sh``, as files in ignored folders of the checkout that travel with it:

- ``.whl/``: the project's own wheel and a wheel of every runtime dependency the host does not have
  (:data:`HOST_HAS`: Python 3.12 with a CUDA torch and the usual scientific stack), one version each,
  the versions this checkout's environment runs its tests with, for CPython 3.12 on manylinux x86-64
  (``pip download --no-deps --only-binary=:all:``). ``.whl/requirements.txt`` names them all.
  :data:`OPTIONAL` groups (the S3 store, USDZ's usd-core) go in only while the whole set stays under
  ``--limit``; what was left out is listed in ``.whl/LEFT_OUT.txt``, and the host runs without it.
- ``.gl/``: Debian's EGL loader packages as ``.deb`` files (``apt-get download``), which the host
  unpacks with ``dpkg -x`` when its own loader (``libEGL.so.1``) is missing.

    .venv/bin/python bench/gpu_host_prepare.py [--limit 50MB] [--python-version 3.12]

It prints each part's size and the total, and exits non-zero past the limit.
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# what the GPU host we expect has already: torch (CUDA), the scientific stack and what those need
HOST_HAS = {
    "torch",
    "numpy",
    "pillow",
    "transformers",
    "huggingface-hub",
    "safetensors",
    "accelerate",
    "pytest",
    "pytest-xdist",
    # their own dependencies
    "filelock",
    "packaging",
    "pyyaml",
    "regex",
    "requests",
    "tqdm",
    "tokenizers",
    "certifi",
    "charset-normalizer",
    "idna",
    "urllib3",
    "typing-extensions",
    "fsspec",
    "psutil",
    "hf-xet",
    "jinja2",
    "markupsafe",
    "networkx",
    "sympy",
    "mpmath",
    "triton",
    "setuptools",
    "pip",
}
# what a first run does without (a dependency and what only it needs), in this order while the set
# stays under the limit
OPTIONAL = {"usdz (usd-core: the USDZ output)": "usd-core", "s3 (s3fs: the s3:// store)": "s3fs"}
DEBS = ("libegl1", "libglvnd0", "libopengl0", "libgl1", "libglx0", "libgles2")
PLATFORMS = ("manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64", "linux_x86_64")
MARKERS = {
    "sys_platform": "linux",
    "platform_system": "Linux",
    "platform_machine": "x86_64",
    "os_name": "posix",
    "implementation_name": "cpython",
    "platform_python_implementation": "CPython",
    "extra": "",
}


def norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def runtime_closure(root: str, python_version: str, leave: frozenset[str] = frozenset()) -> dict[str, str]:
    """{name: version} of ``root``'s runtime dependencies, as this environment has them installed,
    with markers evaluated for Linux x86-64 and ``python_version``; the host's own and ``leave`` (and
    what only they need) are not walked."""
    from packaging.requirements import Requirement

    env = {**MARKERS, "python_version": python_version, "python_full_version": f"{python_version}.0"}
    found: dict[str, str] = {}

    def walk(name: str) -> None:
        key = norm(name)
        if key in found or key in HOST_HAS or key in leave:
            return
        found[key] = md.version(name)
        for text in md.requires(name) or []:
            req = Requirement(text)
            if req.marker is None or req.marker.evaluate(env):
                walk(req.name)

    walk(root)
    found.pop(norm(root))
    return found


def size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


def download_wheels(pins: dict[str, str], dest: Path, python_version: str) -> None:
    req = dest / "requirements.txt"
    req.write_text("".join(f"{n}=={v}\n" for n, v in sorted(pins.items())))
    platforms = [a for p in PLATFORMS for a in ("--platform", p)]
    tag = python_version.replace(".", "")
    cmd = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:"]
    cmd += [
        "--python-version",
        python_version,
        "--implementation",
        "cp",
        "--abi",
        f"cp{tag}",
        "--abi",
        "abi3",
    ]
    cmd += ["--abi", "none", *platforms, "-d", str(dest), "-r", str(req)]
    subprocess.run(cmd, check=True)


def build_project_wheel(dest: Path) -> None:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(dest),
            str(ROOT),
        ],
        check=True,
    )
    shutil.rmtree(ROOT / "build", ignore_errors=True)


def download_debs(dest: Path) -> None:
    """Debian's EGL loaders for amd64 (apt-get download needs no root; its lists are made first)."""
    lists = Path("/tmp/meshtex-apt-amd64")
    (lists / "partial").mkdir(parents=True, exist_ok=True)
    opts = ["-oAPT::Architecture=amd64", "-oAPT::Architectures=amd64", f"-oDir::State::Lists={lists}"]
    subprocess.run(["apt-get", *opts, "-qq", "update"], check=True)
    subprocess.run(["apt-get", *opts, "-qq", "download", *DEBS], check=True, cwd=dest)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--limit", default="50MB", help="the most the whole set may take (MB = 10^6 bytes)")
    ap.add_argument("--python-version", default="3.12")
    ap.add_argument("--no-debs", action="store_true", help="wheels only (a host with its EGL loader)")
    args = ap.parse_args()
    limit = int(float(args.limit.upper().removesuffix("MB")) * 1e6)
    wheels, gl = ROOT / ".whl", ROOT / ".gl"
    for folder in (wheels, gl):
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir()
    everything = runtime_closure("meshtex", args.python_version)
    pins = runtime_closure("meshtex", args.python_version, frozenset(OPTIONAL.values()))
    optional = {}  # each optional root with what only it needs
    for name, root in OPTIONAL.items():
        others = frozenset(v for v in OPTIONAL.values() if v != root)
        optional[name] = {
            n: v for n, v in runtime_closure("meshtex", args.python_version, others).items() if n not in pins
        }
    assert set(pins).union(*optional.values()) == set(everything)
    build_project_wheel(wheels)
    download_wheels(pins, wheels, args.python_version)
    if not args.no_debs:
        download_debs(gl)
    left_out = []
    for name, group in optional.items():
        trial = ROOT / ".whl-trial"
        shutil.rmtree(trial, ignore_errors=True)
        trial.mkdir()
        download_wheels(group, trial, args.python_version)
        if size(wheels) + size(gl) + size(trial) <= limit:
            for f in trial.glob("*.whl"):
                f.rename(wheels / f.name)
            pins.update(group)
        else:
            left_out.append(f"{name}: {size(trial) / 1e6:.1f} MB would pass the {limit / 1e6:.0f} MB limit")
        shutil.rmtree(trial)
    (wheels / "requirements.txt").write_text("".join(f"{n}=={v}\n" for n, v in sorted(pins.items())))
    (wheels / "LEFT_OUT.txt").write_text("".join(line + "\n" for line in left_out))
    total = size(wheels) + size(gl)
    print(f".whl: {len(list(wheels.glob('*.whl')))} wheels, {size(wheels) / 1e6:.1f} MB")
    print(f".gl: {len(list(gl.glob('*.deb')))} packages, {size(gl) / 1e6:.1f} MB")
    for line in left_out:
        print(f"left out: {line}")
    print(f"total: {total / 1e6:.1f} MB (limit {limit / 1e6:.0f} MB)")
    if total > limit:
        raise SystemExit(f"the set is {total / 1e6:.1f} MB, over the {limit / 1e6:.0f} MB limit")


if __name__ == "__main__":
    main()
