"""An overview image of a model with its targets, drawn by open3d's OffscreenRenderer.

The renderer runs on the CPU (Vulkan llvmpipe) with no display. It runs in a
spawned child process: a renderer that is torn down with geometry in its
scene aborts the process at exit (platform notes), and a renderer's crash must
not take the command with it. The camera looks down at the model's bounding
box from above and to the south, the markers are small spheres (red: coded
targets, yellow: cylinder tops).
"""

from __future__ import annotations

import multiprocessing
from pathlib import Path

import numpy as np

from oaworkstation.signal_hold import interrupts_held

MARKER_COLOURS = {"coded": (0.9, 0.15, 0.1), "cylinder": (1.0, 0.85, 0.0)}


def _render(mesh_path: str, markers: np.ndarray, kinds: list[str], out_path: str, size: tuple[int, int]) -> None:
    import open3d as o3d

    rendering = o3d.visualization.rendering
    mesh = o3d.io.read_triangle_mesh(mesh_path)  # type: ignore[arg-type]  # open3d's stubs miss the str / numpy overloads its bindings take
    if len(mesh.vertices):  # the CPU renderer's time grows with the triangles: 2 mm detail is not visible here
        extent0 = float(np.max(mesh.get_axis_aligned_bounding_box().get_extent()))
        mesh = mesh.simplify_vertex_clustering(voxel_size=max(extent0 / 250.0, 1e-4))
    mesh.compute_vertex_normals()
    renderer = rendering.OffscreenRenderer(int(size[0]), int(size[1]))
    try:
        scene = renderer.scene
        scene.set_background([1.0, 1.0, 1.0, 1.0])
        lit = rendering.MaterialRecord()
        lit.shader = "defaultLit"
        scene.add_geometry("model", mesh, lit)
        bbox = mesh.get_axis_aligned_bounding_box()
        extent = float(np.max(bbox.get_extent())) if len(mesh.vertices) else 1.0
        radius = max(0.006, 0.006 * extent)
        for i, (p, kind) in enumerate(zip(markers, kinds)):
            sphere = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=8)
            sphere.translate(p)
            sphere.compute_vertex_normals()
            sphere.paint_uniform_color(MARKER_COLOURS.get(kind, (0.2, 0.2, 1.0)))
            scene.add_geometry(f"marker{i}", sphere, lit)
        centre = bbox.get_center() if len(mesh.vertices) else np.zeros(3)
        eye = centre + np.array([0.0, -0.9 * extent, 1.1 * extent])
        renderer.setup_camera(50.0, centre, eye, [0.0, 0.0, 1.0])
        image = np.asarray(renderer.render_to_image())
        import cv2

        ok, data = cv2.imencode(".png", image[..., ::-1])
        if not ok:
            raise RuntimeError("PNG encoding failed")
        Path(out_path).write_bytes(data.tobytes())
    finally:
        renderer.scene.clear_geometry()  # before the renderer goes: see the module docstring
        del renderer


def render_overview(mesh_path: str | Path, markers_xyz: np.ndarray, kinds: list[str], out_path: str | Path,
                    size: tuple[int, int] = (960, 720), timeout_s: float = 300.0) -> None:
    """Render ``mesh_path`` with markers to ``out_path`` (PNG) in a child process; RuntimeError on failure."""
    ctx = multiprocessing.get_context("spawn")
    proc = ctx.Process(target=_render, args=(str(mesh_path), np.asarray(markers_xyz, float).reshape(-1, 3),
                                             list(kinds), str(out_path), size), daemon=True)
    with interrupts_held():  # Ctrl-C mid-start would orphan a half-started child
        proc.start()
    proc.join(timeout_s)
    if proc.is_alive():
        proc.kill()
        proc.join()
        raise RuntimeError(f"overview render did not finish in {timeout_s:g} s")
    if proc.exitcode != 0 or not Path(out_path).is_file():
        raise RuntimeError(f"overview render failed (child exit status {proc.exitcode})")
