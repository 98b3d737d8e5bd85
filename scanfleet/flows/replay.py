"""The `replay` Prefect flow: recorded robots through the same iteration DAG as the simulator."""

from __future__ import annotations

import scanfleet.flows  # noqa: F401  (Prefect defaults before prefect is imported)

from pathlib import Path

from prefect import flow

from scanfleet.config import apply_overrides, config_from_dict
from scanfleet.configure import build_config
from scanfleet.flows.reconstruct import PrefectExecutor
from scanfleet.run.pipeline import default_run_id, run_reconstruction


def replay_config(bags: list[str], config: dict | None = None, robots_from_namespaces: bool = False,
                  frames_per_iteration: int | None = None, scene: str = ""):
    """The run config of a replay of `bags`, on top of a config dict (or the default preset)."""
    base = config_from_dict(config) if config else build_config("default")
    overrides = {"capture.source": "replay", "replay.paths": ",".join(str(Path(b).resolve()) for b in bags),
                 "replay.robots_from_namespaces": robots_from_namespaces, "scene": scene}
    if frames_per_iteration is not None:
        overrides["replay.frames_per_iteration"] = frames_per_iteration
    return apply_overrides(base, overrides)


def replay_run_id(bags: list[str], cfg) -> str:
    """replay-<first bag's name>-<config hash>."""
    return f"replay-{Path(bags[0]).stem}-{default_run_id(cfg).split('-')[-1]}"


@flow(name="replay", log_prints=False, validate_parameters=False)
def replay_flow(bag: str | list[str], out_dir: str = "runs", config: dict | None = None, robots_from_namespaces: bool = True,
                run_id: str | None = None, progress: bool = False) -> dict:
    """Replay one recording (or several, one robot each); returns the run summary as a dict."""
    bags = [bag] if isinstance(bag, (str, Path)) else list(bag)
    cfg = replay_config(bags, config, robots_from_namespaces)
    summary = run_reconstruction(cfg, out_dir, run_id or replay_run_id(bags, cfg), executor=PrefectExecutor(), progress=progress)
    return {**summary.__dict__, "run_dir": str(summary.run_dir)}
