"""The output folder is created and probed before anything flies."""

import os

import pytest

from dualnav.missions.output_folder import OutputFolderError, prepare_output_folder


def test_a_new_nested_folder_is_created(tmp_path):
    folder = prepare_output_folder(tmp_path / "a" / "b")
    assert folder.is_dir() and list(folder.iterdir()) == []  # the probe file is gone


def test_a_file_where_the_folder_should_be_is_one_line(tmp_path):
    (tmp_path / "out").write_text("x")
    with pytest.raises(OutputFolderError, match=r"^--out .*out: is a file, not a folder$"):
        prepare_output_folder(tmp_path / "out")


def test_a_parent_that_is_a_file_is_named(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputFolderError, match=r"--log-dir .*f/sub: cannot create the folder \(.*f is a file\)"):
        prepare_output_folder(tmp_path / "f" / "sub", "--log-dir")


def test_a_folder_that_cannot_be_written_is_one_line(tmp_path, monkeypatch):
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr("tempfile.TemporaryFile", refuse)
    with pytest.raises(OutputFolderError, match=r"cannot write in the folder \(Permission denied\)"):
        prepare_output_folder(tmp_path)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in read-only folders")
def test_a_read_only_folder_is_refused(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        with pytest.raises(OutputFolderError, match="cannot write in the folder"):
            prepare_output_folder(folder)
    finally:
        folder.chmod(0o755)
