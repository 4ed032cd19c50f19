"""Size limits and numerical tolerances, in one place.

The limits bound what a hostile or buggy peer can make a receiver allocate, and they are
generous for real LiDAR keyframes. Each per-field limit is checked on its own; the total
MAX_MESSAGE_BYTES is the backstop (e.g. MAX_KEYPOINTS x MAX_DESCRIPTOR_DIM float32
descriptors alone are exactly 32 MiB, so such a keyframe is refused as a whole).

The codec reads these through the module (``limits.MAX_...``) at call time, so a test or a
deployment may lower one with monkeypatching; raising one above what the peers use breaks
interoperability.
"""

from __future__ import annotations

# ---- sizes -----------------------------------------------------------------------------

#: Largest encoded message, in bytes (32 MiB). Checked before unpacking on decode and
#: after packing on encode.
MAX_MESSAGE_BYTES: int = 32 * 1024 * 1024

#: Most keypoints (K) in one Keyframe.
MAX_KEYPOINTS: int = 8192

#: Largest local-descriptor dimension (D) in one Keyframe.
MAX_DESCRIPTOR_DIM: int = 1024

#: Largest global retrieval key (G) in one Keyframe.
MAX_GLOBAL_KEY_DIM: int = 4096

#: Most points (N) in one ScanReply (500k x 3 float32 = 6 MB).
MAX_SCAN_POINTS: int = 500_000

#: Most robots named in one MapUpdate.
MAX_ROBOTS: int = 256

#: Most optimised keyframe poses for one robot in one MapUpdate. A MapUpdate may carry only
#: the robots whose poses changed, which keeps large maps under MAX_MESSAGE_BYTES.
MAX_TRAJECTORY_POSES: int = 100_000

#: Longest robot or fleet id (ids also obey the charset in protocol.ids).
MAX_ID_LEN: int = 64

#: Longest RobotStatus.state token.
MAX_STATE_LEN: int = 64

#: Largest seq / frame index / counter: an int64, so every peer language can hold it.
MAX_INT: int = 2**63 - 1

#: Most dimensions of one encoded array (poses are (M, 4, 4)).
MAX_ARRAY_NDIM: int = 4

#: Longest key expression parse_key looks at.
MAX_KEY_LEN: int = 256

# Unpacker bounds for structure other than array payloads: our messages hold only short
# strings, shape lists and per-robot maps, so anything bigger is garbage or an attack.
MAX_WIRE_STR_LEN: int = 1024
MAX_WIRE_LIST_LEN: int = 16
MAX_WIRE_MAP_LEN: int = MAX_ROBOTS + 16

# ---- tolerances ------------------------------------------------------------------------

#: Rotation blocks must satisfy ||R^T R - I||_F < ROTATION_ORTHO_TOL ...
ROTATION_ORTHO_TOL: float = 1e-4
#: ... and |det R - 1| < ROTATION_DET_TOL (a reflection has det -1).
ROTATION_DET_TOL: float = 1e-3
#: The last row of a 4x4 transform must be [0, 0, 0, 1] within this (absolute) tolerance.
LAST_ROW_TOL: float = 1e-9

#: Covariance / information matrices: max|C - C^T| <= SYMMETRY_RTOL * max|C| ...
SYMMETRY_RTOL: float = 1e-6
#: ... and min eigenvalue >= -PSD_RTOL * max|eigenvalue| (positive semi-definite).
PSD_RTOL: float = 1e-6

#: Keyframe normals must have unit length within this tolerance.
NORMAL_NORM_TOL: float = 1e-3
