"""Retrieval-based localization: poses, metrics, the faiss reference index, Localizer, file formats
(hloc, kapture, NVM, RobotCar Seasons, visuallocalization.net).

Example:
    >>> import numpy as np
    >>> from nightday.retrieve import Pose, ReferenceIndex, pose_error
    >>> index = ReferenceIndex(2)
    >>> index.add(np.eye(2, dtype=np.float32), ["db/a.jpg", "db/b.jpg"],
    ...           {"db/a.jpg": Pose((1, 0, 0, 0), (0, 0, 0)), "db/b.jpg": Pose((1, 0, 0, 0), (5, 0, 0))})
    >>> index.search(np.array([[0.1, 0.9]], np.float32), k=1).names
    [['db/b.jpg']]
"""

from nightday._preprocess import DENOISE_DEFAULT_STRENGTH, clip_highlights, denoise
from nightday.retrieve._bank import QueryBank
from nightday.retrieve._formats import (
    read_nvm,
    read_pairs,
    read_pose_file,
    read_poses,
    read_query_list,
    read_robotcar_v2_train,
    write_pairs,
    write_poses,
    write_submission,
)
from nightday.retrieve._hloc import (
    HLOC_KEY,
    HlocGlobalFeatures,
    read_hloc_global_features,
    write_hloc_global_features,
)
from nightday.retrieve._index import ReferenceIndex, SearchResult
from nightday.retrieve._kapture import (
    read_kapture_global_features,
    read_kapture_pairs,
    read_kapture_poses,
    read_kapture_records,
    write_kapture_global_features,
    write_kapture_pairs,
    write_kapture_records,
    write_kapture_trajectories,
)
from nightday.retrieve._localizer import (
    CSLS_CANDIDATES,
    AdaptsToReferences,
    ImageEncoder,
    LocalizationResult,
    Localizer,
    Translates,
    equalize_histogram,
)
from nightday.retrieve._pose import (
    DEFAULT_THRESHOLDS,
    Pose,
    pose_accuracy,
    pose_error,
    positives_within_radius,
    quaternion_to_rotation,
    recall_at_n,
    rotation_to_quaternion,
)

__all__ = [
    "AdaptsToReferences",
    "CSLS_CANDIDATES",
    "DEFAULT_THRESHOLDS",
    "DENOISE_DEFAULT_STRENGTH",
    "HLOC_KEY",
    "HlocGlobalFeatures",
    "ImageEncoder",
    "LocalizationResult",
    "Localizer",
    "Pose",
    "QueryBank",
    "ReferenceIndex",
    "SearchResult",
    "Translates",
    "clip_highlights",
    "denoise",
    "equalize_histogram",
    "pose_accuracy",
    "pose_error",
    "positives_within_radius",
    "quaternion_to_rotation",
    "read_hloc_global_features",
    "read_kapture_global_features",
    "read_kapture_pairs",
    "read_kapture_poses",
    "read_kapture_records",
    "read_nvm",
    "read_pairs",
    "read_pose_file",
    "read_poses",
    "read_query_list",
    "read_robotcar_v2_train",
    "recall_at_n",
    "rotation_to_quaternion",
    "write_hloc_global_features",
    "write_kapture_global_features",
    "write_kapture_pairs",
    "write_kapture_records",
    "write_kapture_trajectories",
    "write_pairs",
    "write_poses",
    "write_submission",
]
