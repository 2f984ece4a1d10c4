"""What the runner reports of a companion that died (sim.runner.companion_error)."""

from dualnav.sim.runner import companion_error

INFO = "2026-12-22 03:50:57,576 companion INFO vehicle in Offboard: the companion flies it\n"


def test_the_last_error_log_line_is_the_reason(tmp_path):
    path = tmp_path / "companion.stderr"
    path.write_text(INFO + "2026-12-22 03:50:58,000 companion ERROR map.npz: no such map file\n" + INFO)
    assert companion_error(path) == "map.npz: no such map file"


def test_a_traceback_gives_its_exception_line(tmp_path):
    path = tmp_path / "companion.stderr"
    path.write_text(INFO + "Traceback (most recent call last):\n  File \"x.py\", line 1, in <module>\n"
                    "OSError: [Errno 30] Read-only file system: 'particles/t_000000000.npz'\n")
    assert companion_error(path) == "OSError: [Errno 30] Read-only file system: 'particles/t_000000000.npz'"


def test_an_info_line_is_no_error_and_a_missing_file_is_nothing(tmp_path):
    path = tmp_path / "companion.stderr"
    path.write_text(INFO)
    assert companion_error(path) == ""
    assert companion_error(tmp_path / "absent") == ""
