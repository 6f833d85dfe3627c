"""The normalised wide CSV: chunked writing equals whole writing, byte for byte."""

from __future__ import annotations

from lcest.formats import iter_log_chunks, read_log

from lcest.csvout import write_wide_csv, write_wide_csv_chunks
from lcest.demo import samples_dir


def test_chunked_csv_equals_whole_csv(tmp_path):
    log = samples_dir() / "puma_b.bag"
    whole = tmp_path / "whole.csv"
    chunked = tmp_path / "chunked.csv"
    write_wide_csv(read_log(log), whole)
    write_wide_csv_chunks(chunked, lambda: iter_log_chunks(log, chunk_messages=97),
                          lambda: read_log(log))
    assert chunked.read_bytes() == whole.read_bytes()
    selected = tmp_path / "selected.csv"
    write_wide_csv_chunks(selected, lambda: iter_log_chunks(log, chunk_messages=500),
                          lambda: read_log(log), ("joint3", "joint1"))
    assert selected.read_text().splitlines()[0] == "time,joint3,joint1"
    assert len(selected.read_text().splitlines()) == len(read_log(log)) + 1
