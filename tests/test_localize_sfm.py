"""localize_sfm (hloc semantics, honest counts, bad input) and ``vmatcher-hloc localize``, with the oracle matcher.

One small synthetic scene (6 database views, 3 query views and a "sky" query that sees nothing, 320 x 240) is
built once: oracle matches of the database pairs are triangulated with the known poses (hloc's SfM stage), the
query pairs are matched with the database keypoints fixed (hloc's localization stage), then localized.
"""

from __future__ import annotations

import json
import logging
import pickle
import shutil
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from tests.oracle import OracleDense, oracle_conf, oracle_geometry_from_scene, pose_error
from vmatcher_hloc.images import load_and_preprocess, to_original
from vmatcher_hloc.localization import localize_sfm, read_poses
from vmatcher_hloc.localization.localize_sfm import LocalizationError
from vmatcher_hloc.matching import main as match_dense
from vmatcher_hloc.pairs import pairs_from_exhaustive, write_pairs
from vmatcher_hloc.sfm import triangulation
from vmatcher_hloc.synthetic import View, look_at, make_scene

SIZE = (320, 240)
MAX_CENTRE_ERROR = 0.05  # m
MAX_ROTATION_ERROR = 0.5  # deg


@dataclass
class Setup:
    root: Path
    images: Path
    db_names: list[str]
    queries: list[View]  # the three localizable queries
    sky: str  # a query that sees only the sky (no matches)
    geometry: Path
    model: Path
    features: Path
    loc_pairs: Path
    loc_matches: Path
    query_list: Path
    scene: object
    files: object


def _query_views(scene) -> list[View]:
    K = scene.views[0].K
    views = []
    for k in range(3):
        c = 0.5 * (scene.views[k].center + scene.views[k + 2].center) + np.array([0.1, 0.3, -0.1])
        views.append(look_at(c, (0.2, 0.6, 0.7), K, *SIZE, name=f"query/q_{k}.jpg"))
    return views


def _query_line(view: View) -> str:
    K = view.K
    return f"{view.name} PINHOLE {view.width} {view.height} {K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}"


@pytest.fixture(scope="module")
def setup(tmp_path_factory) -> Setup:
    root = tmp_path_factory.mktemp("localize")
    scene = make_scene(num_views=6, image_size=SIZE, seed=0, supersample=1, name_format="db/{:03d}.jpg")
    files = scene.write(root, write_model=False)
    queries = _query_views(scene)
    c = scene.views[0].center
    sky = look_at(c, c + np.array([0.0, 0.3, 10.0]), scene.views[0].K, *SIZE, name="query/sky.jpg")
    scene_q = scene.with_views([*queries, sky])
    files_q = scene_q.write(root, write_model=False)
    assert float(scene_q.depth_map(3).max()) == 0.0  # the sky query sees no surface
    geometry = oracle_geometry_from_scene(scene, files, root / "oracle.npz", extra=[(scene_q, files_q)])
    conf = oracle_conf(geometry)

    db_pairs = root / "pairs-db.txt"
    pairs_from_exhaustive(db_pairs, image_list=files.image_names)
    features, db_matches = match_dense(conf, db_pairs, files.images, root, max_kps=8192)
    reference = scene.to_reconstruction(num_points=20, image_names=files.image_names)
    rec = triangulation.main(root / "sfm", reference, files.images, db_pairs, features, db_matches)
    assert rec.num_points3D() > 1000

    loc_pairs = root / "pairs-loc.txt"
    write_pairs([(q, d) for q in files_q.image_names for d in files.image_names], loc_pairs)
    loc_matches = root / "matches-loc.h5"
    match_dense(conf, loc_pairs, files.images, root, features=features, matches=loc_matches, max_kps=None)
    query_list = root / "queries_with_intrinsics.txt"
    query_list.write_text("\n".join(_query_line(v) for v in [*queries, sky]))
    return Setup(root, files.images, files.image_names, queries, sky.name, geometry, root / "sfm", features,
                 loc_pairs, loc_matches, query_list, scene, files)


def pose_errors(pose: pycolmap.Rigid3d, view: View) -> tuple[float, float]:
    """(camera centre error in metres, rotation error in degrees) of ``pose`` (cam_from_world) against ``view``."""
    return pose_error(pose, pycolmap.Rigid3d(pycolmap.Rotation3d(view.R), view.t))


# ------------------------------------------------------------------------------------------------ oracle

def test_oracle_matches_reproject_exactly(setup, tmp_path):
    """Both at the original size and resized (non-integer scale), every oracle match lands on the true projection."""
    scene, files = setup.scene, setup.files
    for resize_max, step in ((None, 4), (200, 3)):
        oracle = OracleDense({"geometry": str(setup.geometry), "step": step})
        p0 = load_and_preprocess(files.image_paths[1], resize_max)
        p1 = load_and_preprocess(files.image_paths[2], resize_max)
        pred = oracle({"image0": p0.tensor[None], "image1": p1.tensor[None]})
        assert pred["keypoints0"].shape[1] == 2 and pred["keypoints0"].dtype == pred["scores"].dtype
        n_grid = len(np.arange(step // 2, p0.tensor.shape[-1], step)) * len(np.arange(step // 2, p0.tensor.shape[-2],
                                                                                        step))
        assert 0.4 * n_grid < len(pred["scores"]) < n_grid
        assert np.all(pred["scores"].numpy() == 1.0)
        uv0 = to_original(pred["keypoints0"], p0.scale).numpy().astype(np.float64) + 0.5  # COLMAP pixels
        uv1 = to_original(pred["keypoints1"], p1.scale).numpy().astype(np.float64) + 0.5
        X, valid = scene.lift(1, uv0)
        visible, uv1_true = scene.visible(2, X)
        assert valid.all() and visible.all()
        assert np.abs(uv1 - uv1_true).max() < 0.05


def test_oracle_noise_and_outliers_are_seeded(setup):
    files = setup.files
    p0, p1 = (load_and_preprocess(files.image_paths[i]).tensor[None] for i in (0, 1))
    exact = OracleDense({"geometry": str(setup.geometry)})({"image0": p0, "image1": p1})
    conf = {"geometry": str(setup.geometry), "noise_px": 0.5, "outlier_fraction": 0.2, "seed": 3}
    a = OracleDense(conf)({"image0": p0, "image1": p1})
    b = OracleDense(conf)({"image0": p0, "image1": p1})
    assert np.array_equal(a["keypoints1"].numpy(), b["keypoints1"].numpy())
    d = np.linalg.norm((a["keypoints1"] - exact["keypoints1"]).numpy(), axis=1)
    outliers = d > 5.0
    assert 0.1 < outliers.mean() < 0.3
    assert 0.3 < np.median(d[~outliers]) < 1.2  # |N(0, 0.5)| on both sides: ~0.59 px


# ------------------------------------------------------------------------------------------------ localize_sfm

@pytest.mark.parametrize("estimator", ["pycolmap", "poselib"])
def test_every_query_localized_accurately(setup, tmp_path, estimator):
    results = tmp_path / f"results_{estimator}.txt"
    queries = setup.root / "three_queries.txt"
    queries.write_text("\n".join(_query_line(v) for v in setup.queries))
    summary = localize_sfm.main(setup.model, queries, setup.loc_pairs, setup.features, setup.loc_matches, results,
                                estimator=estimator, progress=False)
    assert (summary["localized"], summary["fallback"], summary["failed"], summary["skipped"]) == (3, 0, 0, 0)
    poses = read_poses(results)
    assert list(poses) == [Path(v.name).name for v in setup.queries]  # basenames, query order
    for view in setup.queries:
        centre, angle = pose_errors(poses[Path(view.name).name], view)
        assert centre < MAX_CENTRE_ERROR and angle < MAX_ROTATION_ERROR, (view.name, centre, angle)
        entry = summary["queries"][view.name]
        assert entry["status"] == "localized" and entry["num_inliers"] > 100
        assert entry["num_matches"] >= entry["num_inliers"] and entry["seconds"] >= 0
    assert summary["estimator"] == estimator and summary["ransac_thresh"] == 12.0
    on_disk = json.loads(Path(f"{results}_summary.json").read_text())
    assert on_disk["localized"] == 3 and on_disk["queries"].keys() == summary["queries"].keys()


def test_hloc_script_api(setup):
    """hloc's demo notebook, verbatim but for the import: QueryLocalizer + pose_from_cluster on one query."""
    from vmatcher_hloc.localization.localize_sfm import QueryLocalizer, pose_from_cluster
    from vmatcher_hloc.pairs import parse_retrieval

    model = pycolmap.Reconstruction(setup.model)
    view = setup.queries[0]
    camera = pycolmap.Camera(model="PINHOLE", width=view.width, height=view.height,
                             params=[view.K[0, 0], view.K[1, 1], view.K[0, 2], view.K[1, 2]])
    ref_ids = [model.find_image_with_name(n).image_id for n in parse_retrieval(setup.loc_pairs)[view.name]]
    conf = {"estimation": {"ransac": {"max_error": 12}}, "refinement": {"refine_focal_length": True,
                                                                        "refine_extra_params": True}}
    localizer = QueryLocalizer(model, conf)
    ret, log = pose_from_cluster(localizer, view.name, camera, ref_ids, setup.features, setup.loc_matches)
    centre, angle = pose_errors(ret["cam_from_world"], view)
    assert centre < MAX_CENTRE_ERROR and angle < MAX_ROTATION_ERROR
    assert ret["num_inliers"] > 100 and log["db"] == ref_ids and len(log["points3D_ids"]) >= ret["num_inliers"]
    assert camera.params[0] == view.K[0, 0]  # the caller's camera is untouched; the refined one is in ret
    assert ret["camera"].params[0] != camera.params[0]


def test_deterministic_and_results_format(setup, tmp_path):
    texts = []
    for i in range(2):
        results = tmp_path / f"run{i}.txt"
        localize_sfm.main(setup.model, setup.query_list, setup.loc_pairs, setup.features, setup.loc_matches,
                          results, progress=False)
        texts.append(results.read_text())
    assert texts[0] == texts[1]
    lines = texts[0].splitlines()
    assert texts[0].endswith("\n") and len(lines) == 4  # 3 localized + the sky query's fallback
    for line in lines:
        parts = line.split(" ")
        assert len(parts) == 8 and "/" not in parts[0]
        q = np.array(parts[1:5], float)
        assert abs(np.linalg.norm(q) - 1) < 1e-9
    with open(tmp_path / "run0.txt_logs.pkl", "rb") as fd:
        logs = pickle.load(fd)
    assert set(logs) == {"features", "matches", "retrieval", "loc"}
    log = logs["loc"][setup.queries[0].name]
    assert set(log) == {"db", "PnP_ret", "keypoints_query", "points3D_ids", "points3D_xyz", "num_matches",
                        "keypoint_index_to_db", "covisibility_clustering"}
    assert log["PnP_ret"]["num_inliers"] == int(log["PnP_ret"]["inlier_mask"].sum())
    assert len(log["keypoints_query"]) == len(log["points3D_ids"]) == len(log["PnP_ret"]["inlier_mask"])
    poses = read_poses(tmp_path / "run0.txt")
    pose = poses[Path(setup.queries[0].name).name]
    assert np.allclose(pose.matrix(), log["PnP_ret"]["cam_from_world"].matrix())


def test_fallback_is_counted_as_failure(setup, tmp_path, caplog):
    results = tmp_path / "results.txt"
    with caplog.at_level(logging.INFO, logger="vmatcher_hloc.localization"):
        summary = localize_sfm.main(setup.model, setup.query_list, setup.loc_pairs, setup.features,
                                    setup.loc_matches, results, progress=False)
    assert (summary["localized"], summary["fallback"], summary["num_poses_written"]) == (3, 1, 4)
    entry = summary["queries"][setup.sky]
    assert entry["status"] == "fallback" and entry["num_inliers"] == 0 and "db/000.jpg" in entry["reason"]
    assert "Localized 3 / 4 images." in caplog.text
    assert any(setup.sky in r.getMessage() and "fallback" in r.getMessage() for r in caplog.records)
    # the fallback pose is the top retrieved database image's (hloc)
    top = pycolmap.Reconstruction(str(setup.model)).find_image_with_name("db/000.jpg")
    assert np.allclose(read_poses(results)["sky.jpg"].matrix(), top.cam_from_world().matrix())


def test_covisibility_clustering(setup, tmp_path):
    results = tmp_path / "results.txt"
    summary = localize_sfm.main(setup.model, setup.query_list, setup.loc_pairs, setup.features, setup.loc_matches,
                                results, covisibility_clustering=True, progress=False)
    # no fallback with clustering: the sky query fails without a pose
    assert (summary["localized"], summary["fallback"], summary["failed"]) == (3, 0, 1)
    poses = read_poses(results)
    assert "sky.jpg" not in poses
    for view in setup.queries:
        centre, angle = pose_errors(poses[Path(view.name).name], view)
        assert centre < MAX_CENTRE_ERROR and angle < MAX_ROTATION_ERROR
    with open(f"{results}_logs.pkl", "rb") as fd:
        log = pickle.load(fd)["loc"][setup.queries[1].name]
    assert set(log) == {"db", "best_cluster", "log_clusters", "covisibility_clustering"}
    assert log["best_cluster"] == 0 and len(log["log_clusters"]) == 1  # all database images are covisible
    assert sorted(log["log_clusters"][0]["db"]) == sorted(log["db"])


def _hloc_clustering(frame_ids, reconstruction):
    """hloc's ``do_covisibility_clustering``, verbatim (the reference)."""
    clusters, visited = [], set()
    for frame_id in frame_ids:
        if frame_id in visited:
            continue
        clusters.append([])
        queue = {frame_id}
        while len(queue):
            exploration_frame = queue.pop()
            if exploration_frame in visited:
                continue
            visited.add(exploration_frame)
            clusters[-1].append(exploration_frame)
            observed = reconstruction.images[exploration_frame].points2D
            connected_frames = {obs.image_id for p2D in observed if p2D.has_point3D()
                                for obs in reconstruction.points3D[p2D.point3D_id].track.elements}
            connected_frames &= set(frame_ids)
            connected_frames -= visited
            queue |= connected_frames
    return sorted(clusters, key=len, reverse=True)


def test_clusters_match_hloc(setup):
    from vmatcher_hloc.localization.localize_sfm import do_covisibility_clustering

    rec = pycolmap.Reconstruction(str(setup.model))
    ids = sorted(rec.images)
    # drop the points seen by both image 1 and the others but one, so that the images split into components
    keep = {ids[0], ids[1]}
    for point_id in list(rec.points3D):
        seen = {e.image_id for e in rec.points3D[point_id].track.elements}
        if (seen & keep) and (seen - keep):
            rec.delete_point3D(point_id)
    for subset in (ids, ids[::-1], ids[1:4], [ids[0], ids[3], ids[5]]):
        ours = do_covisibility_clustering(subset, rec)
        assert ours == _hloc_clustering(subset, rec)
        assert sorted(map(sorted, ours)) == sorted(map(sorted, _hloc_clustering(subset, rec)))
    clusters = do_covisibility_clustering(ids, rec)
    assert len(clusters) >= 2 and sorted(ids[2:]) in map(sorted, clusters)
    assert all(set(c) <= keep or not set(c) & keep for c in clusters)


def test_zero_point_model_is_an_error(setup, tmp_path):
    rec = pycolmap.Reconstruction(str(setup.model))
    for point_id in list(rec.points3D):
        rec.delete_point3D(point_id)
    results = tmp_path / "results.txt"
    with pytest.raises(LocalizationError, match="no 3-D points"):
        localize_sfm.main(rec, setup.query_list, setup.loc_pairs, setup.features, setup.loc_matches, results)
    assert not results.exists()


def test_bad_inputs_are_named_and_counted(setup, tmp_path, caplog):
    q0, q1, q2 = (v.name for v in setup.queries)
    matches = tmp_path / "matches.h5"
    shutil.copy(setup.loc_matches, matches)
    with h5py.File(matches, "a") as fd:  # (q1, db/005.jpg) goes missing from the matches file
        del fd["query-q_1.jpg/db-005.jpg"]
    retrieval = tmp_path / "retrieval.txt"
    lines = [f"{q0} db/000.jpg", f"{q0} db/nowhere.jpg", f"{q0} db/001.jpg", f"{q0} db/002.jpg"]
    lines += [f"{q1} {d}" for d in setup.db_names]
    lines += ["query/unmatched.jpg db/000.jpg", "query/only_unknown.jpg db/nowhere.jpg", f"{setup.sky} db/000.jpg"]
    retrieval.write_text("\n".join(lines))  # q2 has no retrieval pairs
    queries = tmp_path / "queries.txt"
    queries.write_text("\n".join([_query_line(v) for v in setup.queries]
                                 + ["query/unmatched.jpg PINHOLE 320 240 288 288 160 120",
                                    "query/only_unknown.jpg PINHOLE 320 240 288 288 160 120",
                                    f"{setup.sky} PINHOLE 320 240 288 288 160 120"]))
    results = tmp_path / "results.txt"
    with caplog.at_level(logging.WARNING, logger="vmatcher_hloc.localization"):
        summary = localize_sfm.main(setup.model, queries, retrieval, setup.features, matches, results,
                                    progress=False)
    status = {q: e["status"] for q, e in summary["queries"].items()}
    assert status == {q0: "localized", q1: "localized", q2: "skipped", "query/unmatched.jpg": "skipped",
                      "query/only_unknown.jpg": "skipped", setup.sky: "fallback"}
    assert (summary["num_queries"], summary["localized"], summary["fallback"], summary["failed"],
            summary["skipped"]) == (6, 2, 1, 0, 3)
    assert summary["missing_pairs"] == [[q1, "db/005.jpg"]]
    assert summary["missing_from_model"] == [[q0, "db/nowhere.jpg"], ["query/only_unknown.jpg", "db/nowhere.jpg"]]
    assert summary["queries"][q0]["num_db"] == 3 and summary["queries"][q1]["num_db"] == 6
    assert "retrieval" in summary["queries"][q2]["reason"]
    assert "features" in summary["queries"]["query/unmatched.jpg"]["reason"]
    messages = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    for needle in (q2, "query/unmatched.jpg", "db/nowhere.jpg", f"({q1}, db/005.jpg)", setup.sky):
        assert any(needle in m for m in messages), needle
    for view in setup.queries[:2]:  # the other queries went on, and are still accurate
        centre, angle = pose_errors(read_poses(results)[Path(view.name).name], view)
        assert centre < MAX_CENTRE_ERROR and angle < MAX_ROTATION_ERROR


def test_config_passes_through_to_the_estimator(setup, tmp_path, caplog):
    queries = tmp_path / "q.txt"
    queries.write_text(_query_line(setup.queries[0]))
    base = localize_sfm.main(setup.model, queries, setup.loc_pairs, setup.features, setup.loc_matches,
                             tmp_path / "a.txt", progress=False)
    tight = localize_sfm.main(setup.model, queries, setup.loc_pairs, setup.features, setup.loc_matches,
                              tmp_path / "b.txt", config={"estimation": {"ransac": {"max_error": 0.3}}},
                              progress=False)
    name = setup.queries[0].name
    assert tight["ransac_thresh"] == 0.3
    assert 0 < tight["queries"][name]["num_inliers"] < base["queries"][name]["num_inliers"]
    # a query's own options merge key by key: its "estimation" keeps the run's RANSAC threshold
    merged = localize_sfm.main(setup.model, queries, setup.loc_pairs, setup.features, setup.loc_matches,
                               tmp_path / "e.txt", config={"estimation": {"ransac": {"max_error": 0.3}}},
                               query_configs={name: {"estimation": {"estimate_focal_length": False}}}, progress=False)
    assert merged["queries"][name]["num_inliers"] == tight["queries"][name]["num_inliers"]
    # hloc's shallow merge: an "estimation" key replaces ransac_thresh entirely (and says so)
    with caplog.at_level(logging.WARNING, logger="vmatcher_hloc.localization"):
        replaced = localize_sfm.main(setup.model, queries, setup.loc_pairs, setup.features, setup.loc_matches,
                                     tmp_path / "c.txt", ransac_thresh=0.3,
                                     config={"estimation": {"estimate_focal_length": False}}, progress=False)
    assert replaced["ransac_thresh"] == 12.0 and "shallow merge" in caplog.text
    with pytest.raises(ValueError, match="unknown option"):
        localize_sfm.main(setup.model, queries, setup.loc_pairs, setup.features, setup.loc_matches,
                          tmp_path / "d.txt", config={"refinement": {"no_such_option": 1}}, progress=False)


# ---------------------------------------------------------------------------------------------- vmatcher-hloc localize

def _map_to_gt(rec: pycolmap.Reconstruction, setup: Setup) -> dict:
    """Similarity from the map's frame (images named by basename) to the scene's metres."""
    from vmatcher_hloc.sfm.alignment import align_and_compare

    gt = setup.scene.to_reconstruction(num_points=20, image_names=[Path(n).name for n in setup.db_names])
    return align_and_compare(rec, gt)


def _errors_in_gt(pose: pycolmap.Rigid3d, sim: dict, view: View) -> tuple[float, float]:
    sim = sim["gt_from_rec"]
    s, Rg, tg = sim["scale"], np.asarray(sim["rotation"]), np.asarray(sim["translation"])
    R, t = pose.rotation.matrix(), np.asarray(pose.translation)
    centre = s * Rg @ (-R.T @ t) + tg
    R_gt = R @ Rg.T
    angle = np.degrees(np.arccos(np.clip((np.trace(R_gt @ view.R.T) - 1) / 2, -1.0, 1.0)))
    return float(np.linalg.norm(centre - view.center)), float(angle)


def test_cli_localize_end_to_end(setup, tmp_path, capsys, caplog):
    """map (oracle conf) -> ``vmatcher-hloc localize`` with a photo folder outside the map's images (focal
    estimated) and with a query list (known intrinsics); poses checked in metres after aligning the map."""
    from vmatcher_hloc.cli import main as cli
    from vmatcher_hloc.sfm.mapping import map_images

    map_images_dir = tmp_path / "place"
    shutil.copytree(setup.images / "db", map_images_dir)
    summary = map_images(map_images_dir, tmp_path / "map", conf=oracle_conf(setup.geometry),
                         camera_model="PINHOLE", camera_params="288,288,160,120")
    assert summary["num_reg_images"] == 6
    rec = pycolmap.Reconstruction(str(tmp_path / "map" / "sfm"))
    sim = _map_to_gt(rec, setup)
    features_before = Path(summary["features"]).read_bytes()

    # 1. a folder of photos outside the map's image folder, no EXIF: focal estimated and refined
    code = cli(["localize", "--model", str(tmp_path / "map" / "sfm"), "--images", str(map_images_dir),
                "--queries", str(setup.images / "query"), "--outputs", str(tmp_path / "loc"),
                "--pairs", "exhaustive"])
    out = capsys.readouterr().out
    assert code == 0 and "localized 3 / 4 queries (1 fallback poses" in out
    loc = json.loads((tmp_path / "loc" / "summary.json").read_text())
    poses = read_poses(tmp_path / "loc" / "results.txt")
    for view in setup.queries:
        entry = loc["queries"][f"query/{Path(view.name).name}"]
        assert entry["status"] == "localized" and entry["num_pairs"] == 6 and entry["seconds"] > 0
        assert abs(entry["camera"]["params"][0] - 288.0) < 0.02 * 288.0  # estimated from a 384 px guess
        centre, angle = _errors_in_gt(poses[Path(view.name).name], sim, view)
        assert centre < MAX_CENTRE_ERROR and angle < MAX_ROTATION_ERROR, (view.name, centre, angle)
    assert loc["queries"]["query/sky.jpg"]["status"] == "fallback"
    assert Path(summary["features"]).read_bytes() == features_before  # the map's keypoints stay as they were
    matches_file = Path(loc["matches"])
    again = ["localize", "--model", str(tmp_path / "map" / "sfm"), "--images", str(map_images_dir),
             "--queries", str(setup.images / "query"), "--outputs", str(tmp_path / "loc"), "--pairs", "exhaustive"]
    inode = matches_file.stat().st_ino
    assert cli(again) == 0 and matches_file.stat().st_ino == inode  # nothing changed: the matches are reused
    features_file = Path(summary["features"])  # a new map (here: its features file rewritten) -> matched again
    features_file.rename(features_file.with_suffix(".old"))
    features_file.write_bytes(features_file.with_suffix(".old").read_bytes())
    with caplog.at_level(logging.WARNING, logger="vmatcher_hloc.localization"):
        assert cli(again) == 0
    assert "Matching every query again" in caplog.text and "input changed" in caplog.text
    assert matches_file.stat().st_ino != inode
    capsys.readouterr()

    # 2. a query list with intrinsics, names relative to the map's image folder, poselib
    shutil.copytree(setup.images / "query", map_images_dir / "new")
    queries = tmp_path / "queries.txt"
    queries.write_text("\n".join(_query_line(v).replace("query/", "new/") for v in setup.queries))
    code = cli(["localize", "--model", str(tmp_path / "map" / "sfm"), "--images", str(map_images_dir),
                "--queries", str(queries), "--outputs", str(tmp_path / "loc2"), "--estimator", "poselib"])
    out = capsys.readouterr().out
    assert code == 0 and "localized 3 / 3 queries (0 fallback poses" in out
    poses = read_poses(tmp_path / "loc2" / "results.txt")
    for view in setup.queries:
        centre, angle = _errors_in_gt(poses[Path(view.name).name], sim, view)
        assert centre < MAX_CENTRE_ERROR and angle < MAX_ROTATION_ERROR, (view.name, centre, angle)

    # 3. a retrieval file: a query without pairs is skipped, a name outside the map dropped, both reported
    retrieval = tmp_path / "retrieval.txt"
    retrieval.write_text("new/q_0.jpg 000.jpg\nnew/q_0.jpg nowhere.jpg\nnew/q_0.jpg 002.jpg\nnew/q_1.jpg 003.jpg\n"
                         "new/q_1.jpg 004.jpg")
    code = cli(["localize", "--model", str(tmp_path / "map" / "sfm"), "--images", str(map_images_dir),
                "--queries", str(queries), "--outputs", str(tmp_path / "loc3"), "--retrieval", str(retrieval)])
    out = capsys.readouterr().out
    assert code == 0 and "localized 2 / 3 queries (0 fallback poses, 0 failed, 1 skipped)" in out
    loc = json.loads((tmp_path / "loc3" / "summary.json").read_text())
    assert [e["num_pairs"] for e in loc["queries"].values()] == [2, 2, 0]
    assert (tmp_path / "loc3" / "pairs-query-retrieval.txt").read_text().split("\n") == [
        "new/q_0.jpg 000.jpg", "new/q_0.jpg 002.jpg", "new/q_1.jpg 003.jpg", "new/q_1.jpg 004.jpg"]


def test_cli_localize_reports_bad_map(setup, tmp_path, capsys):
    from vmatcher_hloc.cli import main as cli

    sfm = tmp_path / "sfm"
    shutil.copytree(setup.model, sfm, ignore=shutil.ignore_patterns("*.db"))
    code = cli(["localize", "--model", str(sfm), "--images", str(setup.images), "--queries", str(setup.query_list),
                "--outputs", str(tmp_path / "out")])
    assert code == 2 and "summary.json" in capsys.readouterr().err  # no record of the map's features file
    code = cli(["localize", "--model", str(sfm), "--images", str(setup.images), "--queries", str(setup.query_list),
                "--outputs", str(tmp_path / "out"), "--features", str(tmp_path / "nowhere.h5")])
    assert code == 2 and "nowhere.h5" in capsys.readouterr().err
