"""Pose-graph refinement after the filter (issue 4): keyframes of the best particle's path,
odometry and loop edges by scan-to-submap ICP, a sparse robust SE(2) optimisation, and every
scan's pose re-derived from its keyframe.

Modules, one job each: ``graph`` (nodes and edges), ``keyframes`` (which scans, their
decimated points), ``constraints`` (odometry and loop edges), ``optimize`` (Gauss-Newton /
Levenberg-Marquardt with a robust kernel and residual pruning), ``refine`` (the entry point
``refine_result``).
"""
# (``optimize`` the function is not re-exported here: it would shadow the submodule of the
# same name for ``import stsoslam_offline.posegraph.optimize``)
from stsoslam_offline.posegraph.graph import PoseGraph
from stsoslam_offline.posegraph.refine import RefineOutput, refine_result

__all__ = ['PoseGraph', 'refine_result', 'RefineOutput']
