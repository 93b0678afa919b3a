"""Map products from a finished run.

- ``occupancy``: ``OccupancyBuilder(cfg.map)`` (``add(scan, robot_pose)``, ``grid()``), a
  streaming, vectorised log-odds grid; ``classify_cells``, ``occupied_points``.
- ``cloud``: ``PointCloudAccumulator(cfg.map.cloud_max_points)`` for ``cloud.ply``.
- ``exports``: ``write_map_products(out_dir, result, grid, cfg.map, scan_points)`` and the
  single writers (PGM/YAML, GeoJSON, CSV, DXF, PLY); ``map.png`` is ``plotting.plot_map``.
- ``atomic``: ``atomic_open`` / ``atomic_path`` (temp file in the same folder + ``os.replace``).
"""
