import pytest

from torchvision_pose._files import atomic_write_text


@pytest.mark.parametrize("fsync", [True, False])
def test_atomic_write_text_replaces_the_file_or_leaves_it_whole(tmp_path, fsync):
    path = tmp_path / "report.json"
    atomic_write_text(path, "old\n", fsync=fsync)
    atomic_write_text(path, "new\n", fsync=fsync)
    assert path.read_text() == "new\n"
    with pytest.raises(TypeError):  # the write fails half-way: no str to write
        atomic_write_text(path, b"bytes", fsync=fsync)
    assert path.read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]  # no temporary file left
