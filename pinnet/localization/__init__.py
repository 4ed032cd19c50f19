"""Single-shot localisation of a scan in a prebuilt point-cloud map (paper, sections IV-D/E).

Modules, one job each:

* ``map_cloud``      -- the prebuilt map: a PLY/PCD file, or a KITTI-layout sequence
                        accumulated with its poses (moving objects filtered out);
* ``map_index``      -- the dense map sorted into columns, for fast crops;
* ``submaps``        -- free ground, one viewpoint per window, virtual scans of the map;
* ``describers``     -- the map's describer by name (fpfh | pinnet) and its recorded spec;
* ``descriptor_map`` -- ``DescriptorMap``: build, save, load (versioned npz);
* ``scoring``        -- every window against a query: eq. 3, mutual matches, consistency;
* ``localize``       -- ``Localizer``: rank -> top 3 -> SVD + GICP -> dense inlier ratio -> accept;
* ``simulated``      -- map and query drives through a simulated world (tests, tuning, bench);
* ``cli``            -- ``pinnet build-map`` and ``pinnet localize``.

Names below resolve lazily (PEP 562): importing the package imports neither open3d nor torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pinnet._lazy import lazy_exports

_EXPORTS = {
    "MapCloudConfig": "map_cloud",
    "accumulate_scans": "map_cloud",
    "file_map_cloud": "map_cloud",
    "sequence_map_cloud": "map_cloud",
    "MapIndex": "map_index",
    "SubmapConfig": "submaps",
    "free_ground": "submaps",
    "viewpoints": "submaps",
    "virtual_scan": "submaps",
    "DescriberSpec": "describers",
    "DescriberUnavailable": "describers",
    "make_describer": "describers",
    "DescriptorMap": "descriptor_map",
    "DescriptorMapFormatError": "descriptor_map",
    "ScoringConfig": "scoring",
    "score_windows": "scoring",
    "LocalizationConfig": "localize",
    "LocalizationResult": "localize",
    "Localizer": "localize",
}

__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:
    from .describers import DescriberSpec, DescriberUnavailable, make_describer
    from .descriptor_map import DescriptorMap, DescriptorMapFormatError
    from .localize import LocalizationConfig, LocalizationResult, Localizer
    from .map_cloud import MapCloudConfig, accumulate_scans, file_map_cloud, sequence_map_cloud
    from .map_index import MapIndex
    from .scoring import ScoringConfig, score_windows
    from .submaps import SubmapConfig, free_ground, viewpoints, virtual_scan

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
