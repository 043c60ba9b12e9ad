"""Render the README's sonar fan: a simulated M750d ping at a pool-calibration station.

Usage: .venv/bin/python scripts/make_sonar_image.py [OUT.png]
The ping goes through the real protocol encoder and decoder and the fan mapper,
exactly as the workstation's sonar pane shows it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from oaworkstation.sensors.oculus.codec import FireMessage, SimplePing, decode_message
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.sim.sonar_render import SonarRenderConfig, SonarRenderer
from oaworkstation.sonar.fan import FanMapper


def main(out: Path) -> None:
    scenario = PoolScenario.from_preset("pool-calibration", seed=0)
    _, a, b = scenario.trajectory.station_intervals()[1]
    image = SonarRenderer(scenario.world, seed=0).render(scenario.sonar_to_world((a + b) / 2), SonarRenderConfig())
    ping = SimplePing.build(image.samples(8), image.bearings_deg, image.range_resolution_m, FireMessage())
    ping = decode_message(ping.encode())
    fan = FanMapper(ping.bearings_deg, ping.image.shape[0], ping.range_resolution_m, size=(1000, 560))
    rgb = fan.render_ping(ping)
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    for line in fan.range_rings(0.5) + fan.bearing_lines(30.0):
        pts = np.round(line.points).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(bgr, [pts], False, (90, 90, 90), 1, cv2.LINE_AA)
        u, v = line.label_uv
        cv2.putText(bgr, line.label, (int(u) + 4, int(v) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (200, 200, 200), 1,
                    cv2.LINE_AA)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), bgr)
    print(out)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("docs/images/sonar_fan.png"))
