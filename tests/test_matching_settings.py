"""A matches file records the dense settings of its pairs; a rerun with other settings refuses to reuse them."""

import h5py
import pytest

from tests.helpers import h5_content
from tests.test_matching_fakes import FakeDense, fake_conf, make_scene, write_pairs_file
from vmatcher_hloc.matching import core, main

NAMES = [f"{i:02d}.png" for i in range(4)]


@pytest.fixture
def scene(tmp_path):
    images = make_scene(tmp_path / "images", NAMES, size=(64, 48))
    pairs = write_pairs_file(tmp_path / "pairs.txt", [(a, b) for i, a in enumerate(NAMES) for b in NAMES[i + 1:]])
    return tmp_path, images, pairs


def test_other_weights_are_refused_naming_the_file_and_setting(scene) -> None:
    tmp, images, pairs = scene
    feats, matches = main(fake_conf(resize_max=64, n=200), pairs, images, tmp / "out")
    with h5py.File(matches, "r") as fd:
        assert "'n': 200" in fd.attrs[core.SETTINGS_ATTR].replace('"', "'")
    before = h5_content(matches), h5_content(feats)
    with pytest.raises(core.StaleMatchesError, match=r"matches-.*\.h5.*model\.n: 200 -> 300"):
        main(fake_conf(resize_max=64, n=300), pairs, images, tmp / "out")
    assert (h5_content(matches), h5_content(feats)) == before  # nothing written is lost
    with pytest.raises(core.StaleMatchesError, match=r"preprocessing\.resize_max: 64 -> 48"):
        main(fake_conf(resize_max=48, n=200), pairs, images, tmp / "out")


def test_same_settings_resume_and_overwrite_rematches(scene) -> None:
    tmp, images, pairs = scene
    FakeDense.calls = 0
    main(fake_conf(resize_max=64, n=200), pairs, images, tmp / "out")
    assert FakeDense.calls == 6
    main(fake_conf(resize_max=64, n=200), pairs, images, tmp / "out")  # everything reused
    assert FakeDense.calls == 6
    _, matches = main(fake_conf(resize_max=64, n=300), pairs, images, tmp / "out", overwrite=True)
    assert FakeDense.calls == 12
    with h5py.File(matches, "r") as fd:
        assert "300" in fd.attrs[core.SETTINGS_ATTR]


def test_files_without_the_record_stay_reusable(scene) -> None:
    """hloc's own files (and this package's before the record) carry no settings: reused as hloc does."""
    tmp, images, pairs = scene
    _, matches = main(fake_conf(resize_max=64, n=200), pairs, images, tmp / "out")
    with h5py.File(matches, "a") as fd:
        del fd.attrs[core.SETTINGS_ATTR]
    FakeDense.calls = 0
    main(fake_conf(resize_max=64, n=300), pairs, images, tmp / "out")
    assert FakeDense.calls == 0
    with h5py.File(matches, "r") as fd:
        assert core.SETTINGS_ATTR not in fd.attrs  # never vouches for pairs of unknown origin
