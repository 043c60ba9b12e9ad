"""The 3D view renders scene changes at most at its scene rate; the operator's view changes at once."""

from __future__ import annotations

import time

import numpy as np

from oaworkstation.gui.viewer3d import RenderWorker, Viewer3DWidget
from oaworkstation.live.models import SceneModel


class CountingWorker(RenderWorker):
    """The real worker's request slot, with the submissions counted (no renderer process)."""

    def __init__(self) -> None:
        super().__init__()
        self.submitted: list[float] = []

    def submit(self, snapshot, camera, size, request_id) -> None:
        self.submitted.append(time.monotonic())
        super().submit(snapshot, camera, size, request_id)


def _shown_view(qtbot, scene_max_hz: float) -> tuple[SceneModel, CountingWorker, Viewer3DWidget]:
    scene, worker = SceneModel(), CountingWorker()
    view = Viewer3DWidget(scene, worker, scene_max_hz=scene_max_hz)
    qtbot.addWidget(view)
    view.show()
    qtbot.waitExposed(view)
    return scene, worker, view


def test_scene_changes_are_held_to_the_scene_rate_and_view_changes_are_not(qtbot):
    scene, worker, view = _shown_view(qtbot, 2.0)
    qtbot.waitUntil(lambda: len(worker.submitted) >= 1, timeout=2000)  # the first render request
    start = len(worker.submitted)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.6:  # a pose at 50 Hz for 1.6 s
        scene.set_static(targets=np.random.default_rng().normal(size=(3, 3)))
        qtbot.wait(20)
    qtbot.wait(600)  # the held change goes out once its period is over
    scene_requests = worker.submitted[start:]
    gaps = [b - a for a, b in zip(scene_requests, scene_requests[1:])]
    assert 3 <= len(scene_requests) <= 5, scene_requests  # ~2 Hz over 1.6 s plus the held last one
    assert min(gaps) >= 0.45, gaps
    # the operator's drag is rendered at once, whatever the scene period
    before = len(worker.submitted)
    view.camera.orbit(10, 0)
    view.request_render()
    assert len(worker.submitted) == before + 1
    view.close_view()


def test_without_a_scene_rate_every_change_is_requested(qtbot):
    scene, worker, view = _shown_view(qtbot, 0.0)
    before = len(worker.submitted)
    for k in range(5):
        scene.set_static(targets=np.full((1, 3), float(k)))
    assert len(worker.submitted) == before + 5
    view.close_view()
