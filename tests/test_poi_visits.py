"""POI visits (recon_tasks.max_poi_visits): recorded from the tours that reached POIs, carried on, read by Algorithm 1."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa

from scanfleet.config import run_id_dict
from scanfleet.configure import build_config
from scanfleet.run.planning import poi_visit_positions, record_poi_visits
from scanfleet.schema import POIS, empty_table


def _pois(task_ids, xs):
    n = len(task_ids)
    return pa.table({"instance_id": pa.array([3] * n, pa.int64()), "poi_index": pa.array(range(n), pa.int32()),
                     "x": pa.array(xs, pa.float64()), "y": pa.array([1.0] * n, pa.float64()),
                     "z": pa.array([0.5] * n, pa.float64()), "uncertainty": pa.array([0.2] * n, pa.float64()),
                     "task_id": pa.array(task_ids, pa.int64()), "gain": pa.array([1.0] * n, pa.float64()),
                     "n_candidates": pa.array([4] * n, pa.int32())}, schema=POIS)


def test_a_visit_is_recorded_for_each_poi_whose_task_was_reached_and_carried_on():
    pois = _pois([1_000_000, 1_000_001, -1], [0.0, 2.0, 4.0])
    first = record_poi_visits(None, pois, [1_000_001, 7], iteration=0)  # 7: an exploration task
    assert first.num_rows == 1 and first["x"].to_pylist() == [2.0] and first["iteration"].to_pylist() == [0]
    second = record_poi_visits(first, pois, [1_000_000, 1_000_001], iteration=1)
    assert second["x"].to_pylist() == [2.0, 0.0, 2.0] and second["iteration"].to_pylist() == [0, 1, 1]
    assert np.allclose(poi_visit_positions(second)[:, 0], [2.0, 0.0, 2.0])
    assert record_poi_visits(second, pois, [], iteration=2).equals(second)
    assert record_poi_visits(None, None, [1_000_000], iteration=0).num_rows == 0
    assert poi_visit_positions(empty_table("poi_visits")).shape == (0, 3)


def test_the_limit_is_off_by_default_and_keeps_the_kept_cells_run_ids():
    default = build_config("default", overrides={"variant": "V6"})
    assert default.recon_tasks.max_poi_visits == 0
    assert "max_poi_visits" not in run_id_dict(default)["recon_tasks"]
    on = build_config("default", overrides={"variant": "V6", "recon_tasks.max_poi_visits": 2})
    assert run_id_dict(on)["recon_tasks"]["max_poi_visits"] == 2


def test_a_run_with_the_limit_keeps_robots_away_from_pois_it_reached(tmp_path):
    from scanfleet.inspect import load_run
    from scanfleet.run.pipeline import run_reconstruction

    # V3 (POIs over the whole surface) reaches POIs within the smoke budget; V6 shares the carrying code
    cfg = build_config("smoke", overrides={"variant": "V3", "recon_tasks.max_poi_visits": 1})
    run_reconstruction(cfg, tmp_path / "runs", progress=False)
    run = load_run(out_dir=tmp_path / "runs")
    iterations = [it for it in run.iterations() if "poi_visits" in run.artifacts(it)]
    assert len(iterations) >= 2
    expected = empty_table("poi_visits")
    for it in iterations:
        visits = run.table("poi_visits", it)
        assert visits.equals(expected), f"iteration {it}: the visits are the previous ones plus the POIs reached"
        # with one visit allowed, no POI of this iteration lies near a POI reached before
        pois = run.table("pois", it)
        if visits.num_rows and pois.num_rows:
            p = np.stack([pois[c].to_numpy() for c in "xyz"], axis=1)
            d = np.linalg.norm(p[:, None] - poi_visit_positions(visits)[None], axis=2)
            assert d.min() >= cfg.recon_tasks.poi_visit_radius
        tours = run.table("tours", it)
        expected = record_poi_visits(visits, pois, tours.filter(tours["reached"])["task_id"].to_numpy(), it)
    assert expected.num_rows >= 1, "the smoke run reached no POI: the test checks nothing"
    # bench/poi_revisits.py counts the same visits, and finds no POI reached near one reached before
    script = Path(__file__).resolve().parents[1] / "bench" / "poi_revisits.py"
    done = subprocess.run([sys.executable, str(script), str(run.run_dir)], capture_output=True, text=True, check=True)
    assert f"| {run.run_id} | V3 | {expected.num_rows} | 0 | 0 | 0% |" in done.stdout
