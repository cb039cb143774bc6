"""Obstacle detection from a LIDAR sweep (thesis chapter 4); pure algorithms, no I/O.

* :mod:`~marted.perception.sweep`: scans + poses + gimbal angles -> one arena-frame cloud;
* :mod:`~marted.perception.detect`: the default detector (height map, robust ground, crater
  shadows) and the ``detect`` / ``detect_sweep`` entry points;
* :mod:`~marted.perception.thesis`: the thesis pipeline (voxels, RANSAC tiles, Euclidean
  clusters) built from :mod:`~marted.perception.voxel`, :mod:`~marted.perception.ground` and
  :mod:`~marted.perception.cluster`;
* :mod:`~marted.perception.grid`: detections into the occupancy grid, walls pre-marked convex;
* :mod:`~marted.perception.result`: the :class:`~marted.perception.result.Detection` result
  and the errors (:class:`~marted.perception.result.PerceptionError`,
  :class:`~marted.perception.result.NoGroundError`).
"""
