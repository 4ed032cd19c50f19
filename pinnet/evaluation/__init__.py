"""Evaluation metrics (numpy only): place recognition, registration, trajectories, plots,
and readers for the batch tools' JSON Lines results. See each module's docstring for the
exact conventions; DESIGN.md "Metrics" for the protocol they implement.
"""

from pinnet.evaluation.place_recognition import (
    PRCurve,
    Searchable,
    SearchableFn,
    all_of,
    any_of,
    average_precision,
    evaluate_loop_results,
    f1_max,
    other_robots,
    precision_recall_curve,
    previous_frames,
    revisit_positives,
    same_robot,
)
from pinnet.evaluation.plots import plot_pr_curves
from pinnet.evaluation.registration_metrics import (
    RegistrationMetrics,
    evaluate_registration,
    registration_errors,
    relative_transforms,
    rotation_angle_deg,
    rotation_error_deg,
    translation_error_m,
    yaw_errors_deg,
    yaw_from_rotation,
)
from pinnet.evaluation.results_io import (
    LoopResult,
    PairResult,
    loop_results_to_arrays,
    pair_results_to_arrays,
    read_kitti_poses,
    read_loop_results,
    read_pair_results,
    write_loop_results,
    write_pair_results,
)
from pinnet.evaluation.trajectory import (
    ATEResult,
    DriftResult,
    JointATEResult,
    absolute_trajectory_error,
    joint_absolute_trajectory_error,
    kitti_drift,
    relative_pose_error,
    umeyama_alignment,
)
from pinnet.evaluation._se3 import positions_from_poses

__all__ = [
    "ATEResult", "DriftResult", "JointATEResult", "LoopResult", "PRCurve", "PairResult",
    "RegistrationMetrics", "Searchable", "SearchableFn",
    "absolute_trajectory_error", "all_of", "any_of", "average_precision", "evaluate_loop_results",
    "evaluate_registration", "f1_max", "joint_absolute_trajectory_error", "kitti_drift",
    "loop_results_to_arrays", "other_robots", "pair_results_to_arrays", "plot_pr_curves",
    "positions_from_poses", "precision_recall_curve", "previous_frames", "read_kitti_poses",
    "read_loop_results", "read_pair_results", "registration_errors", "relative_pose_error",
    "relative_transforms", "revisit_positives", "rotation_angle_deg", "rotation_error_deg",
    "same_robot", "translation_error_m", "umeyama_alignment", "write_loop_results",
    "write_pair_results", "yaw_errors_deg", "yaw_from_rotation",
]
