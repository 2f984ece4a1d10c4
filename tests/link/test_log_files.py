"""Log files that fail without raising (link.log_files, link.tlog) and the strict summary JSON (sim.runner)."""

import json
import logging
import math
import os

import pytest

from dualnav.link import log_files
from dualnav.link.log_files import RowLog, WriteFailures, reserve_file, rewrite_reserved, write_whole
from dualnav.link.tlog import TlogWriter
from dualnav.sim.runner import strict_json

FULL = "/dev/full"  # every write fails with ENOSPC (Linux)
needs_dev_full = pytest.mark.skipif(not os.path.exists(FULL), reason="needs /dev/full")


def test_rows_reach_the_file_at_once_without_a_flush(tmp_path):
    failures = WriteFailures(logging.getLogger("t"))
    log = RowLog(tmp_path / "a.csv", failures, "x,y")
    log.write_line("1,2")
    assert (tmp_path / "a.csv").read_text() == "x,y\n1,2\n"  # nothing held in a buffer: a SIGKILL keeps it
    log.close()
    assert failures.total == 0


@needs_dev_full
def test_a_full_disk_is_counted_and_warned_once_then_every_100th(caplog):
    failures = WriteFailures(logging.getLogger("t"))
    log = RowLog(FULL, failures)
    with caplog.at_level(logging.WARNING):
        results = [log.write_line("1,2") for _ in range(250)]
    assert not any(results)
    assert failures.counts == {"full": 250}
    warnings = [r for r in caplog.records if "cannot write full" in r.getMessage()]
    assert len(warnings) == 3  # the 1st, 100th and 200th
    assert "No space left on device" in warnings[0].getMessage()
    log.close()


@needs_dev_full
def test_a_tlog_on_a_full_disk_drops_records_and_never_raises():
    failures = WriteFailures(logging.getLogger("t"))
    tlog = TlogWriter(FULL, flush_every_s=0.0, failures=failures)
    for i in range(5):
        tlog.write(i * 0.1, b"\xfd" + bytes(20))
    tlog.close()
    assert tlog.records == 5 and tlog.dropped_records == 5 and failures.counts == {"full": 5}


def test_a_short_write_is_cut_back_so_no_half_row_remains(tmp_path, monkeypatch):
    path = tmp_path / "a.csv"
    failures = WriteFailures(logging.getLogger("t"))
    log = RowLog(path, failures, "h")
    real_write = os.write
    calls = []

    def write_then_fail(fd, data):
        calls.append(len(data))
        if len(calls) == 1:
            return real_write(fd, bytes(data)[:3])  # the disk filled after 3 bytes
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(log_files.os, "write", write_then_fail)
    assert log.write_line("123456789") is False
    monkeypatch.setattr(log_files.os, "write", real_write)
    assert log.write_line("42") is True
    log.close()
    assert path.read_text() == "h\n42\n"
    assert failures.counts == {"a.csv": 1}


def test_write_whole_raises_after_cutting_back(tmp_path, monkeypatch):
    path = tmp_path / "b"
    path.write_bytes(b"abc")
    fd = os.open(path, os.O_WRONLY)
    monkeypatch.setattr(log_files.os, "write", lambda fd, data: 0)
    with pytest.raises(OSError):
        write_whole(fd, b"defg")
    os.close(fd)
    assert path.read_bytes() == b"abc"


def test_a_reserved_file_is_valid_json_before_and_after(tmp_path):
    path = tmp_path / "summary.json"
    reserve_file(path, json.dumps({"end_reason": "running"}), 4096)
    assert path.stat().st_size == 4096
    assert json.loads(path.read_text()) == {"end_reason": "running"}
    rewrite_reserved(path, json.dumps({"end_reason": "time_limit", "n": 3}))
    assert json.loads(path.read_text()) == {"end_reason": "time_limit", "n": 3}
    assert path.stat().st_size < 100


def test_strict_json_turns_non_finite_numbers_into_null_with_a_reason():
    summary = {"a": 1.5, "min_height_above_terrain_m": math.nan,
               "solve_time_ms": {"max": math.inf}, "events": [{"t_s": -math.inf}]}
    cleaned = strict_json(summary)
    text = json.dumps(cleaned, allow_nan=False)  # would raise on a NaN left anywhere
    assert json.loads(text)["a"] == 1.5
    assert cleaned["min_height_above_terrain_m"] is None and cleaned["solve_time_ms"]["max"] is None
    assert cleaned["nulls"]["min_height_above_terrain_m"].startswith("the vehicle was never over the map")
    assert cleaned["nulls"]["solve_time_ms.max"] == "not a finite number (inf)"
    assert cleaned["nulls"]["events[0].t_s"] == "not a finite number (-inf)"
    assert summary["a"] == 1.5 and math.isnan(summary["min_height_above_terrain_m"])  # the input is untouched
    assert "nulls" not in strict_json({"a": 1.0})
