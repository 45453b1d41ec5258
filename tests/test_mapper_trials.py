"""The incremental mapper is retried with other seeds until a model registers every image; the best run is kept."""

from pathlib import Path

import pycolmap
import pytest

from vmatcher_hloc.sfm import reconstruction


class FakeModel:
    def __init__(self, images: int, points: int, suspect: int = 0):
        self.registered, self.points, self.suspect = images, points, suspect

    def num_reg_images(self) -> int:
        return self.registered

    def num_points3D(self) -> int:
        return self.points

    def write(self, path) -> None:
        (Path(path) / "points.txt").write_text(str(self.points))


@pytest.fixture(autouse=True)
def fake_suspects(monkeypatch):
    monkeypatch.setattr(reconstruction, "suspect_images", lambda model: [f"s{k}.jpg" for k in range(model.suspect)])


@pytest.fixture
def database(tmp_path):
    path = tmp_path / "database.db"
    with pycolmap.Database.open(path) as db:
        camera_id = db.write_camera(pycolmap.Camera(model="SIMPLE_PINHOLE", width=10, height=10, params=[10, 5, 5]))
        for k in range(5):
            db.write_image(pycolmap.Image(name=f"{k}.jpg", camera_id=camera_id))
    return path


def fake_runs(monkeypatch, results):
    seeds = []

    def run_mapper(database_path, image_dir, models_path, mapper, options, verbose, repair_cameras=True):
        seeds.append(None if options is None or isinstance(options, dict) else options.random_seed)
        models = results[len(seeds) - 1]
        Path(models_path).mkdir(parents=True, exist_ok=True)
        for old in Path(models_path).iterdir():
            for f in old.iterdir():
                f.unlink()
            old.rmdir()
        for i, m in models.items():
            (Path(models_path) / str(i)).mkdir()
            m.write(Path(models_path) / str(i))
        return models

    monkeypatch.setattr(reconstruction, "run_mapper", run_mapper)
    return seeds


def test_retries_until_every_image_registers_and_keeps_the_best(monkeypatch, database, tmp_path):
    runs = [{0: FakeModel(2, 56)}, {0: FakeModel(4, 900), 1: FakeModel(2, 10)}, {0: FakeModel(3, 2000)},
            {0: FakeModel(2, 60)}]
    seeds = fake_runs(monkeypatch, runs)
    models = reconstruction.map_with_trials(database, tmp_path, tmp_path / "models", trials=4)
    assert seeds == [0, 1, 2, 3]  # no run registered all 5 images: every seed tried
    assert models is runs[1]  # most registered images wins over most points
    assert (tmp_path / "models/0/points.txt").read_text() == "900"  # the kept run's models are on disk
    assert (tmp_path / "models/1/points.txt").read_text() == "10"


def test_stops_at_a_complete_model_and_respects_a_user_seed(monkeypatch, database, tmp_path):
    seeds = fake_runs(monkeypatch, [{0: FakeModel(2, 56)}, {0: FakeModel(5, 700)}, {0: FakeModel(5, 900)}])
    models = reconstruction.map_with_trials(database, tmp_path, tmp_path / "models", trials=4)
    assert seeds == [0, 1] and models[0].points == 700
    seeds = fake_runs(monkeypatch, [{0: FakeModel(2, 56)}])
    reconstruction.map_with_trials(database, tmp_path, tmp_path / "models", options={"random_seed": 7}, trials=4)
    assert seeds == [None]  # the user's options, one run
    seeds = fake_runs(monkeypatch, [{0: FakeModel(2, 56)}])
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = 7
    reconstruction.map_with_trials(database, tmp_path, tmp_path / "models", options=options, trials=4)
    assert seeds == [7]  # a seed set in a pipeline options object is the user's too: kept, one run
    seeds = fake_runs(monkeypatch, [{0: FakeModel(2, 56)}])
    reconstruction.map_with_trials(database, tmp_path, tmp_path / "models", trials=1)
    assert len(seeds) == 1


def test_a_run_with_suspect_images_is_not_complete(monkeypatch, database, tmp_path):
    runs = [{0: FakeModel(5, 2300, suspect=1)}, {0: FakeModel(5, 630, suspect=5)}, {0: FakeModel(5, 2100)},
            {0: FakeModel(5, 2500)}]
    seeds = fake_runs(monkeypatch, runs)
    models = reconstruction.map_with_trials(database, tmp_path, tmp_path / "models", trials=4)
    assert seeds == [0, 1, 2]  # the first two register all 5 images, but not soundly: tried again
    assert models is runs[2]
    seeds = fake_runs(monkeypatch, [{0: FakeModel(5, 2300, suspect=1)}, {0: FakeModel(5, 2600, suspect=2)}])
    models = reconstruction.map_with_trials(database, tmp_path, tmp_path / "models", trials=2)
    assert seeds == [0, 1] and models[0].points == 2300  # 4 sound images beat 3, whatever the points
