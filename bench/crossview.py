"""Cross-view referee: labels of one real camera judged by the other calibrated cameras.

Data: ``Pose2Sim/Demo_SinglePerson`` from the pose2sim 0.10.49 wheel on PyPI (BSD-3; fetched into
``.cache/pose2sim/`` on first use): four calibrated 1080x1920 60 fps cameras of one person,
Qualisys calibration (``anthrotap.multiview.read_qualisys``).

1. Each view runs through the pipeline alone (mesh recovery, projection, visibility, flow,
   filtering; decoded at ``--max-side``), as a user would run it. Labels = the exported tracks'
   labelled-visible points. Every person gets the same sampled vertex ids, so vertex q of the
   subject is the same body point in every view.
2. Frame offsets between cameras (not exactly synchronised) are found from the data: the
   integer offsets (-8..8 frames) that minimise the median reprojection error of all labels of
   each view's longest track; found again once the subject's tracks are known (3).
3. Identity across views: a view's tracks belong to the subject when their labels agree with
   the other views' (median reprojection error under ``--match-px`` at 256 px); the seeds are one
   track per view, the combination whose fitted hip centres triangulate best.
4. Score of view v: for each label of v whose vertex is labelled in at least 2 other views
   (same time), triangulate it from those views (undistorted, DLT), reproject into v, and count
   the error at the 256-px scale: delta_1, 2, 4, 8, 16 (share within x px) and delta_avg.
5. The referee's own error: the same scoring of synthetic labels made from the points
   triangulated from all views, reprojected, plus Gaussian noise of ``sigma`` px per axis at the
   256-px scale in every view (0, 1, 2): labels 2 px off per axis in every view score about
   0.53 here, not the 0.675 a direct comparison would give.
6. Mirrored fits: a view's fitted body keypoints (regressed from its meshes) closer to the
   triangulated keypoints swapped left-right than to them.

    .venv/bin/python bench/crossview.py [--max-side 640] [--frames 100] [--json out.json]
    .venv/bin/python bench/crossview.py --annotate-only views.npz   # step 1 only (e.g. with older code)
    .venv/bin/python bench/crossview.py --views views.npz           # score saved views
"""

import argparse
import json
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / ".cache" / "pose2sim"
DEMO = DATA / "Pose2Sim" / "Demo_SinglePerson"
WHEEL = "pose2sim==0.10.49"
THRESHOLDS = (1, 2, 4, 8, 16)
#: FIT keypoints a left-right mirror exchanges (shoulders .. big toes).
MIRROR = (("left_shoulder", "right_shoulder"), ("left_elbow", "right_elbow"), ("left_wrist", "right_wrist"),
          ("left_hip", "right_hip"), ("left_knee", "right_knee"), ("left_ankle", "right_ankle"))


def ensure_data() -> Path:
    """The demo's videos and calibration, extracted from the pose2sim wheel (never committed)."""
    if (DEMO / "calibration" / "Calib.qca.txt").is_file() and len(list((DEMO / "videos").glob("cam0*.mp4"))) == 4:
        return DEMO
    DATA.mkdir(parents=True, exist_ok=True)
    wheels = list(DATA.glob("pose2sim-0.10.49-*.whl"))
    if not wheels:
        subprocess.run([sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", WHEEL, "-d", str(DATA)], check=True)
        wheels = list(DATA.glob("pose2sim-0.10.49-*.whl"))
    with zipfile.ZipFile(wheels[0]) as zf:
        for name in zf.namelist():
            if name.startswith("Pose2Sim/Demo_SinglePerson/videos/") or name.endswith("Demo_SinglePerson/calibration/Calib.qca.txt"):
                zf.extract(name, DATA)
    return DEMO


def annotate_views(max_side: int, frames: int, mesh_settings: dict | None = None,
                   filter_settings: dict | None = None) -> dict:
    """Step 1: each view through the pipeline alone. Returns arrays per view (saved with np.savez)."""
    from anthrotap.body import load_body_model
    from anthrotap.filtering import FilterParams
    from anthrotap.flow import compute_flows
    from anthrotap.pipeline import TrackConfig, annotate_meshes, sample_track_vertices
    from anthrotap.video import DecodeConfig, read_frames

    try:
        from anthrotap.mesh import MeshRecoveryConfig, recover_meshes
        from anthrotap.mesh.keypoints import KeypointModel
    except ImportError:  # the layout before anthrotap/mesh/ (for baselines from older commits)
        from anthrotap.body_keypoints import KeypointModel
        from anthrotap.mesh_recovery import MeshRecoveryConfig, recover_meshes

    demo = ensure_data()
    body = load_body_model()
    km = KeypointModel(body)
    ids = sample_track_vertices(body.rest_vertices, TrackConfig())
    out = {"vertex_ids": ids}
    for c in range(4):
        video, fps = read_frames(demo / "videos" / f"cam0{c + 1}.mp4", DecodeConfig(max_side=max_side, max_frames=frames))
        t0 = time.perf_counter()
        meshes = recover_meshes(video, fps, MeshRecoveryConfig(**(mesh_settings or {})), body=body)
        t_mesh = time.perf_counter() - t0
        ann = annotate_meshes(meshes.vertices, meshes.tracked, meshes.faces, meshes.intrinsics, ids,
                              flows=compute_flows(video), filtering=FilterParams(**(filter_settings or {})))
        P, T = meshes.tracked.shape
        kp = np.full((P, T, km.n_keypoints, 3), np.nan, np.float32)
        for p in range(P):
            ok = np.flatnonzero(meshes.tracked[p])
            if len(ok):
                kp[p, ok] = km.from_vertices(np.asarray(meshes.vertices[p])[ok])
        K = meshes.intrinsics
        z = np.where(kp[..., 2] > 0, kp[..., 2], np.nan)
        kp2 = np.stack([K.fx * kp[..., 0] / z + K.cx, K.fy * kp[..., 1] / z + K.cy], -1)
        label = ann.label_visible & ann.filtered.keep[:, None]
        out.update({f"v{c}_tracks": ann.projected.tracks, f"v{c}_label": label, f"v{c}_keypoints": kp2.astype(np.float32),
                    f"v{c}_tracked": meshes.tracked, f"v{c}_size": np.array(video.shape[1:3]),
                    f"v{c}_seconds_mesh": np.array(t_mesh), f"v{c}_observed": meshes.observed})
        print(f"view {c + 1}: {video.shape[1]}x{video.shape[2]}, {P} tracks, {int(meshes.tracked.sum())} person-frames "
              f"meshed, {int(label.sum())} labels, mesh recovery {t_mesh:.1f} s", flush=True)
    return out


def _per_view(views: dict, c: int, Q: int):
    """(P, Q, T, 2) tracks and (P, Q, T) labels of view c."""
    tr, lb = views[f"v{c}_tracks"], views[f"v{c}_label"]
    P = tr.shape[0] // Q
    return tr.reshape(P, Q, *tr.shape[1:]), lb.reshape(P, Q, lb.shape[1])


def _reprojection_errors(cams, pts, ok, hold: int | None = None):
    """Errors (px) of each view's points against the triangulation from the others (hold=None:
    all views against the triangulation from all). pts (C, N, 2), ok (C, N)."""
    from anthrotap.multiview import triangulate

    errs = {}
    views = range(len(cams)) if hold is None else [hold]
    X_all = triangulate(cams, pts, ok) if hold is None else None  # the same for every view
    for v in views:
        if hold is None:
            use, X = ok, X_all
        else:
            use = ok.copy()
            use[v] = False
            X = triangulate(cams, pts, use)
        rp = cams[v].project(X)
        e = np.linalg.norm(rp - pts[v], axis=-1)
        errs[v] = np.where(ok[v] & (use.sum(0) >= 2) & np.isfinite(e), e, np.nan)
    return errs


def subject_labels(views: dict, cams, scale256: float, match_px: float, offsets,
                   chosen=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """(C, Q, T, 2) subject label positions and (C, Q, T) labels, plus the track ids used per view
    (starting from ``chosen``, default :func:`seed_tracks`, and adding the tracks that agree with
    the other views)."""
    C = len(cams)
    Q = len(views["vertex_ids"])
    T = min(views[f"v{c}_label"].shape[1] for c in range(C))
    per = [_per_view(views, c, Q) for c in range(C)]
    if chosen is None:
        chosen = seed_tracks(views, cams, offsets)
    chosen = {c: list(v) for c, v in chosen.items()}

    def assemble(chosen):
        pts = np.full((C, Q, T, 2), np.nan)
        lab = np.zeros((C, Q, T), bool)
        for c in range(C):
            tr, lb = per[c]
            for p in sorted(chosen[c], key=lambda p: -lb[p].sum()):  # the longer track wins overlaps
                free = lb[p, :, :T] & ~lab[c]
                pts[c][free] = tr[p, :, :T][free]
                lab[c] |= free
        return _shift(pts, lab, offsets)

    for c in range(C):
        for p in range(per[c][1].shape[0]):
            if p in chosen[c] or per[c][1][p].sum() < 20:
                continue
            trial = {k: list(v) for k, v in chosen.items()}
            trial[c] = [p]
            pts, lab = assemble(trial)
            err = _reprojection_errors(cams, pts.reshape(C, -1, 2), lab.reshape(C, -1), hold=c)[c]
            if np.isfinite(err).sum() >= 20 and np.nanmedian(err) * scale256 < match_px:
                chosen[c].append(p)
    pts, lab = assemble(chosen)
    return pts, lab, chosen


def seed_tracks(views, cams, offsets, min_frames: int = 20) -> dict:
    """One track per view, the combination whose fitted hip centres agree best across views
    (smallest median reprojection error of their all-view triangulation)."""
    return seed_candidates(views, cams, offsets, 1, min_frames)[0]


def seed_candidates(views, cams, offsets, n: int, min_frames: int = 20) -> list[dict]:
    """The ``n`` track combinations (one track per view) whose fitted hip centres agree best across
    views, best first (see :func:`seed_tracks`). Agreement is the median error over every view's
    frames, a frame where the combination's track is missing counting as an infinite error (ties:
    the median over the frames it has), so a short piece of a split track that agrees well over a
    few frames does not win over the subject's whole track."""
    import itertools

    from anthrotap.mesh.landmarks import FIT_NAMES

    C = len(cams)
    hips = [FIT_NAMES.index("left_hip"), FIT_NAMES.index("right_hip")]
    T = min(views[f"v{c}_label"].shape[1] for c in range(C))
    centres, options = [], []
    for c in range(C):
        k = views[f"v{c}_keypoints"][:, :T]  # (P, T, K, 2)
        centre = k[:, :, hips].mean(2)  # (P, T, 2)
        centres.append(centre)
        options.append([p for p in range(len(k)) if np.isfinite(centre[p]).all(-1).sum() >= min_frames] or [0])
    ranked = []
    for combo in itertools.product(*options):
        pts = np.stack([centres[c][p] for c, p in enumerate(combo)])[:, None]  # (C, 1, T, 2)
        pts, ok = _shift(pts, np.isfinite(pts).all(-1), offsets)
        errs = _reprojection_errors(cams, pts.reshape(C, -1, 2), ok.reshape(C, -1))
        e = np.concatenate(list(errs.values()))  # (C * T,): NaN where the track is missing
        if np.isfinite(e).sum() >= min_frames:
            ranked.append((float(np.median(np.where(np.isnan(e), np.inf, e))), float(np.nanmedian(e)), combo))
    ranked.sort(key=lambda r: r[:2])
    combos = [combo for *_, combo in ranked[:n]] or [(0,) * C]
    return [{c: [int(p)] for c, p in enumerate(combo)} for combo in combos]


def _shift(pts, lab, offsets):
    """Move view c's frames by offsets[c] (view c's frame t + o is the time of frame t of view 0)."""
    out_p, out_l = np.full_like(pts, np.nan), np.zeros_like(lab)
    T = pts.shape[2]
    for c, o in enumerate(offsets):
        src = np.arange(T) + o
        ok = (src >= 0) & (src < T)
        out_p[c][:, ok] = pts[c][:, src[ok]]
        out_l[c][:, ok] = lab[c][:, src[ok]]
    return out_p, out_l


def find_offsets_joint(views, cams, seeds, search=8, stride=2):
    """Integer frame offsets of views 1..3 against view 0: a joint search over (-search..search)^3
    minimising the median all-view reprojection error of the seed tracks' fitted body keypoints
    (21 per frame; every ``stride``-th frame). Coordinate descent on labels found different local
    minima from run to run; the joint search on keypoints does not depend on the starting point."""
    import itertools

    C = len(cams)
    T = min(views[f"v{c}_label"].shape[1] for c in range(C))
    kp = np.stack([views[f"v{c}_keypoints"][seeds[c][0], :T].transpose(1, 0, 2) for c in range(C)])  # (C, K, T, 2)
    best, best_err, table = None, np.inf, {}
    for combo in itertools.product(range(-search, search + 1), repeat=C - 1):
        offsets = [0, *combo]
        pts, ok = _shift(kp, np.isfinite(kp).all(-1), offsets)
        pts, ok = pts[:, :, ::stride], ok[:, :, ::stride]
        errs = _reprojection_errors(cams, pts.reshape(C, -1, 2), ok.reshape(C, -1))
        e = float(np.nanmedian(np.concatenate(list(errs.values()))))
        table[tuple(combo)] = e
        if e < best_err:
            best, best_err = offsets, e
    return best, table


def score(cams, pts, lab, scale256) -> dict:
    """delta_x and delta_avg per held-out view and over all, at the 256-px scale."""
    C = len(cams)
    flat_p, flat_l = pts.reshape(C, -1, 2), lab.reshape(C, -1)
    rows, every = {}, []
    for v in range(C):
        e = _reprojection_errors(cams, flat_p, flat_l, hold=v)[v] * scale256
        e = e[np.isfinite(e)]
        every.append(e)
        rows[cams[v].name] = _deltas(e)
    rows["all"] = _deltas(np.concatenate(every))
    return rows


def _deltas(e):
    d = {f"delta{x}": float((e < x).mean()) if len(e) else float("nan") for x in THRESHOLDS}
    d["delta_avg"] = float(np.mean([d[f"delta{x}"] for x in THRESHOLDS]))
    d["labels_scored"] = int(len(e))
    d["median_px_256"] = float(np.median(e)) if len(e) else float("nan")
    return d


def referee_calibration(cams, pts, lab, scale256, sigmas=(0.0, 1.0, 2.0), seed=0) -> dict:
    """Scores of labels with known error: reprojections of the all-view triangulation plus
    Gaussian noise of sigma px per axis (256-px scale), on the same label set."""
    from anthrotap.multiview import triangulate

    C = len(cams)
    flat_p, flat_l = pts.reshape(C, -1, 2), lab.reshape(C, -1)
    X = triangulate(cams, flat_p, flat_l)
    exact = np.stack([cam.project(X) for cam in cams])
    rng = np.random.default_rng(seed)
    out = {}
    for s in sigmas:
        noisy = exact + rng.normal(0, s / scale256, exact.shape)
        out[f"sigma {s:g} px"] = score(cams, noisy.reshape(pts.shape), lab, scale256)["all"]
    return out


def mirrored_share(views, cams, chosen, offsets) -> dict:
    """Share of each view's subject frames whose fitted keypoints are left-right mirrored against
    the keypoints triangulated from the other views' fits."""
    from anthrotap.mesh.landmarks import FIT_NAMES

    C = len(cams)
    T = min(views[f"v{c}_label"].shape[1] for c in range(C))
    K = len(FIT_NAMES)
    kp = np.full((C, K, T, 2), np.nan)
    for c in range(C):
        for p in chosen[c]:
            k = views[f"v{c}_keypoints"][p, :T].transpose(1, 0, 2)  # (K, T, 2)
            free = np.isfinite(k).all(-1) & ~np.isfinite(kp[c]).all(-1)
            kp[c][free] = k[free]
    kp, ok = _shift(kp, np.isfinite(kp).all(-1), offsets)
    left = [FIT_NAMES.index(a) for a, _ in MIRROR]
    right = [FIT_NAMES.index(b) for _, b in MIRROR]
    out = {}
    for v in range(C):
        from anthrotap.multiview import triangulate

        use = ok.copy()
        use[v] = False
        X = triangulate(cams, kp.reshape(C, -1, 2), use.reshape(C, -1))
        rp = cams[v].project(X).reshape(K, T, 2)
        frames = [t for t in range(T) if ok[v, left + right, t].all() and np.isfinite(rp[left + right, t]).all()]
        mirrored = 0
        for t in frames:
            direct = np.linalg.norm(kp[v, left + right, t] - rp[left + right, t], axis=-1).mean()
            swapped = np.linalg.norm(kp[v, left + right, t] - rp[right + left, t], axis=-1).mean()
            mirrored += swapped < 0.5 * direct
        out[cams[v].name] = {"frames": len(frames), "mirrored": int(mirrored),
                             "share": float(mirrored / len(frames)) if frames else float("nan")}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--max-side", type=int, default=640)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--match-px", type=float, default=8.0, help="a track is the subject's below this (px at 256)")
    parser.add_argument("--annotate-only", type=Path, help="run step 1 and save the views here")
    parser.add_argument("--views", type=Path, help="score views saved by --annotate-only")
    parser.add_argument("--mesh-settings", type=json.loads, default={},
                        help='MeshRecoveryConfig fields as JSON, e.g. \'{"reid": {"enabled": false}}\'')
    parser.add_argument("--filter-settings", type=json.loads, default={}, help="FilterParams fields as JSON")
    parser.add_argument("--offsets", type=int, nargs=4, help="use these frame offsets instead of finding them "
                        "(a diagnostic: separates the labels' quality from the offset search)")
    parser.add_argument("--seed-starts", type=int, default=3, help="seed combinations the offset search starts from")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    if args.views:
        views = dict(np.load(args.views))
    else:
        views = annotate_views(args.max_side, args.frames, args.mesh_settings, args.filter_settings)
        if args.annotate_only:
            np.savez_compressed(args.annotate_only, **views)
            return
    from anthrotap.multiview import read_qualisys

    cams_full = read_qualisys(ensure_data() / "calibration" / "Calib.qca.txt")
    H = int(views["v0_size"][0])
    factor = H / cams_full[0].size_wh[1]  # decoded height / 1920
    cams = [cam.scaled(factor) for cam in cams_full]
    scale256 = 256.0 / max(int(v) for v in views["v0_size"])
    if args.offsets:
        offsets, table = list(args.offsets), {}
        seeds = seed_tracks(views, cams, offsets)
    else:
        # From each of the best few seed combinations before sync: offsets, the seeds again in sync,
        # the offsets again; the run whose offset search ends lowest wins. (From the best one alone, a
        # view's second track could win before sync and lock the search onto wrong offsets.)
        searched = {}  # seeds -> (offsets, table): starts that meet in the same seeds search once

        def search(seeds):
            k = tuple(seeds[c][0] for c in sorted(seeds))
            if k not in searched:
                searched[k] = find_offsets_joint(views, cams, seeds)
            return searched[k]

        runs = []
        for start in seed_candidates(views, cams, [0] * 4, args.seed_starts):
            seeds = seed_tracks(views, cams, search(start)[0])  # again, in sync
            offsets, table = search(seeds)
            runs.append((min(table.values()), offsets, table, seeds))
        _, offsets, table, seeds = min(runs, key=lambda r: r[0])
    pts, lab, chosen = subject_labels(views, cams, scale256, args.match_px, offsets, seeds)
    near = sorted(table.items(), key=lambda kv: kv[1])[:5]
    report = {
        "decoded_hw": views["v0_size"].tolist(), "frame_offsets": offsets,
        "offset_search_best5_median_px": {str([0, *k]): round(v, 3) for k, v in near},
        "subject_tracks": {cams[c].name: chosen[c] for c in range(4)},
        "tracks_per_view": {cams[c].name: int(views[f"v{c}_tracked"].shape[0]) for c in range(4)},
        "labels_per_view": {cams[c].name: int(views[f"v{c}_label"].sum()) for c in range(4)},
        "score": score(cams, pts, lab, scale256),
        "referee": referee_calibration(cams, pts, lab, scale256),
        "mirrored": mirrored_share(views, cams, chosen, offsets),
        "mesh_recovery_seconds": {cams[c].name: float(views[f"v{c}_seconds_mesh"]) for c in range(4)},
    }
    print(json.dumps(report, indent=1))
    s = report["score"]["all"]
    print(f"\ncross-view delta_avg {s['delta_avg']:.3f} over {s['labels_scored']} labels "
          f"(median {s['median_px_256']:.2f} px at 256); referee with 2 px/axis noise: "
          f"{report['referee']['sigma 2 px']['delta_avg']:.3f}, exact: {report['referee']['sigma 0 px']['delta_avg']:.3f}; "
          f"offsets {offsets}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
