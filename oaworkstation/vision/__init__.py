"""vision: what the cameras see: stereo calibration from boards, targets, sync and survey.

- stereo_calibration.py: chessboard / ChArUco / coded-plate board detection, spread view
  selection, calibration of both cameras and the pair (`oaw stereo calibrate`: commands/stereo.py);
  coded_plate.py decodes the plate's circular coded targets.
- sync.py: sonar/stereo pairs by host stamp, stillness (telemetry, IMU, image motion), stations.
- cylinders.py: cylinder tops in the images (sub-pixel ellipses), stereo matching, click refinement.
- survey.py: target world coordinates with covariance, and per-frame camera coordinates.
The marks model (marks.json) is measures/marks.py; the session pipeline that uses all of this
is workflows/calibrate_session.py; sonar-side candidates and refinement are sonar/detect, refine.
"""
