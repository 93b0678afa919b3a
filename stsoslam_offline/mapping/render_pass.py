"""The render pass: occupancy grid and voxel-filtered point cloud along a finished path.

One ``RenderPass`` takes the scans of the log in order with their final robot poses
(``add``) and gives the grid, the cloud points and the stats run.json records (``finish``).
``mapjob.render_grid`` drives it over a second read of the log; ``pipeline.ProcessFrontend``
drives it in the front-end process while the filter still runs, scan by scan as the best
path's poses become final (the same calls in the same order, so the same bits).
"""
from __future__ import annotations

import numpy as np

from stsoslam_offline.config import MapConfig
from stsoslam_offline.types import OccupancyGrid, Scan


class RenderPass:
    """Grid (``mapping.occupancy.OccupancyBuilder``) and cloud
    (``mapping.cloud.PointCloudAccumulator``) fed together, scan by scan.

    Args:
        cfg: the map section (resolution, every_k, cloud voxel / cap, ...).
        grid, cloud: which of the two to build (both by default). They share nothing but
            the scans and poses, so a pass of each (``mapjob``: the cloud in its helper
            process) gives what one pass of both gives, bit for bit.
    """

    def __init__(self, cfg: MapConfig, grid: bool = True, cloud: bool = True) -> None:
        from stsoslam_offline.mapping.cloud import PointCloudAccumulator
        from stsoslam_offline.mapping.occupancy import OccupancyBuilder

        self.builder = OccupancyBuilder(cfg) if grid else None
        self.cloud = PointCloudAccumulator(cfg.cloud_max_points, cfg.cloud_voxel_m) if cloud else None
        self.counts = bool(cfg.cloud_counts)
        self.scans = 0

    def add(self, scan: Scan, pose: np.ndarray) -> None:
        """One scan at its robot pose (3,) [m, m, rad] in the map frame."""
        if self.builder is not None:
            self.builder.add(scan, pose)
        if self.cloud is not None:
            self.cloud.add(scan, pose)
        self.scans += 1

    def finish(self, stats_out: dict | None = None) -> tuple[OccupancyGrid | None, np.ndarray | None]:
        """(OccupancyGrid, (K, 2) cloud points [m]); with ``map.cloud_counts`` the points are
        (K, 3): x, y [m] and the returns behind each voxel centroid (``cloud.ply``'s ``count``).
        ``stats_out`` receives ``{'grid': {...}, 'cloud': {...}}`` for run.json's
        ``map_products``. What was not built (``grid`` / ``cloud`` False) is None and has no
        stats entry."""
        builder, cloud = self.builder, self.cloud
        grid = points = None
        if builder is not None:
            grid = builder.grid()
            if stats_out is not None:
                stats_out['grid'] = {'scans_seen': builder.scans_seen,
                                     'scans_rendered': builder.scans_used,
                                     'beams_rendered': builder.beams_used,
                                     'every_k': builder.every_k, 'cells': int(grid.log_odds.size),
                                     'shape': list(grid.log_odds.shape)}
        if cloud is not None:
            points = cloud.points()
            if self.counts:
                points = np.column_stack((points, cloud.counts()))
            if stats_out is not None:
                stats_out['cloud'] = cloud.summary()
        self.builder = self.cloud = None
        return grid, points
