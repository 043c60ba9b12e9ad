"""Open visual SLAM and sliding-window SfM on the CPU (Qt-free processing package).

Imports only the foundation (geometry, specs, timebase, fileio, errors, settings) and
numpy / scipy / OpenCV / pycolmap. It takes arrays and plain records, never sessions:
oaworkstation/workflows/slam_session.py feeds it.
"""
