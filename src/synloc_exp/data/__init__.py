"""Data: the SynLoc format (validation, reading, writing), the frame dataset, where a configured split lives
(``sources``), raw-scene conversion (``convert``) and the embedded synthetic benchmark (``synthetic``).

May import :mod:`synloc_exp.geometry` and :mod:`synloc_exp.io` only.
"""

from synloc_exp.data.dataset import (
    SynLocDataset,
    check_layout,
    dataset_fingerprint,
    scale_annotation,
    scale_coco,
)
from synloc_exp.data.format import (
    CATEGORIES,
    KEYPOINT_NAMES,
    SynLocFormatError,
    annotation_path,
    flatten_keypoints,
    image_dir,
    load_annotations,
    nest_keypoints,
    normalize_annotations,
    validate_annotations,
    write_annotations,
)

__all__ = [
    "CATEGORIES",
    "KEYPOINT_NAMES",
    "SynLocDataset",
    "SynLocFormatError",
    "annotation_path",
    "check_layout",
    "dataset_fingerprint",
    "flatten_keypoints",
    "image_dir",
    "load_annotations",
    "nest_keypoints",
    "normalize_annotations",
    "scale_annotation",
    "scale_coco",
    "validate_annotations",
    "write_annotations",
]
