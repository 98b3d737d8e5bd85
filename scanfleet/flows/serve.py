"""Serve scanfleet's flows as Prefect deployments: scheduled reconstructions and a replay per new bag.

`serve_flows` registers the `reconstruct` flow as a deployment (cron and/or interval schedules, or none:
then it runs when triggered from the UI or `prefect deployment run`) and, given a bag folder, a
`watch-bags` deployment that looks at the folder on an interval and replays each bag it has not
replayed yet. It then blocks in `prefect.serve`, which polls the Prefect server and runs each flow run
in a subprocess (through the deployment's module entrypoint, so the package must be importable there).

A Prefect server must be running and `PREFECT_API_URL` point at it: schedules are made by the server's
scheduler, and the UI is the server's. See the README ("Scheduled runs") for the commands.

The replay flow does not exist yet: the watcher calls whatever `replay` names (a callable, or an
import path `module:function`, by default `scanfleet.flows.replay:replay_flow`) with keyword
arguments `bag`, `out_dir` and `config`; that contract is to be confirmed when the replay flow lands.
Until then a watcher with the default fails clearly on its first new bag, and the tests use a stand-in.

    python -m scanfleet.flows.serve --preset smoke --out runs --cron "0 2 * * *" --bags incoming/
"""

from __future__ import annotations

import scanfleet.flows  # noqa: F401  (Prefect defaults before prefect is imported)

import argparse
import datetime as _dt
import fcntl
import importlib
import json
import logging
import time
from pathlib import Path
from typing import Any, Callable, Iterable

from prefect import flow
from prefect.schedules import Cron, Interval
from prefect.types.entrypoint import EntrypointType

from scanfleet.config import config_from_dict, parse_set_options
from scanfleet.configure import build_config
from scanfleet.errors import ConfigError, InputError, ScanfleetError
from scanfleet.store import atomic_write_json

log = logging.getLogger(__name__)

DEFAULT_REPLAY = "scanfleet.flows.replay:replay_flow"
BAG_FILE_SUFFIXES = (".bag", ".mcap")  # ROS1 bags and bare mcap files; `x.bag.active` is still being recorded
ROS2_BAG_METADATA = "metadata.yaml"  # a ROS2 bag is a folder; the recorder writes this file when it stops
LEDGER_NAME = ".replayed_bags.json"  # in out_dir: bag path -> fingerprint, status, run id
DEFAULT_SETTLE_S = 10.0
DEFAULT_MAX_ATTEMPTS = 3


# -- deployments ------------------------------------------------------------------------------------


def _as_list(value: Any) -> list:
    if value is None:
        return []
    if isinstance(value, (str, int, float, _dt.timedelta)):
        return [value]
    return list(value)


def make_schedules(cron: str | Iterable[str] | None = None,
                   interval_s: float | _dt.timedelta | Iterable[float] | None = None) -> list:
    """Prefect schedules from cron strings and intervals in seconds (either, both or neither)."""
    schedules = []
    for expression in _as_list(cron):
        try:
            schedules.append(Cron(expression))
        except ValueError:
            raise ConfigError(f"invalid cron schedule {expression!r}; expected five fields like '0 2 * * *' "
                              f"(02:00 every day)") from None
    for interval in _as_list(interval_s):
        seconds = interval.total_seconds() if isinstance(interval, _dt.timedelta) else float(interval)
        if seconds <= 0:
            raise ConfigError(f"an interval schedule needs a positive number of seconds, not {interval!r}")
        schedules.append(Interval(_dt.timedelta(seconds=seconds)))
    return schedules


def _config_dict(config: Any) -> dict[str, Any]:
    """A validated run config as a plain dict (from a RunConfig, a dict, or None for the default preset)."""
    if config is None:
        config = build_config("default")
    run_config = config if hasattr(config, "to_dict") else config_from_dict(dict(config))
    run_config.validate()
    return run_config.to_dict()


def reconstruct_deployment(config: Any = None, out_dir: str | Path = "runs", *, cron: str | Iterable[str] | None = None,
                           interval_s: float | Iterable[float] | None = None, name: str | None = None,
                           run_id: str | None = None, tags: Iterable[str] = ("scanfleet",)):
    """A RunnerDeployment of the `reconstruct` flow with this config, output folder and schedules.

    Every scheduled run uses the same parameters, so with the default run id (made from the config) each one
    reopens the same run folder and recomputes only the stages whose code or inputs changed.
    """
    from scanfleet.flows.reconstruct import reconstruct_flow

    config = _config_dict(config)
    name = name or f"{config['scene']}-{config['preset']}-r{config['robots']}"
    return reconstruct_flow.to_deployment(
        name=name, schedules=make_schedules(cron, interval_s), paused=False, tags=list(tags),
        description=f"scanfleet reconstruction of {config['scene']} ({config['preset']}, {config['robots']} robots) "
                    f"into {Path(out_dir).resolve()}",
        parameters={"config": config, "out_dir": str(Path(out_dir).resolve()), "run_id": run_id, "resume": False,
                    "progress": False},
        entrypoint_type=EntrypointType.MODULE_PATH)


def watch_bags_deployment(folder: str | Path, out_dir: str | Path = "runs", *, interval_s: float = 60.0,
                          config: dict | None = None, replay: str = DEFAULT_REPLAY, name: str | None = None,
                          settle_s: float = DEFAULT_SETTLE_S, tags: Iterable[str] = ("scanfleet",)):
    """A RunnerDeployment of `watch_bags` that looks at `folder` every `interval_s` seconds."""
    if not isinstance(replay, str):
        raise ConfigError("a deployment's replay must be an import path 'module:function' (it is sent to the server as text)")
    folder = Path(folder).resolve()
    return watch_bags.to_deployment(
        name=name or folder.name or "bags", schedules=make_schedules(None, interval_s), paused=False, tags=list(tags),
        description=f"replay each new bag of {folder} into {Path(out_dir).resolve()}",
        parameters={"folder": str(folder), "out_dir": str(Path(out_dir).resolve()), "config": config,
                    "replay": replay, "settle_s": settle_s},
        entrypoint_type=EntrypointType.MODULE_PATH)


def build_deployments(reconstruct_cron: str | Iterable[str] | None = None,
                      reconstruct_interval_s: float | Iterable[float] | None = None, config: Any = None,
                      out_dir: str | Path = "runs", *, run_id: str | None = None, name: str | None = None,
                      bag_folder: str | Path | None = None, bag_interval_s: float = 60.0,
                      replay: str = DEFAULT_REPLAY, replay_config: dict | None = None) -> list:
    """The deployments `serve_flows` serves: reconstruct, plus watch-bags when a bag folder is given."""
    deployments = [reconstruct_deployment(config, out_dir, cron=reconstruct_cron, interval_s=reconstruct_interval_s,
                                          name=name, run_id=run_id)]
    if bag_folder is not None:
        deployments.append(watch_bags_deployment(bag_folder, out_dir, interval_s=bag_interval_s, config=replay_config,
                                                 replay=replay))
    return deployments


def serve_flows(reconstruct_cron: str | Iterable[str] | None = None,
                reconstruct_interval_s: float | Iterable[float] | None = None, config: Any = None,
                out_dir: str | Path = "runs", *, run_id: str | None = None, name: str | None = None,
                bag_folder: str | Path | None = None, bag_interval_s: float = 60.0, replay: str = DEFAULT_REPLAY,
                replay_config: dict | None = None, limit: int | None = None, pause_on_shutdown: bool = True) -> None:
    """Register the deployments and serve them until interrupted (Ctrl-C pauses their schedules by default)."""
    from prefect import serve

    deployments = build_deployments(reconstruct_cron, reconstruct_interval_s, config, out_dir, run_id=run_id, name=name,
                                    bag_folder=bag_folder, bag_interval_s=bag_interval_s, replay=replay,
                                    replay_config=replay_config)
    from prefect.settings import get_current_settings

    if not get_current_settings().api.url:  # from the environment or the active Prefect profile
        log.warning("PREFECT_API_URL is not set: Prefect would use a temporary server that lives only as long as this "
                    "process, without a UI. Start one with `prefect server start` and export "
                    "PREFECT_API_URL=http://127.0.0.1:4200/api")
    for deployment in deployments:
        log.info("serving %s/%s (%s)", deployment.flow_name, deployment.name,
                 ", ".join(_describe(s) for s in deployment.schedules or []) or "no schedule: trigger it by hand")
    serve(*deployments, limit=limit, pause_on_shutdown=pause_on_shutdown, print_starting_message=False)


def _describe(schedule: Any) -> str:
    inner = getattr(schedule, "schedule", schedule)
    if getattr(inner, "cron", None):
        return f"cron {inner.cron}"
    if getattr(inner, "interval", None):
        return f"every {inner.interval.total_seconds():g} s"
    return str(inner)


# -- watching a folder of bags ----------------------------------------------------------------------


def find_bags(folder: str | Path) -> list[Path]:
    """Finished bags directly in `folder`: `.bag`/`.mcap` files and ROS2 bag folders that have their metadata.yaml."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"bag folder {folder} does not exist")
    bags = []
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):
            continue
        if entry.is_file() and entry.suffix in BAG_FILE_SUFFIXES:
            bags.append(entry)
        elif entry.is_dir() and (entry / ROS2_BAG_METADATA).is_file():
            bags.append(entry)
    return bags


def bag_fingerprint(bag: Path) -> dict[str, int]:
    """Total size and newest modification time (ns) of a bag file or of the files of a bag folder."""
    files = [bag] if bag.is_file() else [p for p in bag.rglob("*") if p.is_file()]
    stats = [p.stat() for p in files]
    return {"size": sum(s.st_size for s in stats), "mtime_ns": max((s.st_mtime_ns for s in stats), default=0)}


def ledger_path(out_dir: str | Path) -> Path:
    """Where the watcher records the bags it has replayed (a JSON file in out_dir)."""
    return Path(out_dir) / LEDGER_NAME


def read_ledger(out_dir: str | Path) -> dict[str, dict[str, Any]]:
    """The replay ledger: absolute bag path -> fingerprint, status ('replayed' or 'failed'), attempts, run id, error."""
    path = ledger_path(out_dir)
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"the replay ledger {path} is not valid JSON ({exc}); fix or delete it "
                         f"(deleting it replays every bag again)") from None


def pending_bags(folder: str | Path, out_dir: str | Path, settle_s: float = DEFAULT_SETTLE_S,
                 max_attempts: int = DEFAULT_MAX_ATTEMPTS) -> list[Path]:
    """Bags of `folder` to replay now: new or changed since their replay, unchanged for `settle_s` seconds,
    and not failed `max_attempts` times already."""
    ledger = read_ledger(out_dir)
    now_ns = time.time_ns()
    pending = []
    for bag in find_bags(folder):
        fingerprint = bag_fingerprint(bag)
        if now_ns - fingerprint["mtime_ns"] < settle_s * 1e9:
            log.info("bag %s changed less than %g s ago; replaying it once it settles", bag, settle_s)
            continue
        entry = ledger.get(str(bag.resolve()))
        if entry is not None and entry.get("fingerprint") == fingerprint:
            if entry.get("status") == "replayed" or entry.get("attempts", 0) >= max_attempts:
                continue
        pending.append(bag)
    return pending


def resolve_replay(replay: str | Callable[..., Any]) -> Callable[..., Any]:
    """The replay callable from a callable or an import path 'module:function' (or 'module.function')."""
    if callable(replay):
        return replay
    module_name, _, attribute = replay.partition(":") if ":" in replay else replay.rpartition(".")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        hint = (" (the replay flow is not written yet; pass replay='package.module:function')"
                if replay == DEFAULT_REPLAY else "")
        raise ConfigError(f"cannot import the replay function {replay!r}: {exc}{hint}") from None
    try:
        return getattr(module, attribute)
    except AttributeError:
        raise ConfigError(f"module {module_name!r} has no {attribute!r} (replay={replay!r})") from None


def replay_new_bags(folder: str | Path, out_dir: str | Path, replay_fn: str | Callable[..., Any] = DEFAULT_REPLAY,
                    config: dict | None = None, settle_s: float = DEFAULT_SETTLE_S,
                    max_attempts: int = DEFAULT_MAX_ATTEMPTS) -> list[dict[str, Any]]:
    """Replay each pending bag once with `replay_fn(bag=..., out_dir=..., config=...)`; return what this call did.

    The ledger is written after each bag, so a watcher killed mid-way does not replay finished bags again;
    a lock file makes a second watcher on the same out_dir skip its turn instead of replaying the same bag.
    A failed replay is recorded and tried again on later calls, up to `max_attempts` times.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"{LEDGER_NAME}.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("another watcher is replaying bags into %s; skipping this turn", out)
            return []
        bags = pending_bags(folder, out, settle_s, max_attempts)
        if not bags:
            return []
        replay = resolve_replay(replay_fn)
        done = []
        for bag in bags:
            key = str(bag.resolve())
            ledger = read_ledger(out)
            fingerprint = bag_fingerprint(bag)
            previous = ledger.get(key, {})
            attempts = (previous.get("attempts", 0) if previous.get("fingerprint") == fingerprint else 0) + 1
            entry: dict[str, Any] = {"fingerprint": fingerprint, "attempts": attempts,
                                     "at": _dt.datetime.now(_dt.timezone.utc).isoformat()}
            log.info("replaying bag %s (attempt %d)", bag, attempts)
            try:
                result = replay(bag=str(bag), out_dir=str(out), config=config)
            except Exception as exc:  # noqa: BLE001  (one bad bag must not stop the others)
                log.exception("replay of bag %s failed", bag)
                entry.update(status="failed", error=f"{type(exc).__name__}: {exc}")
                if attempts >= max_attempts:
                    log.error("bag %s failed %d times; not trying it again until it changes", bag, attempts)
            else:
                run_id = result.get("run_id") if isinstance(result, dict) else getattr(result, "run_id", None)
                entry.update(status="replayed", run_id=run_id)
            ledger[key] = entry
            atomic_write_json(ledger_path(out), ledger)
            done.append({"bag": key, **entry})
        return done


@flow(name="watch-bags", log_prints=False, validate_parameters=False)
def watch_bags(folder: str, out_dir: str = "runs", config: dict | None = None, replay: str = DEFAULT_REPLAY,
               settle_s: float = DEFAULT_SETTLE_S, max_attempts: int = DEFAULT_MAX_ATTEMPTS) -> list[dict]:
    """Replay every bag of `folder` not replayed yet (one replay call per bag); fails if any replay failed."""
    done = replay_new_bags(folder, out_dir, replay, config, settle_s, max_attempts)
    failed = [d["bag"] for d in done if d["status"] == "failed"]
    if failed:
        raise ScanfleetError(f"{len(failed)} of {len(done)} replays failed: {', '.join(failed)} "
                             f"(see the ledger {ledger_path(out_dir)})")
    return done


# -- command line (until `scanfleet serve` wraps serve_flows) -----------------------------------------


def main(argv: list[str] | None = None) -> None:
    """`python -m scanfleet.flows.serve`: build the run config from the usual options and serve."""
    parser = argparse.ArgumentParser(prog="python -m scanfleet.flows.serve", description=main.__doc__)
    parser.add_argument("--preset", default="default")
    parser.add_argument("--scene")
    parser.add_argument("--robots", type=int)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--config", help="a JSON or TOML config file")
    parser.add_argument("--set", dest="set_", action="append", default=[], metavar="KEY=VALUE", help="section.key=value (repeatable)")
    parser.add_argument("--out", default="runs", help="runs are written to OUT/<run_id>/")
    parser.add_argument("--run-id")
    parser.add_argument("--name", help="deployment name (default <scene>-<preset>-r<robots>)")
    parser.add_argument("--cron", action="append", default=[], help="cron schedule, e.g. '0 2 * * *' (repeatable)")
    parser.add_argument("--interval", type=float, action="append", default=[], help="interval schedule in seconds (repeatable)")
    parser.add_argument("--bags", help="also watch this folder and replay each new bag")
    parser.add_argument("--bag-interval", type=float, default=60.0, help="seconds between looks at the bag folder")
    parser.add_argument("--replay", default=DEFAULT_REPLAY, help="replay function as module:function")
    parser.add_argument("--limit", type=int, help="most flow runs at once")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("scanfleet").setLevel(logging.INFO)
    overrides = {k: v for k, v in (("scene", args.scene), ("robots", args.robots), ("seed", args.seed)) if v is not None}
    try:
        overrides.update(parse_set_options(args.set_))
        config = build_config(args.preset, args.config, overrides)
        serve_flows(args.cron or None, args.interval or None, config, args.out, run_id=args.run_id, name=args.name,
                    bag_folder=args.bags, bag_interval_s=args.bag_interval, replay=args.replay, limit=args.limit)
    except ScanfleetError as exc:
        raise SystemExit(f"error: {exc}") from None


if __name__ == "__main__":
    # run main() of the importable module, not of __main__, so the flows' entrypoints name scanfleet.flows.serve
    from scanfleet.flows.serve import main as _main

    _main()
