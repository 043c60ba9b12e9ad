"""vision: underwater stereo calibration and the opto-acoustic calibration session pipeline.

- stereo_calibration.py: chessboard / ChArUco / coded-plate board detection, spread view
  selection, calibration of both cameras and the pair (`oaw stereo calibrate`, cli.py);
  coded_plate.py decodes the plate's circular coded targets.
- sync.py: sonar/stereo pairs by host stamp, stillness (telemetry, IMU, image motion), stations.
- marks.py: the Qt-free target marks model (marks.json) the GUI observes.
- cylinders.py: cylinder tops in the images (sub-pixel ellipses), stereo matching, click refinement.
- survey.py: target world coordinates with covariance, and per-frame camera coordinates.
- pipeline.py: session -> pairs -> marks (automatic when none) -> target 3D -> ObservationSet
  (`build_observations`, used by `oaw calibrate --session` and the GUI wizard).
Sonar-side candidates and refinement live in oaworkstation.sonar.detect / .refine.
"""
