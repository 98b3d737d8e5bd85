"""Read what runs stored: list runs, walk iterations, stages and artifacts, load them as tables, query with SQL.

Nothing here knows today's stage or artifact names: stages are the folders of an iteration that have a
done marker, and a stage's artifacts are the outputs its marker lists (with their SHA-256), so stages
and artifacts added later are found the same way. Every per-iteration artifact is read through
`scanfleet.store.read_verified`, so a damaged file is an error instead of wrong data.

    from scanfleet.inspect import Run, list_runs, load_run

    list_runs("runs")                                   # one row per run: status, scene, metrics, ...
    run = load_run()                                    # the newest run under runs/
    run.iterations(); run.stages(0); run.artifacts(0)   # what was stored
    run.frame("occupancy_cells", 2)                     # pandas; .table() for Arrow, .polars() for polars
    run.across("viewpoints")                            # every iteration, with an `iteration` column
    run.sql("SELECT stage, sum(wall_s) FROM timings GROUP BY stage")
"""

from __future__ import annotations

import json
import logging
import os
import re
from functools import cached_property
from pathlib import Path
from typing import Any, Iterable

import pandas as pd
import pyarrow as pa

from scanfleet.errors import StoreError
from scanfleet.store import CACHE_DIR, DONE_MARKER, MANIFEST, RunStore, read_verified, sha256_file

log = logging.getLogger(__name__)

TIMINGS = "timings"  # per-iteration file written beside the stage folders, not by a stage
FINAL_VIEW_PREFIX = "final_"  # SQL views of the tables in final/ are named final_<name>
RUN_COLUMNS = ["run_id", "status", "scene", "robots", "preset", "seed", "iterations", "views", "created_at",
               "finished_at", "metrics"]


# -- listing runs -----------------------------------------------------------------------------------


def run_ids(out_dir: str | Path = "runs") -> list[str]:
    """Ids of the runs under out_dir (folders with a manifest), sorted by name."""
    out = Path(out_dir)
    if not out.is_dir():
        return []
    return sorted(p.name for p in out.iterdir() if p.is_dir() and p.name != CACHE_DIR and (p / MANIFEST).is_file())


def list_runs(out_dir: str | Path = "runs") -> pd.DataFrame:
    """One row per run under out_dir, newest first: id, status, scene, robots, preset, iterations, views, metrics."""
    rows = []
    for run_id in run_ids(out_dir):
        try:
            manifest = RunStore(out_dir, run_id).read_manifest()
        except StoreError as exc:
            log.warning("skipping run %s: %s", run_id, exc)
            rows.append({"run_id": run_id, "status": "unreadable"})
            continue
        config = manifest.get("config", {})
        rows.append({
            "run_id": run_id,
            "status": manifest.get("status"),
            "scene": config.get("scene"),
            "robots": config.get("robots"),
            "preset": config.get("preset"),
            "seed": manifest.get("seed", config.get("seed")),
            "iterations": manifest.get("iterations_done"),
            "views": manifest.get("views_done"),
            "created_at": manifest.get("created_at"),
            "finished_at": manifest.get("finished_at"),
            "metrics": manifest.get("metrics", {}),
        })
    frame = pd.DataFrame(rows, columns=RUN_COLUMNS)
    for column in ("created_at", "finished_at"):
        frame[column] = pd.to_datetime(frame[column], utc=True, errors="coerce", format="ISO8601")
    return frame.sort_values(["created_at", "run_id"], ascending=False, na_position="last").reset_index(drop=True)


def latest_run_id(out_dir: str | Path = "runs") -> str:
    """Id of the newest run (by manifest created_at) under out_dir."""
    runs = list_runs(out_dir)
    if runs.empty:
        raise StoreError(f"no runs under {Path(out_dir).resolve()} (no <run_id>/{MANIFEST}); "
                         f"make one with `scanfleet run --preset smoke --out {out_dir}`")
    return str(runs["run_id"].iloc[0])


def load_run(target: str | Path | None = None, out_dir: str | Path = "runs") -> "Run":
    """Open a run from a run folder, a folder of runs (its newest), a run id under out_dir, or None (newest in out_dir)."""
    if target is None or str(target) == "":
        return Run(out_dir, latest_run_id(out_dir))
    path = Path(target).expanduser()
    if (path / MANIFEST).is_file():
        return Run(path.parent, path.name)
    if path.is_dir() and run_ids(path):
        return Run(path, latest_run_id(path))
    return Run(out_dir, str(target))


# -- one run ----------------------------------------------------------------------------------------


def _ranges(numbers: list[int]) -> str:
    """[0, 1, 2, 5] -> '0-2, 5'."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and n == runs[-1][-1] + 1:
            runs[-1].append(n)
        else:
            runs.append([n])
    return ", ".join(str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs) or "none"


def _sql_string(value: str) -> str:
    return "'" + value.replace("'", "''") + "'"


def _sql_identifier(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


class Run:
    """A stored run: manifest, config, iterations, stages, artifacts (hash-verified), timings, metrics and SQL."""

    def __init__(self, out_dir: str | Path, run_id: str):
        self.store = RunStore(out_dir, run_id)
        if not self.store.exists():
            known = run_ids(out_dir)
            raise StoreError(f"no run {run_id!r} in {Path(out_dir).resolve()}; runs there: "
                             f"{', '.join(known) if known else 'none'}")
        self._verified: dict[Path, tuple[int, int, str]] = {}  # path -> (size, mtime_ns, hash) already checked

    def __repr__(self) -> str:
        return f"Run({str(self.store.out_dir)!r}, {self.run_id!r})"

    @property
    def run_id(self) -> str:
        """The run's id (its folder name)."""
        return self.store.run_id

    @property
    def run_dir(self) -> Path:
        """The run's folder."""
        return self.store.run_dir

    @property
    def manifest(self) -> dict[str, Any]:
        """The manifest as stored now (read on each access, so a running run shows its progress)."""
        return self.store.read_manifest()

    @cached_property
    def config(self) -> dict[str, Any]:
        """The effective config the run was made with (a plain dict, as in the manifest)."""
        return self.manifest["config"]

    @cached_property
    def run_config(self):
        """The config as scanfleet.config.RunConfig (typed sections, e.g. `.occupancy`)."""
        from scanfleet.configure import stored_config

        return stored_config(self.config)

    @property
    def status(self) -> str:
        """'running', 'complete' or whatever the manifest says."""
        return str(self.manifest.get("status"))

    # -- iterations, stages, artifacts ------------------------------------------------------------

    def iterations(self) -> list[int]:
        """Iterations that have a folder, in order."""
        return self.store.iterations()

    def _iteration(self, iteration: int) -> int:
        """Check an iteration number (negative counts from the end) and return it."""
        known = self.iterations()
        if iteration < 0 and -iteration <= len(known):
            return known[iteration]
        if iteration not in known:
            raise StoreError(f"run {self.run_id} has no iteration {iteration}; it has iterations {_ranges(known)}")
        return iteration

    def stages(self, iteration: int) -> list[str]:
        """Completed stages of an iteration (folders with a done marker), in the order they ran."""
        iteration = self._iteration(iteration)
        directory = self.store.iteration_dir(iteration)
        done = {p.name: self.store.marker(iteration, p.name) for p in directory.iterdir() if p.is_dir()}
        done = {name: marker for name, marker in done.items() if marker is not None}
        order = {}
        timings = directory / f"{TIMINGS}.parquet"
        if timings.is_file():
            try:
                for position, stage in enumerate(read_verified(timings, None).column("stage").to_pylist()):
                    order.setdefault(stage, position)
            except (StoreError, KeyError):
                pass
        return sorted(done, key=lambda s: (order.get(s, len(order)), str(done[s].get("finished_at", "")), s))

    def incomplete_stages(self, iteration: int) -> list[str]:
        """Stage folders of an iteration without a done marker (interrupted or running)."""
        iteration = self._iteration(iteration)
        directory = self.store.iteration_dir(iteration)
        return sorted(p.name for p in directory.iterdir() if p.is_dir() and not (p / DONE_MARKER).is_file())

    def marker(self, iteration: int, stage: str) -> dict[str, Any]:
        """A completed stage's done marker: cache key, output hashes, wall_s, finished_at, adopted_from_cache."""
        iteration = self._iteration(iteration)
        marker = self.store.marker(iteration, stage)
        if marker is None:
            incomplete = stage in self.incomplete_stages(iteration)
            raise StoreError(
                f"stage {stage!r} of iteration {iteration} of run {self.run_id} "
                + ("is not complete (no done marker); resume the run to finish it" if incomplete else "does not exist")
                + f"; completed stages: {', '.join(self.stages(iteration)) or 'none'}")
        return marker

    def artifacts(self, iteration: int, stage: str | None = None) -> list[str]:
        """Artifact names of one stage, or of every completed stage of the iteration (stage=None)."""
        if stage is not None:
            return sorted(self.marker(iteration, stage)["outputs"])
        names: list[str] = []
        for name in self.stages(iteration):
            names += [a for a in sorted(self.store.marker(self._iteration(iteration), name)["outputs"]) if a not in names]
        return names

    def artifact_index(self, iteration: int) -> dict[str, list[str]]:
        """Artifact name -> stages of the iteration that wrote it."""
        index: dict[str, list[str]] = {}
        iteration = self._iteration(iteration)
        for stage in self.stages(iteration):
            for name in self.store.marker(iteration, stage)["outputs"]:
                index.setdefault(name, []).append(stage)
        return index

    def _locate(self, artifact: str, iteration: int, stage: str | None) -> tuple[Path, str]:
        """(path, expected hash) of an artifact; a clear error naming what exists when it is not there."""
        iteration = self._iteration(iteration)
        if stage is None:
            index = self.artifact_index(iteration)
            stages = index.get(artifact, [])
            if not stages:
                listing = ", ".join(f"{name} ({'/'.join(s)})" for name, s in index.items()) or "none"
                raise StoreError(f"iteration {iteration} of run {self.run_id} has no artifact {artifact!r}; "
                                 f"it has: {listing}")
            if len(stages) > 1:
                raise StoreError(f"artifact {artifact!r} of iteration {iteration} was written by stages "
                                 f"{', '.join(stages)}; pass stage= to choose one")
            stage = stages[0]
        outputs = self.marker(iteration, stage)["outputs"]
        if artifact not in outputs:
            raise StoreError(f"stage {stage!r} of iteration {iteration} of run {self.run_id} has no artifact "
                             f"{artifact!r}; it wrote: {', '.join(sorted(outputs)) or 'nothing'}")
        return self.store.stage_dir(iteration, stage) / f"{artifact}.parquet", outputs[artifact]

    def path(self, artifact: str, iteration: int, stage: str | None = None) -> Path:
        """The Parquet file of an artifact (not verified; use `table` to read it)."""
        if artifact == TIMINGS and stage is None:
            return self._timings_path(iteration)
        return self._locate(artifact, iteration, stage)[0]

    # -- loading ----------------------------------------------------------------------------------

    def table(self, artifact: str, iteration: int, stage: str | None = None) -> pa.Table:
        """One artifact of one iteration as a PyArrow table, checked against the hash in its stage's marker."""
        if artifact == TIMINGS and stage is None:
            return read_verified(self._timings_path(iteration), None)
        path, expected = self._locate(artifact, iteration, stage)
        table = read_verified(path, expected)
        stat = path.stat()
        self._verified[path] = (stat.st_size, stat.st_mtime_ns, expected)
        return table

    def frame(self, artifact: str, iteration: int, stage: str | None = None) -> pd.DataFrame:
        """One artifact of one iteration as a pandas DataFrame."""
        return self.table(artifact, iteration, stage).to_pandas()

    def polars(self, artifact: str, iteration: int | None = None, stage: str | None = None):
        """One artifact as a polars DataFrame (all iterations, with an `iteration` column, when iteration is None)."""
        try:
            import polars as pl
        except ImportError:
            raise ImportError("polars is not installed; `pip install polars`, or use .table()/.frame()") from None
        table = self.across(artifact, stage) if iteration is None else self.table(artifact, iteration, stage)
        return pl.from_arrow(table)

    def across(self, artifact: str, stage: str | None = None, iterations: Iterable[int] | None = None) -> pa.Table:
        """An artifact of every iteration that has it, concatenated, with an `iteration` column first."""
        chosen = self.iterations() if iterations is None else [self._iteration(i) for i in iterations]
        pieces = []
        for iteration in chosen:
            if artifact == TIMINGS and stage is None:
                if not self._timings_path(iteration).is_file():
                    continue
            elif stage is not None:
                marker = self.store.marker(iteration, stage)
                if marker is None or artifact not in marker["outputs"]:
                    continue
            elif artifact not in self.artifact_index(iteration):
                continue
            table = self.table(artifact, iteration, stage)
            if "iteration" not in table.column_names:
                table = table.add_column(0, "iteration", pa.array([iteration] * table.num_rows, pa.int32()))
            pieces.append(table)
        if not pieces:
            known = sorted({a for i in chosen for a in self.artifact_index(i)} | {TIMINGS})
            raise StoreError(f"no iteration of run {self.run_id} has artifact {artifact!r}"
                             + (f" from stage {stage!r}" if stage else "") + f"; artifacts: {', '.join(known)}")
        return pa.concat_tables(pieces, promote_options="default")

    def _timings_path(self, iteration: int) -> Path:
        return self.store.iteration_dir(self._iteration(iteration)) / f"{TIMINGS}.parquet"

    def timings(self) -> pd.DataFrame:
        """Wall time of every stage of every iteration (iteration, stage, wall_s, cache_hit)."""
        if any(self._timings_path(i).is_file() for i in self.iterations()):
            return self.across(TIMINGS).to_pandas()
        return pd.DataFrame({"iteration": pd.Series(dtype="int32"), "stage": pd.Series(dtype="object"),
                             "wall_s": pd.Series(dtype="float64"), "cache_hit": pd.Series(dtype="bool")})

    def final_tables(self) -> list[str]:
        """Names of the Parquet tables in final/ (metrics, mesh_vertices, ...)."""
        final = self.store.final_dir
        return sorted(p.stem for p in final.glob("*.parquet")) if final.is_dir() else []

    def final_table(self, name: str) -> pa.Table:
        """A run-level table of final/ as PyArrow (no hash is recorded for these; the Parquet footer is checked)."""
        path = self.store.final_dir / f"{name}.parquet"
        if not path.is_file():
            raise StoreError(f"run {self.run_id} has no final table {name!r}"
                             + (f"; it has: {', '.join(self.final_tables())}" if self.final_tables()
                                else f" (status {self.status!r}: final/ is written when the run completes)"))
        return read_verified(path, None)

    def final_files(self) -> list[Path]:
        """Every file of final/ (tables, the PLY mesh, pictures)."""
        final = self.store.final_dir
        return sorted(p for p in final.iterdir() if p.is_file()) if final.is_dir() else []

    def metrics(self) -> pd.DataFrame:
        """The run's metrics (name, value, unit, doc) from final/metrics.parquet, or the manifest while it runs."""
        if "metrics" in self.final_tables():
            return self.final_table("metrics").to_pandas()
        stored = self.manifest.get("metrics") or {}
        return pd.DataFrame({"name": list(stored), "value": [float(v) for v in stored.values()],
                             "unit": [""] * len(stored), "doc": [""] * len(stored)})

    def scene_table(self, name: str = "instances") -> pa.Table:
        """A table of the run's scene/ folder (the ground-truth instances)."""
        path = self.run_dir / "scene" / f"{name}.parquet"
        if not path.is_file():
            present = sorted(p.stem for p in (self.run_dir / "scene").glob("*.parquet"))
            raise StoreError(f"run {self.run_id} has no scene table {name!r}; it has: {', '.join(present) or 'none'}")
        return read_verified(path, None)

    # -- decoded views ----------------------------------------------------------------------------

    def frames(self, iteration: int, stage: str | None = None, limit: int | None = None,
               rows: Iterable[int] | None = None) -> list:
        """The RGB-D frames of an iteration decoded to scanfleet.frames.Frame (only the given rows, or the first `limit`)."""
        from scanfleet.frames import table_to_frames

        table = self.table("frames", iteration, stage)
        if rows is not None:
            table = table.take(pa.array(list(rows), pa.int64()))
        return table_to_frames(table.slice(0, limit) if limit is not None else table)

    def occupancy(self, iteration: int, stage: str | None = None):
        """The occupancy grid as it was after an iteration (scanfleet.stages.occupancy.OccupancyGrid)."""
        from scanfleet.stages.occupancy import OccupancyGrid

        return OccupancyGrid.from_table(self.table("occupancy_cells", iteration, stage), self.run_config.occupancy)

    # -- SQL ----------------------------------------------------------------------------------------

    def view_files(self) -> dict[str, list[tuple[int, str, Path, str | None]]]:
        """Artifact name -> (iteration, stage, path, expected hash) of every stored file, over all iterations."""
        files: dict[str, list[tuple[int, str, Path, str | None]]] = {}
        for iteration in self.iterations():
            for stage in self.stages(iteration):
                for name, digest in sorted(self.store.marker(iteration, stage)["outputs"].items()):
                    path = self.store.stage_dir(iteration, stage) / f"{name}.parquet"
                    files.setdefault(name, []).append((iteration, stage, path, digest))
            timings = self.store.iteration_dir(iteration) / f"{TIMINGS}.parquet"
            if timings.is_file():
                files.setdefault(TIMINGS, []).append((iteration, "", timings, None))
        return files

    def _verify_file(self, path: Path, expected: str | None) -> None:
        if expected is None:
            return
        stat = path.stat() if path.is_file() else None
        if stat is not None and self._verified.get(path) == (stat.st_size, stat.st_mtime_ns, expected):
            return
        if stat is None or sha256_file(path) != expected:
            raise StoreError(f"artifact {path} is missing or does not match the hash recorded when it was written; "
                             f"run `scanfleet run --resume {self.run_id}` to recompute it")
        self._verified[path] = (stat.st_size, stat.st_mtime_ns, expected)

    def connection(self, verify: bool | Iterable[str] = True, only: Iterable[str] | None = None):
        """A DuckDB connection with one view per artifact over all iterations (plus `iteration` and `stage`
        columns) and one `final_<name>` view per table of final/.

        verify=True checks the hash of every file of every view first (a list checks only those views);
        only= registers just the named views. A view whose files cannot be read is left out, with a warning.
        """
        import duckdb

        con = duckdb.connect()
        files = self.view_files()
        wanted = set(only) if only is not None else None
        check = set(files) if verify is True else set(verify or [])
        for name, entries in files.items():
            if wanted is not None and name not in wanted:
                continue
            if name in check:
                for _, _, path, expected in entries:
                    self._verify_file(path, expected)
            try:
                selects = []
                for iteration, stage, path, _ in entries:
                    columns = self._parquet_columns(path)
                    extra = "" if "iteration" in columns else f"{iteration}::INTEGER AS iteration, "
                    extra += "" if "stage" in columns else f"{_sql_string(stage)} AS stage, "
                    selects.append(f"SELECT {extra}* FROM read_parquet({_sql_string(str(path))})")
                con.execute(f"CREATE VIEW {_sql_identifier(name)} AS " + " UNION ALL BY NAME ".join(selects))
            except (StoreError, duckdb.Error) as exc:
                log.warning("SQL view %s of run %s left out: %s", name, self.run_id, exc)
        for name in self.final_tables():
            if wanted is not None and FINAL_VIEW_PREFIX + name not in wanted:
                continue
            path = self.store.final_dir / f"{name}.parquet"
            try:
                con.execute(f"CREATE VIEW {_sql_identifier(FINAL_VIEW_PREFIX + name)} AS "
                            f"SELECT * FROM read_parquet({_sql_string(str(path))})")
            except duckdb.Error as exc:
                log.warning("SQL view %s%s of run %s left out: %s", FINAL_VIEW_PREFIX, name, self.run_id, exc)
        return con

    @staticmethod
    def _parquet_columns(path: Path) -> list[str]:
        import pyarrow.parquet as pq

        try:
            return pq.read_schema(path).names
        except (OSError, pa.ArrowException) as exc:
            raise StoreError(f"artifact {path} is not readable Parquet ({exc})") from None

    def views(self) -> list[str]:
        """Names of the SQL views `sql` offers: the artifacts, timings and final_<name>."""
        return sorted(self.view_files()) + [FINAL_VIEW_PREFIX + n for n in self.final_tables()]

    def sql(self, query: str, verify: bool = True) -> pd.DataFrame:
        """Run a DuckDB query over the run's Parquet files (views as in `connection`); returns pandas.

        Only the views the query names are registered; their files are hash-checked first (once per file
        per Run) unless verify=False.
        """
        used = {n for n in self.views() if re.search(rf"(?<![\w.]){re.escape(n)}(?!\w)", query)}
        con = self.connection(verify=used if verify else False, only=used or None)
        try:
            return con.execute(query).df()
        finally:
            con.close()


def run_from_env(variable: str = "SCANFLEET_RUN", out_dir: str | Path = "runs") -> Run:
    """The run named by an environment variable (a run folder, a folder of runs or a run id), else the newest under out_dir."""
    return load_run(os.environ.get(variable) or None, out_dir)


def config_differences(runs: Iterable[Run]) -> pd.DataFrame:
    """Config keys (section.key) whose value differs between the given runs: one row per run, one column per key."""
    def flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
        flat: dict[str, Any] = {}
        for key, value in data.items():
            if isinstance(value, dict):
                flat.update(flatten(value, f"{prefix}{key}."))
            else:
                flat[f"{prefix}{key}"] = json.dumps(value) if isinstance(value, (list, tuple)) else value
        return flat

    runs = list(runs)
    flat = {run.run_id: flatten(run.config) for run in runs}
    keys = sorted({k for values in flat.values() for k in values})
    differing = [k for k in keys if len({json.dumps(values.get(k), default=str) for values in flat.values()}) > 1]
    return pd.DataFrame([{k: values.get(k) for k in differing} for values in flat.values()],
                        index=pd.Index(list(flat), name="run_id"), columns=differing)


# -- recorded against planned paths ---------------------------------------------------------------


def bag_trajectories(paths: str | Path | Iterable[str | Path], robots_from_namespaces: bool = True, config=None) -> pd.DataFrame:
    """The camera trajectory each robot recorded in bags, from odometry (no image decoded): robot, time_ns, x, y, z, yaw, pitch."""
    import numpy as np

    from scanfleet.datasets.bags import BagFrameSource
    from scanfleet.geometry import pose_to_viewpoint

    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    source = BagFrameSource(paths, config, robots_from_namespaces=robots_from_namespaces)
    parts = []
    for robot, (times, poses) in source.camera_tracks().items():
        views = np.array([pose_to_viewpoint(p) for p in poses]).reshape(-1, 5)
        parts.append(pd.DataFrame({"robot": robot, "time_ns": times.astype("int64"), "x": views[:, 0], "y": views[:, 1],
                                   "z": views[:, 2], "yaw": views[:, 3], "pitch": views[:, 4]}))
    return pd.concat(parts, ignore_index=True).sort_values(["robot", "time_ns"], ignore_index=True)


def _distance_to_polyline(points, line):
    """Distance of each 2D point to the nearest point of a polyline (N x 2, M x 2)."""
    import numpy as np

    if len(line) == 1:
        return np.linalg.norm(points - line[0], axis=1)
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(((points[:, None, :] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    nearest = a + t[..., None] * ab
    return np.linalg.norm(points[:, None, :] - nearest, axis=-1).min(axis=1)


def planned_vs_recorded(run: Run, recorded: pd.DataFrame) -> pd.DataFrame:
    """Recorded positions beside the run's planned trajectory of the iteration before (same robot clock).

    A plan of iteration k starts at the robot's last frame up to k and is followed until its last frame of
    iteration k+1; each recorded pose in that window gets the planned position at the same time (error_m)
    and its distance to the planned path (path_error_m).
    """
    import numpy as np

    columns = ["iteration", "robot", "time_ns", "x", "y", "planned_x", "planned_y", "error_m", "path_error_m"]
    if "trajectories" not in run.views():
        return pd.DataFrame(columns=columns)
    frames = run.sql("SELECT iteration, robot, time_ns FROM frames")
    plans = run.sql("SELECT iteration, robot, t_s, x, y FROM trajectories ORDER BY iteration, robot, t_s")
    rows = []
    for (k, robot), plan in plans.groupby(["iteration", "robot"]):
        own = frames[frames.robot == robot]
        seen, upto_next = own[own.iteration <= k], own[own.iteration <= k + 1]
        if seen.empty or len(plan) == 0:
            continue
        start, follow_end = int(seen.time_ns.max()), int(upto_next.time_ns.max())
        end = min(follow_end, start + int(round(float(plan.t_s.max()) * 1e9)))
        mine = recorded[(recorded.robot == robot) & (recorded.time_ns > start) & (recorded.time_ns <= end)]
        if mine.empty:
            continue
        t = (mine.time_ns.to_numpy() - start) * 1e-9
        px, py = np.interp(t, plan.t_s, plan.x), np.interp(t, plan.t_s, plan.y)
        xy = mine[["x", "y"]].to_numpy()
        rows.append(pd.DataFrame({"iteration": k, "robot": robot, "time_ns": mine.time_ns.to_numpy(), "x": xy[:, 0],
                                  "y": xy[:, 1], "planned_x": px, "planned_y": py,
                                  "error_m": np.hypot(xy[:, 0] - px, xy[:, 1] - py),
                                  "path_error_m": _distance_to_polyline(xy, plan[["x", "y"]].to_numpy())}))
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(columns=columns)


def error_statistics(errors: pd.DataFrame, columns: Iterable[str] = ("error_m",), by: str | None = "robot") -> pd.DataFrame:
    """count, mean, median, p95 and max of error columns in centimetres, per `by` value and over all."""
    def stats(frame: pd.DataFrame) -> dict[str, float]:
        out: dict[str, float] = {"count": float(len(frame))}
        for column in columns:
            values = frame[column].astype(float) * 100.0
            out.update({f"{column[:-2]}_mean_cm": values.mean(), f"{column[:-2]}_median_cm": values.median(),
                        f"{column[:-2]}_p95_cm": values.quantile(0.95), f"{column[:-2]}_max_cm": values.max()})
        return out

    rows = {"all": stats(errors)}
    if by is not None and not errors.empty:
        rows = {f"{by} {key}": stats(group) for key, group in errors.groupby(by)} | rows
    table = pd.DataFrame.from_dict(rows, orient="index")
    table["count"] = table["count"].astype(int)
    return table
