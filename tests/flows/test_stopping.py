"""SIGTERM stops a run at a stage boundary, resumable; errors print their message and hint without a traceback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scanfleet.errors import InputError
from scanfleet.run.control import STOP, RunProgress, RunStopped, stop_on_signals

REPO = Path(__file__).resolve().parents[2]


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def test_sigterm_stops_a_run_at_a_stage_boundary_and_it_resumes(tmp_path):
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "scanfleet", "run", "--preset", "smoke", "--no-prefect", "--out", str(out),
           "--run-id", "sig", "--set", "capture.view_budget=24"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=tmp_path)
    done_marker = out / "sig" / "iter_0000" / "update_tsdf" / "_done.json"
    deadline = time.monotonic() + 240
    while not done_marker.is_file():  # wait until the run is inside its first iteration
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the run did not reach update_tsdf"
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 128 + signal.SIGTERM, stderr
    assert "stopped: run sig stopped by SIGTERM" in stderr and "scanfleet run --resume sig" in stderr
    assert "Traceback" not in stderr
    manifest = json.loads((out / "sig" / "manifest.json").read_text())
    assert manifest["status"] == "stopped" and "SIGTERM" in manifest["stop_reason"]

    from scanfleet.flows.local import resume_config, run_inline

    summary = run_inline(resume_config(out, "sig"), out, "sig", resume=True)
    assert summary["stages_cached"] >= 2  # ingest and update_tsdf of iteration 0 at least were kept
    assert json.loads((out / "sig" / "manifest.json").read_text())["status"] == "complete"


def test_a_stop_request_is_honoured_between_stages():
    with stop_on_signals() as stop:
        stop.check("r", "before ingest")  # nothing asked: no-op
        os.kill(os.getpid(), signal.SIGTERM)  # the handler only sets the flag
        settled = []
        with pytest.raises(RunStopped) as info:
            stop.check("r", "before prune of iteration 2", lambda: settled.append(True))
    assert settled == [True] and info.value.exit_code == 143 and "--resume r" in info.value.hint
    assert not STOP.requested and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_progress_counts_views_or_seconds_of_recording():
    bar = RunProgress("r", 48, "views", enabled=False)
    bar.stage(1, "update_tsdf")
    bar.advance_to(12)
    assert (bar.done, bar.total, bar.current) == (12, 48, "iteration 1: update_tsdf")
    bar.close()


def test_cli_prints_message_and_hint_without_traceback(tmp_path):
    from typer.testing import CliRunner

    from scanfleet.cli import app

    result = CliRunner().invoke(app, ["run", "--scene", str(tmp_path / "missing.ply"), "--preset", "smoke", "--no-prefect",
                                      "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "error: mesh file" in result.output and "Traceback" not in result.output
    verbose = CliRunner().invoke(app, ["run", "--scene", str(tmp_path / "missing.ply"), "--preset", "smoke", "--no-prefect",
                                       "--out", str(tmp_path), "-v"])
    assert verbose.exit_code == 2 and "Traceback" in verbose.output
    err = InputError("what is wrong", hint="what to do")
    assert str(err) == "what is wrong\nhint: what to do" and err.message == "what is wrong"
