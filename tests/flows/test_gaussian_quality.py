"""The 3DGS issue's quality check: on a scripted capture of `studio`, held-out PSNR rises as frames arrive and reaches 22 dB; the final refinement adds to it."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq

from scanfleet.configure import build_config
from scanfleet.datasets.scenes import load_scene
from scanfleet.run.perception import gaussians_from_table, held_out_truth, render_quality
from scanfleet.run.pipeline import run_reconstruction


def _map_after(run_dir, iteration: int):
    """The Gaussian map as it stood at the end of an iteration (after its prune pass, if it had one)."""
    folder = run_dir / f"iter_{iteration:04d}"
    stage = "prune" if (folder / "prune" / "gaussians.parquet").exists() else "update_gaussians"
    return gaussians_from_table(pq.read_table(folder / stage / "gaussians.parquet"))


def test_studio_sweep_psnr_rises_and_reaches_22_db(tmp_path):
    # the default sensor and training settings; the scripted sweep (2 robots, stations 1 m apart, 4 yaws x 2 pitches)
    # (20 held-out views, not the default 100, to keep the suite's time: the curve renders them at every iteration;
    # a final refinement of 200 steps, not the default 1000, for the same reason)
    config = build_config("default", overrides={"scene": "studio", "robots": 2, "capture.source": "sweep",
                                                "metrics.n_test_views": 20, "refine.steps": 200})
    result = run_reconstruction(config, tmp_path, progress=False)
    metrics = result.metrics
    assert metrics["psnr_online_db"] >= 22.0, metrics["psnr_online_db"]
    assert metrics["psnr_db"] >= metrics["psnr_online_db"] + 0.5, (metrics["psnr_db"], metrics["psnr_online_db"])
    views, truths = held_out_truth(load_scene("studio"), config)
    iterations = sorted(int(p.name.split("_")[1]) for p in result.run_dir.glob("iter_*"))
    curve = [float(np.mean(render_quality(_map_after(result.run_dir, it), views, truths, config)[0])) for it in iterations]
    assert curve[-1] >= 22.0 and curve[0] < curve[-1] - 5.0, curve
    # rising as frames arrive: each iteration's PSNR is within 1 dB of the best one before it (online training
    # wobbles a little), and the second half of the capture is better on average than the first
    assert all(c >= max(curve[:i]) - 1.0 for i, c in enumerate(curve) if i), " ".join(f"{c:.2f}" for c in curve)
    half = len(curve) // 2
    assert np.mean(curve[half:]) > np.mean(curve[:half]), curve
