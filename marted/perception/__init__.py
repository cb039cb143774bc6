"""Obstacle detection from a LIDAR sweep (thesis chapter 4); pure algorithms, no I/O.

* :mod:`~marted.perception.sweep`: scans + poses + gimbal angles -> one arena-frame cloud;
* :mod:`~marted.perception.detect`: the detector's stages and the ``detect`` / ``detect_sweep``
  entry points, with :mod:`~marted.perception.params` (parameters from the configuration),
  :mod:`~marted.perception.heightmap` and :mod:`~marted.perception.ground` (height map, ground,
  residuals), :mod:`~marted.perception.shadows`, :mod:`~marted.perception.rim` and
  :mod:`~marted.perception.craters` (crater cues);
* :mod:`~marted.perception.grid`: detections into the occupancy grid, walls pre-marked convex;
* :mod:`~marted.perception.result`: the :class:`~marted.perception.result.Detection` result
  and the errors. The thesis pipeline, kept for comparison, is in :mod:`marted.bench.peers`.
"""
