"""LcestError speaks in library parameters (`Setting`); the CLI spells them as its flags."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from lcest.cli.options import cli_setting

from lcest.errors import LcestError, LogReadError, Setting, TopicError
from lcest.jointlog import JointBatch, LogSource, normalise


def test_message_names_library_parameters_and_renders_cli_flags() -> None:
    exc = TopicError("two.bag", ["several JointState topics (/a, /b); pick one with ",
                                 Setting("topic")])
    assert str(exc) == "two.bag: several JointState topics (/a, /b); pick one with topic"
    assert exc.render(cli_setting) == "two.bag: several JointState topics (/a, /b); pick one with --topic"
    assert exc.settings == (Setting("topic"),)
    valued = LcestError(None, ["read it with ", Setting("angle_unit", "deg"), " or ",
                               Setting("start_s", 2.5), " s"])
    assert valued.message == 'read it with angle_unit="deg" or start_s=2.5 s'
    assert valued.render(cli_setting) == "read it with --angle-unit deg or --start 2.5 s"
    # a plain string message is unchanged, and still one line
    assert LcestError("f.csv", "bad\n  row").render(cli_setting) == "f.csv: bad row"


def test_settings_survive_pickling() -> None:
    # failed logs come back from worker processes: the settings must still render as flags
    exc = LogReadError("x.csv", ["every header stamp is zero; use ", Setting("time_source", "log")])
    back = pickle.loads(pickle.dumps(exc))
    assert type(back) is LogReadError and back.path == "x.csv" and back.parts == exc.parts
    assert back.render(cli_setting) == "x.csv: every header stamp is zero; use --time-source log"


def test_library_error_says_time_source_and_the_cli_says_the_flag() -> None:
    batch = JointBatch(names=("a", "b"), header_ns=np.zeros(3, dtype=np.int64),
                       log_ns=np.arange(3, dtype=np.int64) * 10**7, position=np.zeros((3, 2)))
    with pytest.raises(LogReadError) as info:
        normalise([batch], LogSource(path="zero.bag", format="rosbag1"), time_source="header")
    assert 'use time_source="log"' in str(info.value) and "--" not in str(info.value)
    assert info.value.render(cli_setting).endswith("use --time-source log")
