"""The `scanfleet` command line."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import List, Optional

import typer

from scanfleet.errors import ConfigError, ScanfleetError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Multi-robot autonomous 3D reconstruction: simulate, run, inspect and export.")
log = logging.getLogger("scanfleet")


_VERBOSE = False


class _NoScanfleetTracebacks(logging.Filter):
    """Drops the traceback Prefect logs for a flow or task that raised a ScanfleetError: the CLI prints its message
    and hint (``-v`` keeps the traceback)."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not isinstance(exc, ScanfleetError)


def _setup_logging(verbose: bool) -> None:
    global _VERBOSE
    _VERBOSE = verbose
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("scanfleet").setLevel(logging.DEBUG if verbose else logging.INFO)
    if not verbose:
        for name in ("prefect.flow_runs", "prefect.task_runs"):
            logging.getLogger(name).addFilter(_NoScanfleetTracebacks())


def _fail(exc: Exception) -> None:
    """Print a ScanfleetError's message and hint (its traceback with -v) and exit: 2, or 128 + signal for a stopped run."""
    if _VERBOSE:
        import traceback

        typer.echo("".join(traceback.format_exception(exc)), err=True)
    message, hint = getattr(exc, "message", str(exc)), getattr(exc, "hint", "")
    code = getattr(exc, "exit_code", 2)
    typer.secho(f"{'stopped' if code != 2 else 'error'}: {message}", fg=typer.colors.YELLOW if code != 2 else typer.colors.RED,
                err=True)
    if hint:
        typer.secho(f"hint: {hint}", err=True)
    raise typer.Exit(code)


SceneOpt = typer.Option(None, "--scene", help="built-in scene name (see `scanfleet scenes`) or a mesh file (PLY/OBJ/GLB)")
RobotsOpt = typer.Option(None, "--robots", help="number of robots")
PresetOpt = typer.Option("default", "--preset", help="smoke (tiny, for tests) | default (what `make run` uses) | paper")
OutOpt = typer.Option(Path("runs"), "--out", help="runs are written to OUT/<run_id>/")
SeedOpt = typer.Option(None, "--seed", help="seed of the scene generator and every random choice")
SetOpt = typer.Option(None, "--set", help="override a config field: --set section.key=value (repeatable)")
ConfigOpt = typer.Option(None, "--config", help="a JSON or TOML config file (applied after the preset, before --set)")
VariantOpt = typer.Option(None, "--variant", help="V1 (frontier swarm) .. V6 (the full method), or ACAMS / MS3DSR "
                          "(re-implemented baselines); see scanfleet.variants")
ViewerOpt = typer.Option(None, "--viewer", help="live view of each iteration: rerun (needs the extra: pip install 'scanfleet[viewer]')")
ViewerSaveOpt = typer.Option(None, "--viewer-save", help="write the viewer's recording to this .rrd file instead of spawning the viewer")


def build_run_config(scene, robots, preset, seed, set_, config_file, trajectory=None, variant=None):
    """The effective run config from the shared CLI options."""
    from scanfleet.config import parse_set_options
    from scanfleet.configure import build_config

    overrides = {} if variant is None else {"variant": variant}
    if scene is not None:
        overrides["scene"] = scene
    if robots is not None:
        overrides["robots"] = robots
    if seed is not None:
        overrides["seed"] = seed
    if trajectory is not None:
        overrides["capture.source"] = "trajectory"
        overrides["capture.trajectory"] = str(Path(trajectory).resolve())
    overrides.update(parse_set_options(set_ or []))
    return build_config(preset, str(config_file) if config_file else None, overrides)


scenes_app = typer.Typer(add_completion=False, help="List the built-in scenes, export one, or check a mesh.")
app.add_typer(scenes_app, name="scenes")


@scenes_app.callback(invoke_without_command=True)
def scenes(ctx: typer.Context,
           export: Optional[str] = typer.Option(None, "--export", help="write this scene's ground-truth meshes (whole and observable) and instance table"),
           out: Path = typer.Option(Path("."), "--out", help="folder for --export"),
           seed: int = typer.Option(0, "--seed")) -> None:
    """List the built-in scenes, or export one's ground truth (whole and observable mesh PLY, instances Parquet)."""
    if ctx.invoked_subcommand is not None:
        return
    _setup_logging(False)
    try:
        from scanfleet.flows.local import export_scene, scene_summaries

        if export:
            paths = export_scene(export, out, seed)
            typer.echo("wrote " + ", ".join(str(p) for p in paths))
            return
        for line in scene_summaries(seed):
            typer.echo(line)
    except ScanfleetError as exc:
        _fail(exc)


@scenes_app.command("check")
def scenes_check(mesh: str = typer.Argument(..., help="a mesh file (PLY/OBJ/GLB, any supported layout) or a built-in scene name"),
                 up_axis: str = typer.Option("auto", "--up-axis", help="z | y (Habitat) | auto (y for .glb/.gltf)"),
                 scale: float = typer.Option(1.0, "--scale", help="metres per file unit (0.001 for millimetres)"),
                 layout: str = typer.Option("auto", "--layout", help="auto | replica | habitat | scannet | sidefile"),
                 picture: Optional[Path] = typer.Option(None, "--picture", help="top-down picture (default <name>_check.png here)"),
                 verbose: bool = typer.Option(False, "--verbose", "-v")) -> None:
    """Print a mesh's floor height, free and reachable floor area, rooms and instances per class; draw it top-down."""
    _setup_logging(verbose)
    try:
        from scanfleet.flows.local import check_scene_file

        lines, path, usable = check_scene_file(mesh, up_axis, scale, layout, picture)
        for line in lines:
            typer.echo(line)
        typer.echo(f"picture      {path}")
        if not usable:
            raise typer.Exit(1)
    except ScanfleetError as exc:
        _fail(exc)


@app.command()
def run(scene: Optional[str] = SceneOpt, robots: Optional[int] = RobotsOpt, preset: str = PresetOpt, out: Path = OutOpt,
        seed: Optional[int] = SeedOpt, set_: Optional[List[str]] = SetOpt, config: Optional[Path] = ConfigOpt,
        variant: Optional[str] = VariantOpt,
        trajectory: Optional[Path] = typer.Option(None, "--trajectory", help="scripted capture: Parquet/CSV of poses per robot"),
        run_id: Optional[str] = typer.Option(None, "--run-id", help="name of the run folder (default: from the config)"),
        resume: Optional[str] = typer.Option(None, "--resume", help="resume the run with this id from its last completed stage"),
        no_prefect: bool = typer.Option(False, "--no-prefect", help="run the stages inline, without a Prefect flow"),
        viewer: Optional[str] = ViewerOpt, viewer_save: Optional[Path] = ViewerSaveOpt,
        verbose: bool = typer.Option(False, "--verbose", "-v")) -> None:
    """Run the reconstruction flow on a scene and print a summary."""
    _setup_logging(verbose)
    try:
        from scanfleet.flows.local import resume_config

        if resume:
            cfg = resume_config(out, resume)
            run_id = resume
            if set_:  # only the resource caps may change on resume: they change no result
                from scanfleet.config import apply_overrides, parse_set_options

                extra = parse_set_options(set_)
                if any(not k.startswith("limits.") for k in extra):
                    raise ScanfleetError("--resume keeps the run's config; only --set limits.*=... may be given with it")
                cfg = apply_overrides(cfg, extra)
        else:
            cfg = build_run_config(scene, robots, preset, seed, set_, config, trajectory, variant)
        result = _run(cfg, out, run_id, bool(resume), no_prefect, viewer, viewer_save)
    except ScanfleetError as exc:
        _fail(exc)
    _print_summary(result)


def _print_summary(result: dict) -> None:
    typer.echo(f"\nrun {result['run_id']}: {result['iterations']} iterations, {result['views']} views, "
               f"{result['wall_s']:.1f} s ({result['stages_recomputed']} stages computed, {result['stages_cached']} cached)")
    typer.echo(f"  folder: {result['run_dir']}")
    for name, value in result["metrics"].items():
        typer.echo(f"  {name:28s} {value:.4g}")


@app.command()
def replay(paths: List[Path] = typer.Argument(..., help="ROS1 .bag files or ROS2 bag folders (several: one robot each)"),
           robots_from_namespaces: bool = typer.Option(False, "--robots-from-namespaces", help="robots from /tb0/, /tb1/ ... namespaces"),
           frames_per_iteration: Optional[int] = typer.Option(None, "--frames-per-iteration", help="frames over all robots per iteration (0: by time; default replay.frames_per_iteration)"),
           iteration_seconds: float = typer.Option(0.0, "--iteration-seconds", help="seconds of recording per iteration"),
           estimate_starts: bool = typer.Option(False, "--estimate-start-transforms", help="place robots by ICP of their first depth frames"),
           robot_start: Optional[List[str]] = typer.Option(None, "--robot-start", help="NS=x,y,z,yaw_deg or NS=tx,ty,tz,qw,qx,qy,qz: "
                                                            "a robot's start transform world <- odom (repeatable; see [[replay.robots]])"),
           robot_extrinsic: Optional[List[str]] = typer.Option(None, "--robot-extrinsic", help="NS=tx,ty,tz,qw,qx,qy,qz: a robot's "
                                                                "T265 -> camera extrinsic (repeatable)"),
           scene: Optional[str] = typer.Option("", "--scene", help="ground truth to measure against (for simulated recordings)"),
           preset: str = PresetOpt, out: Path = OutOpt, seed: Optional[int] = SeedOpt, set_: Optional[List[str]] = SetOpt,
           config: Optional[Path] = ConfigOpt, run_id: Optional[str] = typer.Option(None, "--run-id"),
           no_prefect: bool = typer.Option(False, "--no-prefect"), viewer: Optional[str] = ViewerOpt,
           viewer_save: Optional[Path] = ViewerSaveOpt, verbose: bool = typer.Option(False, "--verbose", "-v")) -> None:
    """Replay recorded robots through the iteration DAG (maps and every artifact as in simulation)."""
    _setup_logging(verbose)
    try:
        for path in paths:
            if not path.exists():
                raise ScanfleetError(f"recording {path} does not exist")
        from scanfleet.config import apply_overrides
        from scanfleet.flows.replay import replay_config, replay_run_id

        base = build_run_config(None, None, preset, seed, set_, config)
        cfg = replay_config([str(p) for p in paths], base.to_dict(), robots_from_namespaces, frames_per_iteration, scene or "")
        cfg = apply_overrides(cfg, {"replay.iteration_seconds": iteration_seconds, "replay.estimate_start_transforms": estimate_starts})
        if robot_start or robot_extrinsic:
            from scanfleet.config import robots_with_cli_entries

            cfg = apply_overrides(cfg, {"replay.robots": robots_with_cli_entries(cfg.replay.robots, robot_start or [], robot_extrinsic or [])})
        run_id = run_id or replay_run_id([str(p) for p in paths], cfg)
        result = _run(cfg, out, run_id, False, no_prefect, viewer, viewer_save)
    except ScanfleetError as exc:
        _fail(exc)
    _print_summary(result)


def _run(cfg, out: Path, run_id: str | None, resume: bool, no_prefect: bool, viewer: str | None = None,
         viewer_save: Path | None = None) -> dict:
    from scanfleet.flows.local import default_run_id, run_inline
    from scanfleet.viewer import check_viewer

    viewer = viewer or ("rerun" if viewer_save else None)
    check_viewer(viewer)  # a missing extra fails here, before the run starts
    options = {"kind": viewer, "name": run_id or default_run_id(cfg), "save": str(viewer_save) if viewer_save else None}
    if no_prefect:
        return run_inline(cfg, out, run_id, resume, options if viewer else None)
    from scanfleet.flows.reconstruct import reconstruct_flow

    return reconstruct_flow(cfg.to_dict(), str(out), run_id, resume, viewer=options if viewer else None)


@app.command()
def dag(fmt: str = typer.Option("text", "--format", help="text | dot (graphviz) | mermaid"),
        png: Optional[Path] = typer.Option(None, "--png", help="also draw the DAG to this PNG file")) -> None:
    """Print the iteration's cached stages with their inputs, outputs, config sections and code modules."""
    _setup_logging(False)
    try:
        from scanfleet.flows.local import describe_dag

        typer.echo(describe_dag(fmt, png))
        if png is not None:
            typer.echo(f"wrote {png}")
    except ScanfleetError as exc:
        _fail(exc)


@app.command()
def record(dest: Path = typer.Argument(..., help="bag to write: a .bag file (ROS1) or a folder (ROS2)"),
           run_id: Optional[str] = typer.Option(None, "--run", help="record the frames of this finished run (else render the capture the options describe)"),
           fmt: str = typer.Option("ros1", "--format", help="ros1 | ros2-sqlite3 | ros2-mcap"),
           color_encoding: str = typer.Option("bgra8", "--color-encoding", help="bgra8 | rgb8 | bgr8 | png | jpeg"),
           depth_encoding: str = typer.Option("16UC1", "--depth-encoding", help="16UC1 (mm) | 32FC1 (m)"),
           scene: Optional[str] = SceneOpt, robots: Optional[int] = RobotsOpt, preset: str = PresetOpt, out: Path = OutOpt,
           seed: Optional[int] = SeedOpt, set_: Optional[List[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """Write simulated frames as a ROS bag with the Azure Kinect + T265 topics that `replay` reads."""
    _setup_logging(False)
    try:
        from scanfleet.flows.local import capture_frames, record_bag, run_frames

        if run_id:
            frames = run_frames(out, run_id)
        else:
            frames = capture_frames(build_run_config(scene, robots, preset, seed, set_, config))
        path = record_bag(frames, dest, fmt, color_encoding, depth_encoding)
        robots_seen = sorted({f.robot for f in frames})
        typer.echo(f"wrote {len(frames)} frames of robots {robots_seen} to {path}"
                   + (" (replay with --robots-from-namespaces)" if len(robots_seen) > 1 else ""))
    except ScanfleetError as exc:
        _fail(exc)


@app.command(name="rerun")
def rerun_command(run_id: str = typer.Argument(..., help="the parent run"),
                  from_iter: int = typer.Option(..., "--from-iter", help="iteration to re-run"),
                  stage: str = typer.Option(..., "--stage", help="first stage to re-run: generate_tasks | cluster | plan_paths"),
                  set_: Optional[List[str]] = SetOpt, out: Path = OutOpt,
                  new_id: Optional[str] = typer.Option(None, "--run-id", help="id of the new run")) -> None:
    """Re-run one iteration's stages from STAGE on with changed settings, from the stored inputs, as a new run."""
    _setup_logging(False)
    try:
        from scanfleet.config import parse_set_options
        from scanfleet.flows.local import rerun

        result = rerun(out, run_id, from_iter, stage, parse_set_options(set_ or []), new_id)
    except ScanfleetError as exc:
        _fail(exc)
    typer.echo(f"new run {result['run_id']} (parent {result['parent']}, iteration {result['iteration']})")
    for row in result["stages"]:
        if not row["stage"].startswith("T_"):
            typer.echo(f"  {row['stage']:16s} {'from the cache' if row['cache_hit'] else 'recomputed'}")
    for stage_name, entry in result["diff"].items():
        typer.echo(f"  {stage_name}: changed {entry['changed'] or 'nothing'}")
        for move in entry.get("tasks_changed_robot", []):
            typer.echo(f"    task {move['task_id']}: robot {move['from']} -> {move['to']}")
        for robot, change in entry.get("tours_changed", {}).items():
            typer.echo(f"    robot {robot} tour: {change['from']} -> {change['to']}")


@app.command()
def bench(preset: str = typer.Option("smoke", "--preset", help="bench preset: smoke (CI) | default (hours) | paper"),
          out: Path = OutOpt,
          dask_address: Optional[str] = typer.Option(None, "--dask-address", help="an existing Dask scheduler (default: a local cluster)"),
          workers: Optional[int] = typer.Option(None, "--workers", help="local Dask workers"),
          scenes: Optional[List[str]] = typer.Option(None, "--scene", help="narrow the sweep to these scenes (repeatable)"),
          variants: Optional[List[str]] = typer.Option(None, "--variant", help="narrow the sweep to these variants (repeatable)"),
          seeds: Optional[List[str]] = typer.Option(None, "--seed", help="seeds: an integer or an inclusive range A..B "
                                                                           "(repeatable: --seed 0..4, --seed 0 --seed 3)"),
          results: Optional[Path] = typer.Option(Path("bench/results"), "--results",
                                                 help="keep each finished run's row here; skip the cells already here"),
          oracle: bool = typer.Option(False, "--oracle", help="also run each layout's exhaustive capture (the ceiling), "
                                                               "on the workers beside the runs; kept in the results "
                                                               "folder (<scene>/ORACLE/) and never run twice"),
          from_results: bool = typer.Option(False, "--from-results",
                                            help="run nothing: the tables from the newest kept results cell of each "
                                                 "scene, variant and seed (cells of several commits in one report)"),
          set_: Optional[List[str]] = SetOpt) -> None:
    """Run scenes x variants x seeds as one Prefect flow on Dask and write the paper's tables and plots."""
    _setup_logging(False)
    try:
        from scanfleet.config import parse_seeds, parse_set_options
        from scanfleet.flows.bench import report_from_results, run_bench

        seeds = parse_seeds(seeds) if seeds else None
        if from_results:
            if set_:
                raise ConfigError("--from-results reads the kept cells as they are; --set has nothing to change there")
            if oracle:
                raise ConfigError("--from-results runs nothing, and reads the ceilings kept in the results folder; run "
                                  "them with `scanfleet bench --oracle` (it skips the cells already kept)")
            report = report_from_results(preset, out, scenes or None, variants or None, seeds or None,
                                         results or Path("bench/results"))
            for note in report["cells"]["replaced"]:
                typer.echo(f"note: {note}")
        else:
            report = run_bench(preset, out, dask_address, workers, scenes or None, variants or None, seeds or None,
                               parse_set_options(set_ or []) or None, results_dir=results, oracle=oracle)
    except ScanfleetError as exc:
        _fail(exc)
    for key in ("summary_md", "summary_csv"):
        if key in report:
            typer.echo(f"wrote {report[key]}")
    typer.echo(json.dumps({k: v for k, v in report.items() if isinstance(v, (int, float, str))}, indent=1))


@app.command()
def serve(cron: Optional[List[str]] = typer.Option(None, "--cron", help="cron schedule of the reconstruct flow, e.g. '0 2 * * *' (repeatable)"),
          interval: Optional[List[float]] = typer.Option(None, "--interval", help="interval schedule in seconds (repeatable)"),
          bags: Optional[Path] = typer.Option(None, "--bags", help="also watch this folder and replay each new bag"),
          bag_interval: float = typer.Option(60.0, "--bag-interval", help="seconds between looks at the bag folder"),
          name: Optional[str] = typer.Option(None, "--name", help="deployment name (default <scene>-<preset>-r<robots>)"),
          scene: Optional[str] = SceneOpt, robots: Optional[int] = RobotsOpt, preset: str = PresetOpt, out: Path = OutOpt,
          seed: Optional[int] = SeedOpt, set_: Optional[List[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """Register the reconstruct (and bag-watching replay) flows as Prefect deployments and serve them."""
    _setup_logging(False)
    try:
        from scanfleet.flows.serve import DEFAULT_REPLAY, serve_flows

        cfg = build_run_config(scene, robots, preset, seed, set_, config)
        serve_flows(cron or None, interval or None, cfg.to_dict(), out, name=name, bag_folder=bags,
                    bag_interval_s=bag_interval, replay=DEFAULT_REPLAY)
    except ScanfleetError as exc:
        _fail(exc)


@app.command()
def export(run_id: str = typer.Argument(..., help="run id (folder name under --out)"), out: Path = OutOpt,
           to: Optional[Path] = typer.Option(None, "--to", help="destination folder (default: RUN/export)"),
           colmap: bool = typer.Option(False, "--colmap", help="also a COLMAP model (cameras, images, TSDF points)"),
           nerfstudio: bool = typer.Option(False, "--nerfstudio", help="also a nerfstudio transforms.json with the images")) -> None:
    """Write a finished run's TSDF mesh as PLY (and COLMAP / nerfstudio exports of its frames)."""
    _setup_logging(False)
    try:
        from scanfleet.flows.local import export_run

        for line in export_run(out, run_id, to, colmap, nerfstudio):
            typer.echo(line)
    except ScanfleetError as exc:
        _fail(exc)


@app.command()
def inspect(run_id: str = typer.Argument(..., help="run id (folder name under --out)"), out: Path = OutOpt,
            query: str = typer.Option("", "--query", help="rank the run's 3D instances by text similarity, e.g. 'office chair'"),
            top: int = typer.Option(10, "--top", help="instances listed by --query")) -> None:
    """Print a run's status, metrics and pictures (with --query: its instances ranked by similarity to a phrase)."""
    _setup_logging(False)
    if query:
        try:
            from scanfleet.inspect import Run, query_instances

            ranked = query_instances(Run(out, run_id), query, top)
            typer.echo(f"run {run_id}: instances ranked by similarity to {query!r}")
            for row in ranked.itertuples(index=False):
                typer.echo(f"  {row.rank:3d}  {row.similarity:6.3f}  instance {row.instance_id:4d}  {row.label:20s} "
                           f"C1 {row.objectness:.2f}  {row.point_count:6d} points  at ({row.cx:.2f}, {row.cy:.2f}, {row.cz:.2f}) m")
        except ScanfleetError as exc:
            _fail(exc)
        return
    try:
        from scanfleet.inspect import Run

        run = Run(out, run_id)
        manifest = run.manifest
        typer.echo(f"run {run_id}: {manifest.get('status')}, {manifest.get('iterations_done', 0)} iterations, "
                   f"{manifest.get('views_done', 0)} views; scene {manifest['config']['scene']}, {manifest['config']['robots']} robots")
        if "metrics" in run.final_tables():
            metrics = run.final_table("metrics").to_pydict()
            for name, value in zip(metrics["name"], metrics["value"]):
                typer.echo(f"  {name:28s} {value:.4g}")
        for png in (p for p in run.final_files() if p.suffix == ".png"):
            typer.echo(f"  picture: {png}")
    except ScanfleetError as exc:
        _fail(exc)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
