"""Mesh recovery stage: per person track and frame, a posed body mesh in the camera frame.

The stage's public API is this package; its modules are the sub-steps of the default backend,
in pipeline order:

- :mod:`.detect`: BlazePose people and 33 landmarks per frame (mediapipe; :mod:`.pose_bundle`
  builds its multi-person model bundle, :mod:`.landmarks` names the keypoints);
- :mod:`.track`: identity over time (per-frame assignment, left-right mirror invariant);
- :mod:`.recall`: crops re-run where a tracked person was missed;
- :mod:`.reid`: tracks cut where people touch and re-linked by appearance (crossings, re-entries);
- :mod:`.orientation`: each track's left/right labelling repaired over time;
- :mod:`.silhouette`: segmentation masks of uncontacted person-frames for the fit;
- :mod:`.fit`: Anny fitted to each track (:mod:`.keypoints`: the fast keypoint regressor);
- :mod:`.recover`: the backends (``fit``, ``precomputed`` from :mod:`.hmr_import` with
  :mod:`.smpl_model`, ``oracle``) and the :class:`MeshSequence` they return, whose vertices are
  posed on access (:mod:`.posed_vertices`).

:mod:`.boxes` holds the keypoint boxes and IoU the others share.
"""

from .recover import (MeshRecoveryConfig, MeshSequence, mesh_arrays, meshes_from_arrays, meshes_from_fit,
                      meshes_from_hmr, meshes_from_oracle, recover_meshes)

__all__ = ["MeshRecoveryConfig", "MeshSequence", "recover_meshes", "meshes_from_fit", "meshes_from_hmr",
           "meshes_from_oracle", "mesh_arrays", "meshes_from_arrays"]
