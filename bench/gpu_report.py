"""The first GPU run's report (``bench/gpu_first_run.sh``): each step adds its result as soon as it
ends, so a run cut short keeps every step before it.

    python bench/gpu_report.py REPORT start [--dry-run]
    python bench/gpu_report.py REPORT step NAME RC SECONDS TIMEOUT [RESULT_FILE]
    python bench/gpu_report.py REPORT end

A step's ``status`` is ``ok``, ``failed`` (its exit code), ``timed out`` (rc 124 or 137), ``skipped``
(rc 3: nothing to run here, e.g. no SD2-depth weights resolve offline) or, for the gpu tests, ``no
test ran`` when every test was skipped or none was collected: a GPU run that tested nothing fails.
``end`` prints the summary and exits 1 when a step that must pass did not.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

SKIPPED = 3  # a step's exit code for "nothing to run on this host"


def _load(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {"steps": {}}


def _save(path: Path, report: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=2, default=str) + "\n")
    tmp.replace(path)


def junit_counts(path: Path) -> dict:
    root = ET.parse(path).getroot()
    suite = root.find("testsuite") if root.tag == "testsuites" else root
    counts = {k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")}
    counts["failed"] = [
        f"{c.get('classname')}::{c.get('name')}"
        for c in suite.iter("testcase")
        if c.find("failure") is not None or c.find("error") is not None
    ]
    return counts


def nvidia_smi() -> str:
    try:
        return subprocess.run(
            ["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=30,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError) as exc:
        return f"unavailable: {exc}"


def step(report: dict, name: str, rc: int, seconds: float, timeout: float, result: Path | None) -> dict:
    status = {0: "ok", 124: "timed out", 137: "timed out", SKIPPED: "skipped"}.get(rc, "failed")
    entry: dict = {"status": status, "rc": rc, "seconds": round(seconds, 1), "timeout_s": timeout}
    if result is not None and result.is_file():
        if result.suffix == ".xml":
            entry["tests"] = junit_counts(result)
            ran = entry["tests"]["tests"] - entry["tests"]["skipped"]
            if status == "ok" and ran == 0:
                entry["status"] = "no test ran" if not report.get("dry_run") else "skipped (dry run: no GPU)"
        else:
            try:
                entry["result"] = json.loads(result.read_text())
            except json.JSONDecodeError as exc:
                entry["result_error"] = f"{result.name} does not read as JSON: {exc}"
    report["steps"][name] = entry
    return entry


def main() -> None:
    path, verb, *rest = sys.argv[1:]
    path = Path(path)
    if verb == "start":
        report = {
            "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "dry_run": "--dry-run" in rest,
            "nvidia_smi": nvidia_smi(),
            "steps": {},
        }
        _save(path, report)
        return
    report = _load(path)
    if verb == "step":
        name, rc, seconds, timeout = rest[:4]
        result = Path(rest[4]) if len(rest) > 4 else None
        entry = step(report, name, int(rc), float(seconds), float(timeout), result)
        _save(path, report)
        print(f"gpu_first_run: {name}: {entry['status']} in {entry['seconds']} s")
        return
    if verb == "end":
        must = ("gpu_tests", "benchmark", "throughput")
        bad = {
            n: s["status"]
            for n, s in report["steps"].items()
            if n in must and not s["status"].startswith(("ok", "skipped (dry"))
        }
        missing = [n for n in must if n not in report["steps"]]
        report["verdict"] = "pass" if not bad and not missing else "FAIL"
        report["ended_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        _save(path, report)
        summary = {n: s["status"] for n, s in report["steps"].items()}
        print(json.dumps({"verdict": report["verdict"], "steps": summary, "missing": missing}, indent=2))
        sys.exit(0 if report["verdict"] == "pass" else 1)
    raise SystemExit(f"unknown verb {verb!r}")


if __name__ == "__main__":
    main()
