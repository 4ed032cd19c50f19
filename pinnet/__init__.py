"""PinNet: keypoint-aware learned local LiDAR descriptors, their training, matching and
registration, KITTI-layout sequence I/O and a LiDAR world simulator.

Usable as a plain library with no network at all. Heavy submodules (torch, open3d) are
imported lazily by the modules that need them, so ``import pinnet`` stays cheap.
"""

__version__ = "0.1.0"
