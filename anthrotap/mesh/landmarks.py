"""Keypoint layouts: BlazePose's 33 landmarks and the COCO-17 subset the body model regresses.

BlazePose (mediapipe) numbers its landmarks 0..32; COCO-17 keypoints are a subset of them, so
``BLAZEPOSE_TO_COCO[k]`` is the BlazePose index of COCO keypoint k.
"""

import numpy as np

__all__ = ["BLAZEPOSE_FLIP", "BLAZEPOSE_OFFSETS_M", "BLAZEPOSE_NAMES", "COCO_NAMES", "BLAZEPOSE_TO_COCO", "COCO_HIPS",
           "COCO_SHOULDERS", "COCO_FLIP", "FIT_NAMES", "BLAZEPOSE_TO_FIT", "to_coco"]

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

#: Where BlazePose puts each fitted landmark on a body, against Anny's COCO regressor: an offset in
#: metres in Anny's rest frame (x: to the body's left, y: backwards, z: up), carried by the keypoint's
#: main bone (:class:`~anthrotap.mesh.keypoints.KeypointModel`'s ``offsets``). Measured on rendered
#: bodies by ``bench/keypoint_offsets.py`` (2026-12-17; 1,253 matched detections in 18 scenes, left
#: and right tied, kept where they lowered the error on 9 other scenes): BlazePose's hips sit 2.5 cm
#: higher and 1.3 cm further in, its knees and ankles 1.7-1.9 cm higher, its ears 3.3 cm further in,
#: its foot_index 4.8 cm behind the regressor's big-toe tip (towards the ball of the foot). On 9 held-out scenes the
#: median landmark-to-keypoint distance fell from 1.68% to 1.28% of the person's height. The wrists
#: have none (the pair did not gain on the selection scenes).
BLAZEPOSE_OFFSETS_M = {
    "nose": (0.0, 0.0143, 0.0026),
    "left_eye": (-0.0089, 0.016, 0.0001),
    "right_eye": (0.0089, 0.016, 0.0001),
    "left_ear": (-0.0334, -0.0186, 0.0054),
    "right_ear": (0.0334, -0.0186, 0.0054),
    "left_shoulder": (-0.0118, -0.003, -0.0167),
    "right_shoulder": (0.0118, -0.003, -0.0167),
    "left_elbow": (-0.0052, -0.003, 0.011),
    "right_elbow": (0.0052, -0.003, 0.011),
    "left_hip": (-0.0125, 0.0014, 0.0246),
    "right_hip": (0.0125, 0.0014, 0.0246),
    "left_knee": (-0.013, -0.0057, 0.0166),
    "right_knee": (0.013, -0.0057, 0.0166),
    "left_ankle": (0.0001, -0.008, 0.0189),
    "right_ankle": (-0.0001, -0.008, 0.0189),
    "left_heel": (-0.0051, -0.0154, 0.0216),
    "right_heel": (0.0051, -0.0154, 0.0216),
    "left_big_toe": (0.0168, 0.0477, 0.0021),
    "right_big_toe": (-0.0168, 0.0477, 0.0021),
}


def to_coco(blazepose: np.ndarray) -> np.ndarray:
    """(..., 33, C) BlazePose landmarks -> (..., 17, C) COCO-17 keypoints."""
    return np.asarray(blazepose)[..., BLAZEPOSE_TO_COCO, :]
