"""Describers: turn one scan into a :class:`~pinnet.description.Description`.

``FPFHDescriber`` is the handcrafted baseline (open3d FPFH); the learned PinNet describer
lives with the network. Importing this package imports neither open3d nor torch.
"""

from pinnet.describers.fpfh import FPFHConfig, FPFHDescriber, fpfh_ransac_icp

__all__ = ["FPFHConfig", "FPFHDescriber", "fpfh_ransac_icp"]
