"""The TSDF map (ASH: Open3D's VoxelBlockGrid on the CPU) and its Parquet snapshots."""

from __future__ import annotations

import logging

import numpy as np
import open3d as o3d
import open3d.core as o3c
import pyarrow as pa

from scanfleet.config import TsdfConfig
from scanfleet.frames import DEPTH_SCALE, Frame
from scanfleet.geometry import world_to_camera
from scanfleet.limits import check_tsdf_capacity, check_tsdf_preallocation
from scanfleet.schema import empty_table, make_table, table_metadata

log = logging.getLogger(__name__)

_CPU = o3c.Device("CPU:0")


class TsdfMap:
    """A VoxelBlockGrid with tsdf (float32), weight (uint16) and colour (uint16, 0-255) per voxel."""

    def __init__(self, cfg: TsdfConfig, max_map_bytes: int | None = None):
        """An empty map; with max_map_bytes, fusing a frame that would take it past that many bytes raises
        ResourceLimitError (scanfleet.limits; checked before the map changes)."""
        self.cfg = cfg
        self.max_map_bytes = max_map_bytes
        check_tsdf_preallocation(cfg, max_map_bytes)  # before Open3D allocates (and zeroes) block_count blocks
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.uint16, o3c.uint16),
            attr_channels=((1), (1), (3)),
            voxel_size=cfg.voxel_size,
            block_resolution=cfg.block_resolution,
            block_count=cfg.block_count,
            device=_CPU,
        )
        self.frames_integrated = 0
        self.touched_blocks: list[np.ndarray] = []  # block keys integrated since the last snapshot

    def integrate(self, frame: Frame) -> None:
        """Fuse one frame (depth in metres, pose camera-to-world) into the grid."""
        depth_mm = np.clip(np.round(frame.depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        if not depth_mm.any():
            log.warning("frame %d of robot %d has no valid depth; skipped by update_tsdf", frame.frame_index, frame.robot)
            return
        depth = o3d.t.geometry.Image(o3c.Tensor(depth_mm))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.rgb, dtype=np.uint8)))
        intrinsic = o3c.Tensor(frame.intrinsics.matrix, o3c.float64)
        extrinsic = o3c.Tensor(world_to_camera(frame.pose), o3c.float64)
        blocks = self.grid.compute_unique_block_coordinates(
            depth, intrinsic, extrinsic, DEPTH_SCALE, self.cfg.depth_max, self.cfg.trunc_voxels)
        check_tsdf_capacity(self, self.max_map_bytes, incoming=blocks)
        self.grid.integrate(blocks, depth, color, intrinsic, intrinsic, extrinsic,
                            DEPTH_SCALE, self.cfg.depth_max, self.cfg.trunc_voxels)
        self.touched_blocks.append(blocks.numpy())
        self.frames_integrated += 1

    def extract_mesh(self) -> o3d.geometry.TriangleMesh:
        """Marching-cubes mesh of the zero level set (legacy Open3D mesh with vertex colours in [0, 1])."""
        if self.grid.hashmap().size() == 0:
            return o3d.geometry.TriangleMesh()
        # Open3D keeps voxels with weight > threshold, and the weights are integer frame counts (uint16)
        mesh = self.grid.extract_triangle_mesh(weight_threshold=self.cfg.min_weight - 0.5).to_legacy()
        return canonical_mesh(mesh)

    def surface_points(self) -> np.ndarray:
        """(P, 3) float32 points on the zero level set: the marching-cubes vertices (one per voxel-edge crossing)."""
        # extract_point_cloud returned nothing on the CPU build here; the mesh vertices are the same crossings.
        return np.asarray(self.extract_mesh().vertices, dtype=np.float32).reshape(-1, 3)

    # -- snapshots ------------------------------------------------------------------------------

    def to_table(self, only_touched: bool = False) -> pa.Table:
        """Snapshot of the voxels with positive weight (schema `tsdf_voxels`).

        With only_touched, just the blocks integrated since the last snapshot (a delta: complete
        blocks, so applying deltas in order rebuilds the map); the touched set is then reset.
        """
        meta = {"voxel_size": repr(self.cfg.voxel_size), "block_resolution": str(self.cfg.block_resolution),
                "frames_integrated": str(self.frames_integrated), "delta": str(only_touched).lower()}
        hashmap = self.grid.hashmap()
        if only_touched:
            keys = np.unique(np.concatenate(self.touched_blocks), axis=0) if self.touched_blocks else np.zeros((0, 3), np.int32)
            self.touched_blocks = []
        else:
            keys = hashmap.key_tensor().numpy()[hashmap.active_buf_indices().numpy()] if hashmap.size() else np.zeros((0, 3), np.int32)
            keys = np.unique(keys, axis=0)
        if not len(keys):
            return empty_table("tsdf_voxels", meta)
        # blocks in sorted key order, voxels in block order: a deterministic row order without a sort of the voxels
        buf_t, found = hashmap.find(o3c.Tensor(np.ascontiguousarray(keys, dtype=np.int32)))
        found = found.numpy()
        keys = keys[found]
        bufs = buf_t.numpy().astype(np.int64)[found]
        r = self.cfg.block_resolution
        n = r**3
        flat = (bufs[:, None] * n + np.arange(n)[None, :]).reshape(-1)
        weight = self.grid.attribute("weight").reshape((-1,)).numpy()[flat]
        keep = weight > 0
        flat, weight = flat[keep], weight[keep]
        block_of = np.repeat(np.arange(len(bufs)), n)[keep]
        local = flat - bufs[block_of] * n
        lz, rem = np.divmod(local, r * r)
        ly, lx = np.divmod(rem, r)
        ijk = keys[block_of].astype(np.int32) * r + np.stack([lx, ly, lz], axis=1).astype(np.int32)
        tsdf = self.grid.attribute("tsdf").reshape((-1,)).numpy()[flat]
        color = self.grid.attribute("color").reshape((-1, 3)).numpy()[flat]
        return make_table("tsdf_voxels", {
            "ix": ijk[:, 0].astype(np.int32), "iy": ijk[:, 1].astype(np.int32), "iz": ijk[:, 2].astype(np.int32),
            "tsdf": tsdf.astype(np.float32), "weight": weight.astype(np.float32),
            "r": np.clip(color[:, 0], 0, 255).astype(np.uint8), "g": np.clip(color[:, 1], 0, 255).astype(np.uint8),
            "b": np.clip(color[:, 2], 0, 255).astype(np.uint8)}, meta)

    def apply_table(self, table: pa.Table) -> None:
        """Write a `tsdf_voxels` snapshot or delta into the grid (its voxels replace what is there)."""
        meta = table_metadata(table)
        if "voxel_size" in meta and abs(float(meta["voxel_size"]) - self.cfg.voxel_size) > 1e-9:
            from scanfleet.errors import StoreError

            raise StoreError(f"TSDF snapshot has voxel size {meta['voxel_size']} but the config asks for {self.cfg.voxel_size}")
        self.frames_integrated = int(meta.get("frames_integrated", self.frames_integrated))
        if table.num_rows == 0:
            return
        r = self.cfg.block_resolution
        ijk = np.stack([table["ix"].to_numpy(), table["iy"].to_numpy(), table["iz"].to_numpy()], axis=1).astype(np.int64)
        block, local = np.divmod(ijk, r)
        unique_blocks, inverse = np.unique(block, axis=0, return_inverse=True)
        keys = o3c.Tensor(unique_blocks.astype(np.int32))
        check_tsdf_capacity(self, self.max_map_bytes, incoming=keys)
        self.grid.hashmap().activate(keys)
        buf_t, _ = self.grid.hashmap().find(keys)
        buf = buf_t.numpy().astype(np.int64)
        flat = buf[inverse.reshape(-1)] * r**3 + (local[:, 2] * r + local[:, 1]) * r + local[:, 0]
        index = o3c.Tensor(flat)
        self.grid.attribute("tsdf").reshape((-1,))[index] = o3c.Tensor(table["tsdf"].to_numpy().astype(np.float32))
        self.grid.attribute("weight").reshape((-1,))[index] = o3c.Tensor(np.round(table["weight"].to_numpy()).astype(np.uint16))
        rgb = np.stack([table[c].to_numpy() for c in ("r", "g", "b")], axis=1).astype(np.uint16)
        self.grid.attribute("color").reshape((-1, 3))[index] = o3c.Tensor(rgb)

    @classmethod
    def from_tables(cls, tables: list[pa.Table], cfg: TsdfConfig, max_map_bytes: int | None = None) -> "TsdfMap":
        """Rebuild a map from a full snapshot or from deltas applied in order (under the same cap as TsdfMap)."""
        tsdf_map = cls(cfg, max_map_bytes=max_map_bytes)
        for table in tables:
            tsdf_map.apply_table(table)
        return tsdf_map


def canonical_mesh(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    """The same mesh with vertices sorted by position and triangles sorted, so that it does not depend on
    the hash map's block order (a map restored from snapshots then gives the identical mesh).

    Marching cubes emits a vertex once per block it touches, so one position can appear twice; those copies are
    merged (the lowest colour kept), else their order would be the hash map's. Triangles left degenerate or
    repeated by the merge are dropped."""
    v = np.asarray(mesh.vertices)
    if not len(v):
        return mesh
    colours = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.zeros_like(v)
    order = np.lexsort((colours[:, 2], colours[:, 1], colours[:, 0], v[:, 2], v[:, 1], v[:, 0]))
    sorted_v = v[order]
    first = np.ones(len(order), bool)
    first[1:] = np.any(sorted_v[1:] != sorted_v[:-1], axis=1)
    group = np.cumsum(first) - 1  # merged index of each sorted vertex
    new_index = np.empty(len(order), np.int64)
    new_index[order] = group
    tris = new_index[np.asarray(mesh.triangles)]
    tris = tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])]
    tris = np.unique(tris, axis=0)  # sorted rows
    out = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(sorted_v[first]), o3d.utility.Vector3iVector(tris.astype(np.int32)))
    if mesh.has_vertex_colors():
        out.vertex_colors = o3d.utility.Vector3dVector(colours[order][first])
    return out


def update_tsdf(tsdf_map: TsdfMap, frames: list[Frame]) -> TsdfMap:
    """Fuse frames into the TSDF map in place and return it."""
    for frame in frames:
        tsdf_map.integrate(frame)
    return tsdf_map


def mesh_to_tables(mesh: o3d.geometry.TriangleMesh) -> tuple[pa.Table, pa.Table]:
    """A legacy mesh -> (`mesh_vertices`, `mesh_triangles`) tables."""
    v = np.asarray(mesh.vertices, dtype=np.float32).reshape(-1, 3)
    c = (np.asarray(mesh.vertex_colors).reshape(-1, 3) * 255).round().astype(np.uint8) if mesh.has_vertex_colors() else np.zeros((len(v), 3), np.uint8)
    t = np.asarray(mesh.triangles, dtype=np.int32).reshape(-1, 3)
    vertices = make_table("mesh_vertices", {"x": v[:, 0], "y": v[:, 1], "z": v[:, 2], "r": c[:, 0], "g": c[:, 1], "b": c[:, 2]})
    triangles = make_table("mesh_triangles", {"v0": t[:, 0], "v1": t[:, 1], "v2": t[:, 2]})
    return vertices, triangles


def tables_to_mesh(vertices: pa.Table, triangles: pa.Table) -> o3d.geometry.TriangleMesh:
    """(`mesh_vertices`, `mesh_triangles`) tables -> a legacy Open3D mesh."""
    mesh = o3d.geometry.TriangleMesh()
    v = np.stack([vertices[c].to_numpy() for c in ("x", "y", "z")], axis=1).astype(np.float64)
    mesh.vertices = o3d.utility.Vector3dVector(v)
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.stack([vertices[c].to_numpy() for c in ("r", "g", "b")], axis=1) / 255.0)
    mesh.triangles = o3d.utility.Vector3iVector(np.stack([triangles[c].to_numpy() for c in ("v0", "v1", "v2")], axis=1).astype(np.int32))
    return mesh
