"""The job commands (``status``, ``wait``, ``download``, ``cancel``, ``list``) against a fake server, the
``--out`` rule (one job's files a folder), Ctrl-C on a followed job, and errors and progress as a user
reads them."""

from __future__ import annotations

import io
import json

import httpx
import pytest

from cli.client import OutInUse, claim_out, problem_text
from cli.main import build_parser, main
from cli.progress import ProgressBar

JOB = "11111111-2222-3333-4444-555555555555"
DONE = {
    "id": JOB,
    "status": "succeeded",
    "input_name": "crate.obj",
    "params": {"prompt": "a wooden crate"},
    "created_at": "2026-12-18T10:00:00Z",
    "progress": {"stage": "done", "fraction": 1.0},
    "artifacts": {"model.glb": f"/v1/jobs/{JOB}/artifacts/model.glb"},
}


def fake_server(job: dict, requests: list[httpx.Request] | None = None, *, interrupt: bool = False):
    def handler(request: httpx.Request) -> httpx.Response:
        if requests is not None:
            requests.append(request)
        path = request.url.path
        if path == f"/v1/jobs/{JOB}":
            return httpx.Response(200, json=job)
        if path == "/v1/jobs":
            return httpx.Response(200, json={"items": [job], "next_cursor": None})
        if path.endswith("/cancel"):
            return httpx.Response(202, json={**job, "status": "running", "cancel_requested": True})
        if path.endswith("/events"):
            if interrupt:
                raise KeyboardInterrupt
            body = f"id: 1-0\nevent: terminal\ndata: {json.dumps(DONE)}\n\n"
            return httpx.Response(200, text=body, headers={"content-type": "text/event-stream"})
        if path.endswith("/model.glb"):
            return httpx.Response(200, content=b"glTF bytes")
        return httpx.Response(404, json={"code": "job_not_found", "detail": "no such job"})

    return httpx.MockTransport(handler)


def run(argv: list[str], transport) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args, transport=transport)


def test_status_list_and_cancel_print_what_a_user_needs(capsys):
    asked: list[httpx.Request] = []
    assert run(["status", JOB], fake_server(DONE, asked)) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["status"] == "succeeded" and status["artifacts"] == ["model.glb"]
    assert run(["list", "--status", "succeeded"], fake_server(DONE, asked)) == 0
    table = capsys.readouterr().out
    assert JOB in table and "crate.obj" in table and "a wooden crate" in table
    assert asked[-1].url.params["status"] == "succeeded"
    running = {**DONE, "status": "running", "artifacts": {}}
    assert run(["cancel", JOB], fake_server(running, asked)) == 0
    assert json.loads(capsys.readouterr().out) == {"id": JOB, "status": "running", "cancel_requested": True}
    assert run(["status", "22222222-2222-3333-4444-555555555555"], fake_server(DONE)) == 2
    assert "error [job_not_found]: no such job" in capsys.readouterr().err


def test_wait_follows_a_running_job_and_downloads_into_its_own_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    running = {**DONE, "status": "running", "artifacts": {}}
    assert run(["wait", JOB], fake_server(running)) == 0
    done = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert done["out"] == f"out/{JOB}" and done["artifacts"] == ["model.glb"]
    assert (tmp_path / "out" / JOB / "model.glb").read_bytes() == b"glTF bytes"
    # the same job again into the same folder is fine; another job's folder is refused
    assert run(["download", JOB, "--out", f"out/{JOB}"], fake_server(DONE)) == 0
    capsys.readouterr()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    assert run(["download", JOB, "--out", "mine"], fake_server(DONE)) == 2
    assert "already holds other files" in capsys.readouterr().err
    assert not (tmp_path / "mine" / "model.glb").exists()


def test_the_out_folder_holds_one_jobs_files():
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "o"
        claim_out(out, None)  # nothing there yet: fine
        claim_out(out, JOB)
        claim_out(out, JOB)  # the same job again
        with pytest.raises(OutInUse, match=f"job {JOB}'s files"):
            claim_out(out, "another")
        with pytest.raises(OutInUse):
            claim_out(out, None)  # a new submission never lands in a job's folder


def test_ctrl_c_says_the_job_goes_on_and_how_to_get_back(capsys):
    running = {**DONE, "status": "running", "artifacts": {}}
    assert run(["wait", JOB, "--out", "o"], fake_server(running, interrupt=True)) == 130
    err = capsys.readouterr().err
    assert f"job {JOB} goes on on the server" in err
    assert f"meshtex wait {JOB} --server http://127.0.0.1:8000 --out o" in err
    assert f"meshtex cancel {JOB}" in err


def test_a_submit_into_a_used_folder_is_refused_before_anything_is_sent(tmp_path, capsys):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "x.png").write_bytes(b"x")
    mesh = tmp_path / "m.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    asked: list[httpx.Request] = []
    args = build_parser().parse_args(
        ["submit", str(mesh), "--prompt", "x", "--wait", "--out", str(tmp_path / "o")]
    )
    from cli.client import submit

    assert submit(args, transport=fake_server(DONE, asked)) == 2
    assert asked == [] and "error [out_in_use]" in capsys.readouterr().err


def test_errors_read_as_sentences_not_python_dicts():
    body = {
        "code": "invalid_params",
        "detail": "the params are not valid",
        "errors": [{"field": "params.steps", "message": "Input should be less than or equal to 500"}],
    }
    text = problem_text(httpx.Response(422, json=body))
    assert text.splitlines() == [
        "error [invalid_params]: the params are not valid",
        "  params.steps: Input should be less than or equal to 500",
    ]
    assert "{" not in text


def test_progress_is_one_line_a_stage_in_a_log_and_a_bar_without_a_rate_on_a_terminal():
    log = io.StringIO()
    bar = ProgressBar(log, tty=False)
    for stage, total in (("diffuse", 50), ("invert", 40)):
        for step in range(total + 1):
            bar(stage, step, total, eta_s=3.0)
    bar("done", 1, 1)
    bar.close()
    lines = log.getvalue().splitlines()
    assert [line.split(":")[0].strip() for line in lines] == ["diffuse", "invert"], lines
    assert lines[0].startswith("  diffuse: 50/50 in ")
    term = io.StringIO()
    bar = ProgressBar(term, tty=True)
    for step in range(0, 101, 50):
        bar("bake", step, 100)
    bar.close()
    assert "it/s" not in term.getvalue() and "100/100" in term.getvalue()


def test_every_job_command_option_has_help(capsys):
    for command in ("submit", "status", "wait", "download", "cancel", "list"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())  # argparse wraps its lines
        assert "--server" in text and "the meshtex server's URL (default: http://127.0.0.1:8000)" in text
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command" or getattr(a, "choices", None))
    for command in ("submit", "status", "wait", "download", "cancel", "list"):
        for action in sub.choices[command]._actions:
            if action.dest != "help":
                assert action.help, (command, action.dest)
