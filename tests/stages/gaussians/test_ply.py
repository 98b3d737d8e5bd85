"""Standard 3DGS PLY: header layout and round trip."""

from __future__ import annotations

import numpy as np
import torch

from scanfleet.stages.gaussians import GaussianMap, gaussian_ply_properties, read_gaussian_ply, write_gaussian_ply
from scanfleet.stages.gaussians.ply import read_ply_header


def _random_map(n=50, sh_degree=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    k = (sh_degree + 1) ** 2 - 1
    return GaussianMap(torch.randn(n, 3, generator=g), torch.randn(n, 3, generator=g) - 4, torch.randn(n, 4, generator=g),
                       torch.randn(n, generator=g), torch.randn(n, 3, generator=g), torch.randn(n, k, 3, generator=g), sh_degree)


def test_header_matches_standard_layout(tmp_path):
    path = write_gaussian_ply(tmp_path / "map.ply", _random_map(sh_degree=3))
    fmt, count, props, _ = read_ply_header(path)
    assert fmt == "binary_little_endian" and count == 50
    names = [name for name, _ in props]
    expected = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(45)]
                + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    assert names == expected == gaussian_ply_properties(3)
    assert all(t == "float" for _, t in props)
    text = path.read_bytes().split(b"end_header\n")[0].decode()
    assert text.startswith("ply\nformat binary_little_endian 1.0\nelement vertex 50\n")
    assert path.stat().st_size == len(text) + len("end_header\n") + 50 * len(expected) * 4


def test_round_trip_gives_the_same_gaussians(tmp_path):
    for degree in (0, 1, 3):
        gmap = _random_map(sh_degree=degree, seed=degree)
        again = read_gaussian_ply(write_gaussian_ply(tmp_path / f"map{degree}.ply", gmap))
        assert again.sh_degree == degree and len(again) == len(gmap)
        for name, value in gmap.parameters().items():
            torch.testing.assert_close(getattr(again, name), value, rtol=0, atol=0, msg=name)


def test_values_are_stored_as_logit_log_and_wxyz(tmp_path):
    gmap = GaussianMap.from_activated(np.array([[1.0, 2.0, 3.0]]), np.array([[0.1, 0.2, 0.3]]), np.array([[0.5, 0.5, 0.5, 0.5]]),
                                      np.array([0.8]), np.array([[0.5, 0.5, 0.5]]))
    path = write_gaussian_ply(tmp_path / "one.ply", gmap)
    _, _, props, offset = read_ply_header(path)
    row = np.fromfile(path, dtype="<f4", offset=offset)
    values = dict(zip([p for p, _ in props], row))
    assert np.isclose(values["opacity"], np.log(0.8 / 0.2), atol=1e-5)
    assert np.isclose(values["scale_1"], np.log(0.2), atol=1e-6)
    assert np.isclose(values["rot_0"], 0.5) and np.isclose(values["x"], 1.0)
    assert np.isclose(values["f_dc_0"], 0.0, atol=1e-6)  # colour 0.5 is SH DC 0


def test_empty_map_round_trip(tmp_path):
    again = read_gaussian_ply(write_gaussian_ply(tmp_path / "empty.ply", GaussianMap.empty()))
    assert len(again) == 0
