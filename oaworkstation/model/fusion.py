"""TSDF fusion of posed depth maps into a coloured mesh and a point cloud with normals.

open3d's tensor VoxelBlockGrid (Curless & Levoy's truncated signed distance,
hashed voxel blocks so only the surveyed surface costs memory, CPU device);
the mesh is its marching-cubes surface with vertex colours, the cloud the
zero crossings with normals from the TSDF gradient. Voxels seen fewer than
``min_weight`` times are not extracted (a surface that one noisy frame saw
once is not yet a surface).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c

DEPTH_SCALE = 10000.0  # depth images go to open3d as uint16 in 0.1 mm (up to 6.5 m)


@dataclass(frozen=True)
class FusionParams:
    voxel_m: float = 0.005
    truncation_voxels: float = 4.0  # the SDF truncation band, in voxels (covers the depth noise)
    max_depth_m: float = 3.0
    min_weight: float = 3.0
    # voxels per block edge. open3d integrates every voxel of every block the truncation band
    # touches; blocks of 5 voxels fit the band (8 voxels thick) closer than 8: on the textured
    # pool survey at 5 mm, 0.70 M voxels per VGA keyframe instead of 1.16 M. Integration with
    # block allocation, 8 and 5 interleaved: 0.79 x at 5 mm, 0.82 x at 4 mm (blocks of 4: 0.81 x,
    # the blocks' own hash cost shows; 6: 0.85 x)
    block_resolution: int = 5
    # initial hash-map capacity; it grows (rehashes) when a survey needs more. Every block is
    # allocated and zeroed up front (5^3 voxels x 5 floats: 2.5 kB), so 400 000 cost 1 GB and
    # a few seconds before the first frame; see blocks_for_keyframes for a survey's estimate
    block_count: int = 40_000

    def __post_init__(self) -> None:
        if not (np.isfinite(self.voxel_m) and self.voxel_m > 0):
            raise ValueError(f"voxel size must be a finite number > 0, got {self.voxel_m}")
        if not self.max_depth_m * DEPTH_SCALE < 65535:
            raise ValueError(f"max depth {self.max_depth_m} m is beyond the 16-bit depth images' 6.5 m")


def _whole_mm(sigma_m: float) -> float:
    """Rounded up to whole millimetres, 2 mm to 5 cm."""
    v = np.ceil(round(float(sigma_m) * 1e3, 6)) / 1e3
    return float(min(max(v, 0.002), 0.05))


def voxel_for_range(median_depth_m: float, focal_px: float, baseline_m: float, sigma_disparity_px: float) -> float:
    """Voxel size from the scene's range: the depth sigma of a fully confident pixel at the median
    range (z^2 / (f B) x sigma_d), rounded up to whole millimetres, 2 mm to 5 cm.

    Voxels finer than one frame's depth noise cost memory and integration time
    without resolving more surface. The simulated pool survey (rectified VGA f 402 px,
    B 12 cm, 0.15 px) fuses pixels at a median range of 1.0-1.1 m: 3.4 mm, so 4 mm.
    A lower bound: the pixels actually fused are less than fully confident (voxel_for_depth_sigmas).
    """
    z = float(median_depth_m)
    return _whole_mm(z * z / (float(focal_px) * float(baseline_m)) * float(sigma_disparity_px))


def voxel_for_depth_sigmas(sigma_m: np.ndarray) -> float:
    """Voxel size from the scene's range as the depth maps measured it: the median depth sigma of
    the pixels to be fused (each z^2 / (f B) x its own sigma_d, from its confidence), rounded up
    to whole millimetres, 2 mm to 5 cm.

    On the simulated pool survey the first keyframes' median is 4.2 mm, so 5 mm (the issue's
    pool default); measured on the 2-minute survey against 4 mm: plate RMS 2.18 mm (2.50 at
    4 mm), p95 3.67 mm (4.00), cylinder heights within 0.9 mm, coverage 100 %.
    """
    s = np.asarray(sigma_m, float)
    s = s[np.isfinite(s)]
    if not s.size:
        raise ValueError("no finite depth sigma to size the voxels from")
    return _whole_mm(float(np.median(s)))


def sigma_limit_for_depth_sigmas(sigma_m: np.ndarray, ceiling_m: float, times_median: float = 2.0) -> float:
    """The largest depth sigma a fused pixel may have: ``times_median`` x the median of the given
    (first keyframes') pixel sigmas, at most ``ceiling_m``; the ceiling where none is finite.

    The voxel follows the median sigma (voxel_for_depth_sigmas), the truncation band the voxel
    (4 voxels); a near survey's far rows (sigma up to the depth maps' 8 mm) then fall outside
    the band and leave false surface. Measured on the 2-minute plate-survey (ground-truth
    poses, 3 mm voxels, limit 4.5 mm): plate RMS 3.20 -> 1.99 mm, p95 3.85 -> 3.02 mm, vertices
    off by over 1 cm 1.2 -> 0.19 %, coverage 99.5 % both. The pool survey (median 4.3 mm)
    keeps its 8 mm.
    """
    s = np.asarray(sigma_m, float)
    s = s[np.isfinite(s)]
    if not s.size or not times_median > 0:
        return float(ceiling_m)
    return float(min(float(ceiling_m), times_median * float(np.median(s))))


def blocks_for_keyframes(keyframes: int, voxel_m: float,
                         block_resolution: int = FusionParams.block_resolution) -> int:
    """The hash map's initial capacity for a survey: about 0.32 m^2 of new surface per keyframe
    (200 blocks of 8 x 5 mm per keyframe on the pool survey's 577), in blocks of
    ``block_resolution`` voxels; at least 10 000 of 8 x 5 mm's area, at most 4 GB of voxels."""
    block_m = float(block_resolution) * float(voxel_m)
    area_m2 = 0.32 * keyframes
    voxel_bytes = 5 * 4  # tsdf, weight and three colour floats
    ceiling = int(4.1e9 / (block_resolution ** 3 * voxel_bytes))
    return int(round(float(np.clip(area_m2 / block_m ** 2, 10_000 * (0.04 / block_m) ** 2, ceiling))))


class TsdfModel:
    """Integrates (colour, depth, camera pose) frames of one pinhole camera; extracts the mesh and the cloud."""

    def __init__(self, width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                 params: FusionParams | None = None) -> None:
        self.params = params or FusionParams()
        self.size = (int(width), int(height))
        self.device = o3c.Device("CPU:0")
        self.K = o3c.Tensor(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], float), o3c.float64)  # type: ignore[call-overload]  # open3d's stubs miss the str / numpy overloads its bindings take
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)), voxel_size=self.params.voxel_m,  # type: ignore[arg-type]  # open3d's stubs miss the str / numpy overloads its bindings take
            block_resolution=self.params.block_resolution, block_count=self.params.block_count,
            device=self.device)
        self.frames = 0

    def integrate(self, color_bgr: np.ndarray, depth_m: np.ndarray, camera_to_world: np.ndarray) -> None:
        """One frame: depth in metres (0 = no data) in the camera whose pose is ``camera_to_world``."""
        p = self.params
        depth = np.asarray(depth_m, np.float32)
        if depth.shape[::-1] != self.size or color_bgr.shape[1::-1] != self.size:
            raise ValueError(f"frame {depth.shape[::-1]} does not match the camera's {self.size}")
        d16 = np.where((depth > 0) & (depth < p.max_depth_m), np.rint(depth * DEPTH_SCALE), 0).astype(np.uint16)
        if not d16.any():
            self.frames += 1
            return
        depth_img = o3d.t.geometry.Image(o3c.Tensor(d16))  # type: ignore[call-overload]  # open3d's stubs miss the str / numpy overloads its bindings take
        color_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color_bgr[..., ::-1])))  # type: ignore[call-overload]  # open3d's stubs miss the str / numpy overloads its bindings take
        extrinsic = o3c.Tensor(np.linalg.inv(np.asarray(camera_to_world, float)), o3c.float64)  # type: ignore[call-overload]  # open3d's stubs miss the str / numpy overloads its bindings take
        blocks = self.grid.compute_unique_block_coordinates(depth_img, self.K, extrinsic, DEPTH_SCALE,
                                                            p.max_depth_m, p.truncation_voxels)
        self.grid.integrate(blocks, depth_img, color_img, self.K, self.K, extrinsic, DEPTH_SCALE, p.max_depth_m,
                            p.truncation_voxels)
        self.frames += 1

    @property
    def blocks(self) -> int:
        """Voxel blocks allocated so far (the surveyed surface's size in the grid)."""
        return int(self.grid.hashmap().size())

    def mesh(self) -> o3d.geometry.TriangleMesh:
        """The marching-cubes surface as a legacy mesh (vertex colours in [0, 1], vertex normals)."""
        mesh = self.grid.extract_triangle_mesh(weight_threshold=self.params.min_weight).to_legacy()
        if len(mesh.vertices) and not mesh.has_vertex_normals():
            mesh.compute_vertex_normals()
        return mesh

    def cloud(self, mesh: o3d.geometry.TriangleMesh | None = None) -> o3d.geometry.PointCloud:
        """The surface points with normals and colours.

        Given the mesh, its vertices: marching cubes puts them at the TSDF's zero crossings
        along voxel edges, the points open3d's extract_point_cloud finds, so the grid is
        not walked a second time (that pass cost a quarter of the extraction).
        """
        if mesh is None:
            cloud = self.grid.extract_point_cloud(weight_threshold=self.params.min_weight).to_legacy()
        else:
            cloud = o3d.geometry.PointCloud(mesh.vertices)
            if mesh.has_vertex_normals():
                cloud.normals = mesh.vertex_normals
            if mesh.has_vertex_colors():
                cloud.colors = mesh.vertex_colors
        if len(cloud.points) and not cloud.has_normals():
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * self.params.voxel_m, max_nn=30))
        return cloud
