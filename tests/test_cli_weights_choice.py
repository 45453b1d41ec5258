"""``vmatcher-hloc match --conf vmatcher_aachen``: the official weights by default (one-line error offline,
the cached file when there is one), the shipped T with ``--weights shipped``."""

from __future__ import annotations

import shutil

import h5py
import pytest
import torch

from tests.helpers import FIXTURES
from tests.test_matching_fakes import make_scene, write_pairs_file
from vmatcher_hloc import cli, weights
from vmatcher_hloc.matching import dense


@pytest.fixture()
def small_job(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setattr(torch.hub, "_hub_dir", None)
    monkeypatch.setenv(weights.GDRIVE_URL_ENV, "http://127.0.0.1:9")  # nothing listens: offline
    names = ["a.png", "b.png"]
    images = make_scene(tmp_path / "images", names, size=(96, 72))
    pairs = write_pairs_file(tmp_path / "pairs.txt", [tuple(names)])
    return ["match", "--images", str(images), "--pairs", str(pairs), "--export", str(tmp_path / "out"),
            "--conf", "vmatcher_aachen", "--device", "cpu", "--precision", "fp32"]


def loaded_weights(monkeypatch) -> list[str]:
    seen = []
    real = dense.VMatcherDense.__init__

    def spy(self, conf):
        real(self, conf)
        seen.append(self.matcher.weights)
    monkeypatch.setattr(dense.VMatcherDense, "__init__", spy)
    return seen


def test_offline_without_a_cached_file_is_one_line_naming_the_cache_and_the_shipped_alternative(small_job, capsys):
    assert cli.main(small_job) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert str(weights.official_path("B")) in err and "weights='shipped'" in err


def test_a_cached_official_file_is_used(small_job, monkeypatch):
    cached = weights.official_path("T")
    cached.parent.mkdir(parents=True)
    shutil.copy(FIXTURES / "parity_T" / "vmatcher_T_random.ckpt", cached)  # official Lightning format
    seen = loaded_weights(monkeypatch)
    assert cli.main(small_job + ["--variant", "T"]) == 0
    assert seen == [str(cached)]


@pytest.mark.slow
def test_weights_shipped_runs_the_shipped_T(small_job, monkeypatch, tmp_path):
    seen = loaded_weights(monkeypatch)
    assert cli.main(small_job + ["--variant", "T", "--weights", "shipped"]) == 0
    assert seen == [str(weights.shipped_weights("T"))]
    with h5py.File(tmp_path / "out" / "matches-vmatcher_aachen_pairs.h5", "r") as fd:
        assert "matches0" in fd["a.png"]["b.png"]
