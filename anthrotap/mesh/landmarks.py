"""Keypoint layouts: BlazePose's 33 landmarks and the COCO-17 subset the body model regresses.

BlazePose (mediapipe) numbers its landmarks 0..32; COCO-17 keypoints are a subset of them, so
``BLAZEPOSE_TO_COCO[k]`` is the BlazePose index of COCO keypoint k.
"""

import numpy as np

__all__ = ["BLAZEPOSE_FLIP", "BLAZEPOSE_NAMES", "COCO_NAMES", "BLAZEPOSE_TO_COCO", "COCO_HIPS", "COCO_SHOULDERS", "COCO_FLIP",
           "FIT_NAMES", "BLAZEPOSE_TO_FIT", "to_coco"]

BLAZEPOSE_NAMES = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
    "right_ankle", "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)
COCO_NAMES = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee", "right_knee",
    "left_ankle", "right_ankle",
)
#: BlazePose index of each landmark's left/right mirror.
BLAZEPOSE_FLIP = np.array([BLAZEPOSE_NAMES.index(n.replace("left", "#").replace("right", "left").replace("#", "right"))
                           for n in BLAZEPOSE_NAMES], np.int64)
BLAZEPOSE_TO_COCO = np.array([BLAZEPOSE_NAMES.index(n) for n in COCO_NAMES], np.int64)
COCO_HIPS = (11, 12)
COCO_SHOULDERS = (5, 6)
#: COCO index of each keypoint's left/right mirror.
COCO_FLIP = np.array([COCO_NAMES.index(n.replace("left", "#").replace("right", "left").replace("#", "right"))
                      for n in COCO_NAMES], np.int64)


#: Keypoints used to fit the body model: COCO-17 plus heels and big toes, named as Anny's regressor
#: names them (``anny/data/keypoints/coco.pth``); BlazePose's foot_index is the big toe.
FIT_NAMES = COCO_NAMES + ("left_heel", "right_heel", "left_big_toe", "right_big_toe")
BLAZEPOSE_TO_FIT = np.concatenate([BLAZEPOSE_TO_COCO, [BLAZEPOSE_NAMES.index(n) for n in (
    "left_heel", "right_heel", "left_foot_index", "right_foot_index")]]).astype(np.int64)


def to_coco(blazepose: np.ndarray) -> np.ndarray:
    """(..., 33, C) BlazePose landmarks -> (..., 17, C) COCO-17 keypoints."""
    return np.asarray(blazepose)[..., BLAZEPOSE_TO_COCO, :]
