"""Precomputed HMR results: schema validation, Anny and SMPL meshes, PHALP and TokenHMR converters."""

import pickle

import numpy as np
import pytest

from anthrotap.camera import project
from anthrotap.errors import InputError
from anthrotap.mesh.hmr_import import (HMR_FORMAT, convert_phalp, convert_tokenhmr, load_hmr_npz, read_pickle,
                                  rotmat_to_rotvec, save_hmr_npz)
from anthrotap.mesh import MeshRecoveryConfig, meshes_from_hmr, recover_meshes
from anthrotap.synth import OracleConfig, SceneConfig, generate_scene

SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]


def _rotmat(rotvec):
    import roma
    import torch

    return roma.rotvec_to_rotmat(torch.as_tensor(np.asarray(rotvec, np.float64))).numpy()


@pytest.fixture(scope="module")
def scene(body):
    return generate_scene(SceneConfig(n_people=2, n_frames=6, width=320, height=180, seed=5), body)


def _anny_results(scene, rows=None):
    P, T = scene.vertices.shape[:2]
    p, t = np.meshgrid(np.arange(P), np.arange(T), indexing="ij")
    p, t = p.ravel(), t.ravel()
    K = scene.intrinsics
    results = {"format": HMR_FORMAT, "body_model": "anny", "image_size": np.array([K.height, K.width]),
               "intrinsics": np.array([K.fx, K.fy, K.cx, K.cy]), "frame": t, "person": p + 7,
               "betas": scene.phenotype[p], "global_orient": scene.global_orient[p, t],
               "body_pose": scene.body_pose[p, t], "transl": scene.transl[p, t]}
    if rows is not None:
        results = {k: (v[rows] if np.ndim(v) and len(v) == P * T else v) for k, v in results.items()}
    return results


def test_anny_results_give_the_scene_meshes_at_any_decode_size(body, scene, tmp_path):
    path = save_hmr_npz(tmp_path / "r.npz", _anny_results(scene, rows=np.arange(12) != 3))  # one row missing
    frames = np.zeros((6, 180, 320, 3), np.uint8)
    meshes = recover_meshes(frames, 30.0, MeshRecoveryConfig(backend="precomputed", precomputed_path=path), body=body)
    assert meshes.vertices.shape == scene.vertices.shape and meshes.body_model == "anny"
    assert not meshes.tracked[0, 3] and meshes.tracked.sum() == 11
    np.testing.assert_allclose(meshes.vertices[meshes.tracked], scene.vertices[meshes.tracked], atol=1e-4)
    half = meshes_from_hmr(load_hmr_npz(path), 6, (90, 160), body=body)  # frames decoded at half size
    full_xy, _ = project(meshes.vertices[1, 2], meshes.intrinsics)
    half_xy, _ = project(half.vertices[1, 2], half.intrinsics)
    np.testing.assert_allclose(half_xy, (full_xy + 0.5) / 2 - 0.5, atol=1e-3)


@pytest.mark.parametrize("edit, message", [
    (lambda r: r["transl"].__setitem__((0, 1), np.nan), "transl contains NaN"),
    (lambda r: r.__setitem__("body_pose", r["body_pose"][:, :50]), "body_pose has shape"),
    (lambda r: r.pop("betas"), "missing keys"),
    (lambda r: r.__setitem__("person", r["person"] * 0), "duplicate"),
    (lambda r: r["transl"].__setitem__((2, 2), -1.0), "in front of the camera"),
    (lambda r: r.__setitem__("frame", r["frame"] + 100), "past the video"),
])
def test_bad_results_are_rejected_with_the_file_and_field(body, scene, tmp_path, edit, message):
    results = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in _anny_results(scene).items()}
    edit(results)
    path = tmp_path / "bad.npz"
    np.savez(path, **results)
    with pytest.raises(InputError, match=message) as err:
        meshes_from_hmr(load_hmr_npz(path), 6, (180, 320), body=body)
    assert str(path) in str(err.value)


def test_pickles_need_trust(tmp_path):
    path = tmp_path / "x.pkl"
    path.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(InputError, match="refusing to unpickle"):
        read_pickle(path)
    assert read_pickle(path, trust=True) == {"a": 1}
    obj = tmp_path / "obj.npz"
    np.savez(obj, format=np.array([{"evil": 1}], dtype=object))
    with pytest.raises(InputError, match="plain-array"):
        load_hmr_npz(obj)


@pytest.fixture(scope="module")
def smpl_file(tmp_path_factory):
    """A generated SMPL model file of the official shapes (not the real model)."""
    rng = np.random.default_rng(0)
    joints = rng.normal(size=(24, 3)) * 0.3
    v = joints[rng.integers(0, 24, 6890)] + rng.normal(size=(6890, 3)) * 0.05
    nearest = np.argmin(((v[:, None] - joints[None]) ** 2).sum(-1), 1)
    weights = np.eye(24)[nearest]
    J_reg = weights.T / weights.sum(0)[:, None]
    arrays = {"v_template": v, "shapedirs": rng.normal(size=(6890, 3, 10)) * 0.01,
              "posedirs": rng.normal(size=(6890, 3, 207)) * 0.02,  # non-zero pose blend shapes
              "J_regressor": J_reg, "weights": weights, "kintree_table": np.array([SMPL_PARENTS, list(range(24))]),
              "f": rng.integers(0, 6890, (13776, 3))}
    path = tmp_path_factory.mktemp("smpl") / "smpl_generated.npz"
    np.savez(path, **arrays)
    return path, arrays


def test_phalp_results_through_smpl(smpl_file):
    path, arrays = smpl_file
    rng = np.random.default_rng(1)
    H, W = 360, 640
    results, truth = {}, []
    for t in range(4):
        entry = {"tid": [3, 9], "tracked_time": [0, 1 if t == 2 else 0], "smpl": [], "camera": []}
        for i in range(2):
            go, bp = rng.normal(size=3) * 0.3, rng.normal(size=(23, 3)) * 0.1
            entry["smpl"].append({"global_orient": _rotmat(go)[None], "body_pose": _rotmat(bp),
                                  "betas": rng.normal(size=10) * 0.5})
            entry["camera"].append(np.array([0.1 * i, 0.2, 8.0 + t]))
            truth.append((t, i, go, bp))
        results[f"frame_{t:04d}.jpg"] = entry
    schema = convert_phalp(results, (H, W))
    assert len(schema["frame"]) == 7  # person 9 not detected in frame 2
    # by hand: the 640 x 640 padded square is PHALP's 256 px frame scaled 2.5x: f = 5000 * 2.5 = 12500;
    # its centre 128 * 2.5 = 320 is x = 320, y = 320 - 140 (top padding) in continuous pixels
    np.testing.assert_allclose(schema["intrinsics"], [12500.0, 12500.0, 319.5, 179.5])
    go_back = schema["global_orient"][0]
    np.testing.assert_allclose(go_back, truth[0][2], atol=1e-5)
    schema["format"] = HMR_FORMAT
    meshes = meshes_from_hmr(schema, 4, (H, W), smpl_model_path=path)
    assert meshes.body_model == "smpl" and meshes.vertices.shape == (2, 4, 6890, 3)
    assert meshes.tracked.sum() == 7 and not meshes.tracked[1, 2]
    assert np.isfinite(meshes.vertices[meshes.tracked]).all()
    # root translation lands where PHALP's padded-square camera puts it
    # by hand: in the 256 px frame x = 128 + 5000 * 0.1 / 8 = 190.5, y = 128 + 5000 * 0.2 / 8 = 253;
    # x 2.5 -> 476.25, 632.5; less the top padding 140 -> y 492.5; raster (centres at integers) -0.5
    xy, _ = project(np.array([[0.1, 0.2, 8.0]]), meshes.intrinsics)
    np.testing.assert_allclose(xy[0], [475.75, 492.0], atol=1e-3)


def test_smpl_rest_pose_is_the_template_plus_translation(smpl_file):
    from anthrotap.mesh.smpl_model import SmplModel

    path, arrays = smpl_file
    model = SmplModel(path)
    v = model.posed_vertices(np.zeros((1, 23, 3)), np.zeros((1, 10)), np.zeros((1, 3)), np.array([[0, 0, 5.0]]))
    np.testing.assert_allclose(v[0], arrays["v_template"] + [0, 0, 5.0], atol=1e-5)
    official = path.with_suffix(".pkl")
    official.write_bytes(b"not read")
    with pytest.raises(InputError, match="converted .npz"):
        SmplModel(official)


def _intrinsics(schema, W, H):
    from anthrotap.camera import Intrinsics

    fx, fy, cx, cy = schema["intrinsics"]
    return Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=W, height=H)


def test_smpl_pose_blend_shapes_are_applied_in_the_rest_frame(smpl_file):
    """Against the SMPL formula by hand (not smplx): a vertex skinned to the root alone, with the
    root unrotated, moves by its pose blend shapes sum_k P[v, :, k] (R_j - I)_k only."""
    from anthrotap.mesh.smpl_model import SmplModel

    path, arrays = smpl_file
    model = SmplModel(path)
    body_pose = np.zeros((1, 23, 3))
    body_pose[0, 2] = [0.0, 0.0, 0.7]  # joint 3 about z
    body_pose[0, 10] = [0.4, 0.0, 0.0]  # joint 11 about x
    v = model.posed_vertices(body_pose, np.zeros((1, 10)), np.zeros((1, 3)), np.array([[0.0, 0.0, 5.0]]))[0]
    feature = np.zeros((23, 3, 3))
    c, s_ = np.cos(0.7), np.sin(0.7)
    feature[2] = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]]) - np.eye(3)
    c, s_ = np.cos(0.4), np.sin(0.4)
    feature[10] = np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]]) - np.eye(3)
    root_only = np.flatnonzero(arrays["weights"][:, 0] == 1)
    assert len(root_only) > 50
    expected = arrays["v_template"][root_only] + arrays["posedirs"][root_only] @ feature.ravel() + [0, 0, 5.0]
    np.testing.assert_allclose(v[root_only], expected, atol=1e-4)
    offsets = np.abs(arrays["posedirs"][root_only] @ feature.ravel())
    assert offsets.max() > 0.01  # the blend shapes moved them measurably


def test_tokenhmr_camera_puts_the_root_at_the_crop_position():
    s, tx, ty, cx, cy, b = 0.8, 0.1, -0.2, 400.0, 150.0, 120.0
    out = {"frame": np.array([0]), "person": np.array([0]), "pred_cam": np.array([[s, tx, ty]]),
           "box_center": np.array([[cx, cy]]), "box_size": np.array([b]), "img_size": np.array([640, 360]),
           "global_orient": _rotmat(np.zeros((1, 1, 3))), "body_pose": _rotmat(np.zeros((1, 23, 3))),
           "betas": np.zeros((1, 10))}
    schema = convert_tokenhmr(out)
    f = schema["intrinsics"][0]
    assert f == pytest.approx(5000 / 256 * 640)
    X, Y, Z = schema["transl"][0]
    # by hand: the root sits at the crop centre + t * s * b / 2 = 400 + 0.1 * 0.8 * 60 = 404.8 and
    # 150 - 0.2 * 0.8 * 60 = 140.4 (continuous pixels; raster 404.3, 139.9)
    xy, _ = project(np.array([[X, Y, Z]]), _intrinsics(schema, 640, 360))
    np.testing.assert_allclose(xy[0], [404.3, 139.9], atol=1e-3)
    np.testing.assert_allclose(rotmat_to_rotvec(_rotmat([0.3, 0, 0])), [0.3, 0, 0], atol=1e-6)


def test_backends_are_selected_by_config(body, scene):
    frames = np.zeros((6, 180, 320, 3), np.uint8)
    exact = recover_meshes(frames, 30.0, MeshRecoveryConfig(backend="oracle", oracle=OracleConfig.exact()),
                           body=body, scene=scene)
    np.testing.assert_allclose(exact.vertices, scene.vertices, atol=1e-5)
    with pytest.raises(InputError, match="synthetic scenes only"):
        recover_meshes(frames, 30.0, MeshRecoveryConfig(backend="oracle"), body=body)
    with pytest.raises(InputError, match="needs precomputed_path"):
        recover_meshes(frames, 30.0, MeshRecoveryConfig(backend="precomputed"), body=body)
    with pytest.raises(ValueError, match="backend"):
        MeshRecoveryConfig(backend="tokenhmr")
