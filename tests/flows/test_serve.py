"""Deployments of the flows: schedules, the bag-folder watcher, and one served run against a real Prefect server."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from contextlib import contextmanager
from pathlib import Path

import pytest

from scanfleet.configure import build_config
from scanfleet.errors import ConfigError, ScanfleetError
from scanfleet.flows.serve import (
    DEFAULT_REPLAY,
    build_deployments,
    find_bags,
    ledger_path,
    make_schedules,
    pending_bags,
    read_ledger,
    replay_new_bags,
    resolve_replay,
    watch_bags,
)

HOUR_AGO = time.time() - 3600


def _bag(path: Path, content: bytes = b"bag", settled: bool = True) -> Path:
    if path.suffix in (".bag", ".mcap", ".active"):
        path.write_bytes(content)
        if settled:
            os.utime(path, (HOUR_AGO, HOUR_AGO))
    else:  # a ROS2 bag folder
        path.mkdir()
        (path / "data_0.db3").write_bytes(content)
        (path / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
        if settled:
            for p in path.iterdir():
                os.utime(p, (HOUR_AGO, HOUR_AGO))
    return path


class StandInReplay:
    """Records its calls; fails for bags whose name contains 'bad'."""

    def __init__(self):
        self.calls = []

    def __call__(self, bag, out_dir, config):
        self.calls.append(Path(bag).name)
        if "bad" in Path(bag).name:
            raise RuntimeError("cannot read this bag")
        return {"run_id": f"replay-{Path(bag).stem}"}


# -- schedules and deployments (no server) ------------------------------------------------------


def test_schedules_from_cron_and_interval():
    schedules = make_schedules(["0 2 * * *", "30 4 * * sun"], 90)
    assert [s.cron for s in schedules[:2]] == ["0 2 * * *", "30 4 * * sun"]
    assert schedules[2].interval.total_seconds() == 90
    assert make_schedules(None, None) == []
    with pytest.raises(ConfigError, match="invalid cron schedule 'every night'"):
        make_schedules("every night")
    with pytest.raises(ConfigError, match="positive number of seconds"):
        make_schedules(None, 0)


def test_deployments_carry_config_out_dir_schedules_and_module_entrypoints(tmp_path):
    config = build_config("smoke")
    reconstruct, watcher = build_deployments("0 2 * * *", 3600, config, tmp_path / "runs", bag_folder=tmp_path,
                                             bag_interval_s=30, replay="my.module:replay")
    assert (reconstruct.flow_name, reconstruct.name) == ("reconstruct", "studio-smoke-r2")
    assert reconstruct.entrypoint == "scanfleet.flows.reconstruct.reconstruct_flow"
    assert reconstruct.parameters["config"] == config.to_dict()
    assert reconstruct.parameters["out_dir"] == str((tmp_path / "runs").resolve())
    assert [getattr(s.schedule, "cron", None) for s in reconstruct.schedules] == ["0 2 * * *", None]
    assert reconstruct.schedules[1].schedule.interval.total_seconds() == 3600
    assert (watcher.flow_name, watcher.entrypoint) == ("watch-bags", "scanfleet.flows.serve.watch_bags")
    assert watcher.parameters["replay"] == "my.module:replay"
    assert watcher.schedules[0].schedule.interval.total_seconds() == 30
    with pytest.raises(ConfigError):
        build_deployments(None, None, {**config.to_dict(), "robots": 0}, tmp_path)


# -- the bag-folder watcher (stand-in replay) -----------------------------------------------------


def test_each_finished_bag_is_replayed_once(tmp_path):
    bags, out = tmp_path / "bags", tmp_path / "runs"
    bags.mkdir()
    _bag(bags / "a.bag")
    _bag(bags / "b_ros2")
    _bag(bags / "c.mcap")
    _bag(bags / "d.bag.active")  # still being recorded
    (bags / "e_ros2_recording").mkdir()  # no metadata.yaml yet
    _bag(bags / "f.bag", settled=False)  # written just now
    (bags / "notes.txt").write_text("not a bag")
    assert [p.name for p in find_bags(bags)] == ["a.bag", "b_ros2", "c.mcap", "f.bag"]
    replay = StandInReplay()
    done = replay_new_bags(bags, out, replay, settle_s=5)
    assert replay.calls == ["a.bag", "b_ros2", "c.mcap"]
    assert [d["status"] for d in done] == ["replayed"] * 3 and done[0]["run_id"] == "replay-a"
    assert replay_new_bags(bags, out, replay, settle_s=5) == [] and len(replay.calls) == 3
    os.utime(bags / "f.bag", (HOUR_AGO, HOUR_AGO))  # it settled
    replay_new_bags(bags, out, replay, settle_s=5)
    assert replay.calls[-1] == "f.bag"
    ledger = read_ledger(out)
    assert set(ledger) == {str((bags / n).resolve()) for n in ("a.bag", "b_ros2", "c.mcap", "f.bag")}


def test_a_changed_bag_is_replayed_again_and_a_failing_one_is_retried_then_left(tmp_path):
    bags, out = tmp_path / "bags", tmp_path / "runs"
    bags.mkdir()
    _bag(bags / "a.bag")
    _bag(bags / "bad.bag")
    replay = StandInReplay()
    for _ in range(4):
        replay_new_bags(bags, out, replay, settle_s=5, max_attempts=3)
    assert replay.calls == ["a.bag", "bad.bag", "bad.bag", "bad.bag"]
    entry = read_ledger(out)[str((bags / "bad.bag").resolve())]
    assert entry["status"] == "failed" and entry["attempts"] == 3 and "cannot read this bag" in entry["error"]
    _bag(bags / "a.bag", b"a longer recording")  # same name, new content
    replay_new_bags(bags, out, replay, settle_s=5)
    assert replay.calls[-1] == "a.bag" and pending_bags(bags, out, 5) == []


def test_watch_bags_flow_fails_when_a_replay_fails_and_the_default_replay_resolves(tmp_path):
    bags, out = tmp_path / "bags", tmp_path / "runs"
    bags.mkdir()
    _bag(bags / "bad.bag")
    with pytest.raises(ScanfleetError, match="1 of 1 replays failed"):
        watch_bags.fn(str(bags), str(out), replay=StandInReplay(), settle_s=5)
    assert json.loads(ledger_path(out).read_text())
    from scanfleet.flows.replay import replay_flow

    assert resolve_replay(DEFAULT_REPLAY) is replay_flow
    assert resolve_replay("os.path:join") is os.path.join
    with pytest.raises(ConfigError):
        resolve_replay("scanfleet.no_such_module:replay")


# -- a real server --------------------------------------------------------------------------------

STAND_IN_MODULE = '''
import json, os
from pathlib import Path

def replay(bag, out_dir, config):
    """Stand-in for scanfleet.flows.replay: notes the bag it was given."""
    Path(out_dir, "stand_in_replays.jsonl").open("a").write(json.dumps({"bag": bag, "pid": os.getpid()}) + "\\n")
    return {"run_id": "stand-in-" + Path(bag).stem}
'''


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get_json(url: str):
    with urllib.request.urlopen(url, timeout=5) as response:
        return json.loads(response.read())


def _wait_for(what: str, check, timeout_s: float, processes=()):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for name, proc, log in processes:
            if proc.poll() is not None:
                pytest.fail(f"{name} exited with {proc.returncode} while waiting for {what}:\n{log.read_text()[-3000:]}")
        try:
            value = check()
            if value:
                return value
        except (urllib.error.URLError, OSError, ValueError):
            pass
        time.sleep(0.25)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}")


@contextmanager
def _started(cmd, env, log: Path):
    """Start a process in its own session and stop it (SIGINT, then SIGKILL) when done."""
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)


def _flow_run_state(api: str, flow_run_id: str) -> str | None:
    state = _get_json(f"{api}/flow_runs/{flow_run_id}").get("state") or {}
    kind = state.get("type")
    return kind if kind in ("COMPLETED", "FAILED", "CRASHED", "CANCELLED") else None


def _trigger(deployment: str, env) -> str:
    """`prefect deployment run NAME`; returns the flow run id it printed."""
    result = subprocess.run([str(Path(sys.executable).parent / "prefect"), "deployment", "run", deployment],
                            env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    match = re.search(r"UUID:\s*([0-9a-f-]{36})", result.stdout)
    assert match, result.stdout
    return match.group(1)


def test_served_deployments_run_on_a_local_prefect_server(tmp_path):
    port = _free_port()
    api = f"http://127.0.0.1:{port}/api"
    (tmp_path / "stand_in").mkdir()
    (tmp_path / "stand_in" / "stand_in_replay.py").write_text(STAND_IN_MODULE)
    bags, out = tmp_path / "bags", tmp_path / "runs"
    bags.mkdir()
    _bag(bags / "night.bag")
    env = dict(os.environ, PREFECT_HOME=str(tmp_path / "prefect_home"), PREFECT_API_URL=api,
               PREFECT_RUNNER_POLL_FREQUENCY="1", PREFECT_SERVER_UI_ENABLED="false",
               PYTHONPATH=os.pathsep.join([str(tmp_path / "stand_in"), os.environ.get("PYTHONPATH", "")]))
    prefect = str(Path(sys.executable).parent / "prefect")
    server_log, serve_log = tmp_path / "server.log", tmp_path / "serve.log"
    start = time.monotonic()
    with _started([prefect, "server", "start", "--host", "127.0.0.1", "--port", str(port), "--no-services"],
                  env, server_log) as server:
        watched = [("prefect server", server, server_log)]
        _wait_for("the server", lambda: _get_json(f"{api}/health") is True, 90, watched)
        marks = {"server up": time.monotonic() - start}
        serve_cmd = [sys.executable, "-m", "scanfleet.flows.serve", "--preset", "smoke", "--set", "capture.view_budget=12",
                     "--out", str(out), "--name", "nightly", "--cron", "0 3 * * *", "--interval", "86400",
                     "--bags", str(bags), "--bag-interval", "86400", "--replay", "stand_in_replay:replay"]
        with _started(serve_cmd, env, serve_log) as serving:
            watched.append(("serve", serving, serve_log))
            deployment = _wait_for("the deployment", lambda: _get_json(f"{api}/deployments/name/reconstruct/nightly"),
                                   60, watched)
            schedules = sorted(s["schedule"].get("cron") or str(s["schedule"]["interval"]) for s in deployment["schedules"])
            assert schedules == ["0 3 * * *", "86400.0"]
            assert deployment["entrypoint"] == "scanfleet.flows.reconstruct.reconstruct_flow"
            _wait_for("the watcher deployment", lambda: _get_json(f"{api}/deployments/name/watch-bags/bags"), 30, watched)
            marks["deployments registered"] = time.monotonic() - start

            reconstruct_run = _trigger("reconstruct/nightly", env)
            watch_run = _trigger("watch-bags/bags", env)
            states = {run: _wait_for(f"flow run {run}", lambda run=run: _flow_run_state(api, run), 150, watched)
                      for run in (reconstruct_run, watch_run)}
            assert states == {reconstruct_run: "COMPLETED", watch_run: "COMPLETED"}, serve_log.read_text()[-3000:]
            marks["flow runs completed"] = time.monotonic() - start
    marks["stopped"] = time.monotonic() - start
    manifests = [json.loads(p.read_text()) for p in out.glob("*/manifest.json")]
    assert [(m["status"], m["config"]["preset"]) for m in manifests] == [("complete", "smoke")]
    replays = [json.loads(line) for line in (out / "stand_in_replays.jsonl").read_text().splitlines()]
    assert [Path(r["bag"]).name for r in replays] == ["night.bag"]
    assert read_ledger(out)[str((bags / "night.bag").resolve())]["run_id"] == "stand-in-night"
    assert server.returncode is not None and serving.returncode is not None  # both stopped
    print("served deployments, seconds from the start: " + ", ".join(f"{k} {v:.1f}" for k, v in marks.items()))
