"""The job commands beside ``submit``: ``status``, ``wait``, ``download``, ``cancel`` and ``list``, so a
job left behind (a Ctrl-C on ``submit --wait``, another machine's job) is reachable without curl."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cli.client import (
    TERMINAL,
    OutInUse,
    claim_out,
    connect,
    finish,
    follow_to_the_end,
    out_of,
    print_problem,
)

SERVER = "http://127.0.0.1:8000"
STATUSES = ("queued", "running", "succeeded", "failed", "canceled")


def add_server_options(p: argparse.ArgumentParser) -> None:
    """``--server`` and ``--api-key``, as every job command takes them."""
    p.add_argument("--server", default=SERVER, help=f"the meshtex server's URL (default: {SERVER})")
    p.add_argument("--api-key", default=None, help="the API key (default: MESHTEX_API_KEY, or none)")


def add_job_commands(sub) -> None:
    """Register the job commands on the ``meshtex`` subparsers ``sub``."""
    out_help = "the folder for the job's files (default: out/JOB_ID); one job's files a folder"
    for name, func, text in (
        ("status", cmd_status, "print a job's status, stage and progress as JSON"),
        ("wait", cmd_wait, "follow a job to its end with a progress bar, then download its files"),
        ("download", cmd_download, "download a finished job's files"),
        ("cancel", cmd_cancel, "cancel a job (a running job ends at its next step)"),
    ):
        p = sub.add_parser(name, help=text, description=text)
        p.add_argument("job_id", metavar="JOB_ID", help="the job's id, as submit printed it")
        add_server_options(p)
        if name in ("wait", "download"):
            p.add_argument("--out", type=Path, default=None, help=out_help)
        if name == "wait":
            p.add_argument("--no-download", action="store_true", help="only follow the job to its end")
        p.set_defaults(func=func)
    p = sub.add_parser(
        "list", help="list your jobs, newest first", description="list your jobs, newest first"
    )
    add_server_options(p)
    p.add_argument("--status", choices=STATUSES, default=None, help="only the jobs with this status")
    p.add_argument("--limit", type=int, default=20, help="how many jobs (default: 20, at most 100)")
    p.add_argument("--json", action="store_true", help="one JSON line a job instead of a table")
    p.set_defaults(func=cmd_list)


def _get_job(client, job_id: str) -> dict | None:
    resp = client.get(f"/v1/jobs/{job_id}")
    if resp.status_code != 200:
        print_problem(resp)
        return None
    return resp.json()


def _summary(job: dict) -> dict:
    keep = (
        "id",
        "status",
        "input_name",
        "progress",
        "error",
        "cancel_requested",
        "created_at",
        "finished_at",
    )
    return {**{k: job.get(k) for k in keep}, "artifacts": sorted(job.get("artifacts") or {})}


def cmd_status(args: argparse.Namespace, transport=None) -> int:
    with connect(args, transport) as client:
        job = _get_job(client, args.job_id)
        if job is None:
            return 2
        print(json.dumps(_summary(job)))
        return 0


def cmd_wait(args: argparse.Namespace, transport=None, sleep=None) -> int:
    with connect(args, transport) as client:
        job = _get_job(client, args.job_id)
        if job is None:
            return 2
        if not args.no_download and job["status"] not in ("failed", "canceled"):
            try:
                claim_out(out_of(args, job["id"]), job["id"])
            except OutInUse as exc:
                print(f"error [out_in_use]: {exc}", file=sys.stderr)
                return 2
        if job["status"] not in TERMINAL:
            job = follow_to_the_end(client, job["id"], args, sleep=sleep)
            if job is None:
                return 130
        if args.no_download:
            print(json.dumps(_summary(job)))
            return 0 if job["status"] == "succeeded" else 1
        return finish(client, job, args, sleep=sleep)


def cmd_download(args: argparse.Namespace, transport=None, sleep=None) -> int:
    with connect(args, transport) as client:
        job = _get_job(client, args.job_id)
        if job is None:
            return 2
        if job["status"] != "succeeded":
            print(
                f"error [not_finished]: job {job['id']} is {job['status']}; its files come when it "
                f"succeeds (`meshtex wait {job['id']}` follows it)",
                file=sys.stderr,
            )
            return 1
        try:
            return finish(client, job, args, sleep=sleep)
        except OutInUse as exc:
            print(f"error [out_in_use]: {exc}", file=sys.stderr)
            return 2


def cmd_cancel(args: argparse.Namespace, transport=None) -> int:
    with connect(args, transport) as client:
        resp = client.post(f"/v1/jobs/{args.job_id}/cancel")
        if resp.status_code not in (200, 202):
            print_problem(resp)
            return 2
        job = resp.json()
        print(
            json.dumps(
                {"id": job["id"], "status": job["status"], "cancel_requested": job.get("cancel_requested")}
            )
        )
        return 0


def cmd_list(args: argparse.Namespace, transport=None) -> int:
    query = {"limit": max(1, min(100, args.limit))}
    if args.status:
        query["status"] = args.status
    with connect(args, transport) as client:
        resp = client.get("/v1/jobs", params=query)
        if resp.status_code != 200:
            print_problem(resp)
            return 2
        jobs = resp.json()["items"]
    if args.json:
        for job in jobs:
            print(json.dumps(_summary(job)))
        return 0
    print(f"{'id':36}  {'status':9}  {'created':19}  {'input':24}  prompt")
    for job in jobs:
        prompt = (job.get("params") or {}).get("prompt") or ""
        created = (job.get("created_at") or "")[:19].replace("T", " ")
        name = (job.get("input_name") or "-")[:24]
        print(f"{job['id']:36}  {job['status']:9}  {created:19}  {name:24}  {prompt[:40]}")
    return 0
