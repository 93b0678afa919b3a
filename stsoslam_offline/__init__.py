"""stsoslam-offline: offline 2-D laser + odometry SLAM with STSOSLAM and its baselines."""

__version__ = '0.1.0'
