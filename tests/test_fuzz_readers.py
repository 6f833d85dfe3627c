"""Fuzzed readers: every damaged log ends in a correct JointLog or an LcestError, nothing else.

The seeds (a small valid log of every format) and the mutations come from the fuzz engine in
``bench/fuzz_readers.py``; here a bounded, seeded slice of it runs in-process through
`lcest.formats.read_log` (a few hundred mutants, a few seconds), with a per-mutant alarm as a
hang detector and an address-space limit so a forged length cannot take the machine down, plus a
handful through the real CLI checking the one-line error.  The long campaign (>= 10k mutants,
each in a child process) is ``python bench/fuzz_readers.py --count 10000``.

A mutant is named ``<seed>:<index>`` (``index`` < 0: truncation at record boundary number
``-1 - index``); ``python bench/fuzz_readers.py --seed 2024 --replay <seed>:<index> -o FILE``
writes its exact bytes.
"""

from __future__ import annotations

import contextlib
import importlib.util
import re
import resource
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from types import FrameType, ModuleType
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
BASE_SEED = 2024
RANDOM_PER_SEED = 24  # random mutants per seed log
BOUNDARY_CUTS_PER_SEED = 16  # record-boundary truncations per seed, spread over the file
REAL_PER_SEED = 10  # random mutants per third-party log of shared/real_logs
HANG_ALARM_S = 20  # a hang detector, not a speed limit
ADDRESS_SPACE_HEADROOM = 2 << 30  # bytes a read may map on top of the test process
RSS_GROWTH_LIMIT_MB = 512


def _load_engine() -> ModuleType:
    spec = importlib.util.spec_from_file_location("lcest_fuzz_engine",
                                                  REPO / "bench" / "fuzz_readers.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


fz = _load_engine()

#: Mutants whose read is known to fail, (seed, index) -> reason; marked xfail(strict=True) so
#: the fix shows up.  Empty while every reader passes.
KNOWN_FAILURES: dict[tuple[str, int], str] = {}


class Hang(BaseException):
    """The per-mutant alarm fired (a BaseException, so no ``except Exception`` swallows it)."""


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    built = fz.build_seeds(tmp_path_factory.mktemp("fuzz_seeds"))
    assert tuple(s.name for s in built) == fz.SEED_NAMES
    return {s.name: s for s in built}


def _vm_size() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


@pytest.fixture(scope="module")
def bounded_memory() -> Iterator[None]:
    """An address-space limit for this module's reads (restored after), and a check that the
    peak RSS did not grow by more than `RSS_GROWTH_LIMIT_MB` over all of them."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = _vm_size() + ADDRESS_SPACE_HEADROOM
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < RSS_GROWTH_LIMIT_MB, f"peak RSS grew by {grown_mb:.0f} MB while fuzzing"


@contextlib.contextmanager
def _alarm(seconds: int) -> Iterator[None]:
    def fire(signum: int, frame: FrameType | None) -> None:
        raise Hang(f"read did not finish within {seconds} s")

    previous = signal.signal(signal.SIGALRM, fire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _read(seed: Any, mutant: Any, folder: Path) -> Any:
    path = fz.materialise(seed, mutant, folder)
    try:
        with _alarm(HANG_ALARM_S):
            return fz.classify(path, seed)
    except Hang as exc:
        return fz.Outcome("timeout", str(exc))


def _verdict(mutant: Any, outcome: Any) -> str:
    return (f"{mutant.seed}:{mutant.index} [{mutant.description}] -> {outcome.outcome}: "
            f"{outcome.detail}")


#: Parser-internal text that must not reach the user (issue 14, section 7): struct's "unpack_from
#: requires a buffer of at least ...", codec errors, exception class names, rosbags' tuple reprs.
RAW_TEXT = re.compile(r"unpack_from|unpack requires|codec can't|\b[A-Z]\w*(Error|Exception)\b"
                      r"|\('|',\)|LZ4F_|ERROR_")


def _assert_good(mutant: Any, outcome: Any) -> None:
    # A caught MemoryError under the address-space limit still ended in one LcestError line: the
    # user-visible contract holds (the RSS check of `bounded_memory` catches real blow-ups).
    clean_memory = outcome.outcome == "memory" and outcome.extra.get("clean")
    assert outcome.outcome in fz.GOOD_OUTCOMES or clean_memory, _verdict(mutant, outcome)
    if outcome.outcome != "ok":
        # what is wrong with the file, in words: no parser-internal text
        assert not RAW_TEXT.search(outcome.detail), _verdict(mutant, outcome)


def _random_cases() -> list[Any]:
    cases = []
    for name in fz.SEED_NAMES:
        for index in range(RANDOM_PER_SEED):
            marks = []
            if (name, index) in KNOWN_FAILURES:
                marks.append(pytest.mark.xfail(strict=True, reason=KNOWN_FAILURES[name, index]))
            cases.append(pytest.param(name, index, id=f"{name}:{index}", marks=marks))
    return cases


@pytest.mark.parametrize(("seed_name", "index"), _random_cases())
def test_random_mutant_reads_or_refuses(seeds: dict[str, Any], bounded_memory: None,
                                        tmp_path: Path, seed_name: str, index: int) -> None:
    seed = seeds[seed_name]
    mutant = fz.mutate(seed, index, BASE_SEED)
    assert mutant.data != seed.data, mutant.description
    _assert_good(mutant, _read(seed, mutant, tmp_path))


@pytest.mark.parametrize("seed_name", fz.SEED_NAMES)
def test_truncation_at_record_boundaries(seeds: dict[str, Any], bounded_memory: None,
                                         tmp_path: Path, seed_name: str) -> None:
    """Cut at record boundaries (spread over the file, the header and the last records always
    included): an interrupted recording reads up to its damage or is refused."""
    seed = seeds[seed_name]
    chosen = list(fz.boundary_truncations(seed, BOUNDARY_CUTS_PER_SEED))
    assert len(chosen) >= 3, f"{seed_name}: the structure walk found too few records"
    bad = []
    for mutant in chosen:
        outcome = _read(seed, mutant, tmp_path / str(-mutant.index))
        if outcome.outcome not in fz.GOOD_OUTCOMES:
            bad.append(_verdict(mutant, outcome))
        elif outcome.outcome == "ok":
            # A prefix of a log holds only samples of the log: nothing invented.
            assert outcome.extra["ok_kind"] in ("same", "subset"), _verdict(mutant, outcome)
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("seed_name", [n for n in fz.SEED_NAMES if not n.startswith(
    ("csv", "ros2_metadata", "ros2_sqlite3"))])
def test_forged_length_fields_are_refused(seeds: dict[str, Any], bounded_memory: None,
                                          tmp_path: Path, seed_name: str) -> None:
    """Every kind of record length set to huge values (2^64-1, 2^63, 2^31-1): an error, never a
    huge allocation or another exception."""
    seed = seeds[seed_name]
    fields = seed.length_fields
    assert fields, f"{seed_name}: no length fields found"
    step = max(1, len(fields) // 6)
    bad = []
    for n, (offset, width) in enumerate(fields[::step]):
        for value in fz._huge_values(width)[::2]:
            data = bytearray(seed.data)
            data[offset:offset + width] = value.to_bytes(width, "little")
            mutant = fz.Mutant(seed.name, 10_000 + n, f"length at {offset} := {value:#x}",
                               bytes(data))
            outcome = _read(seed, mutant, tmp_path / f"{n}_{value}")
            clean_memory = outcome.outcome == "memory" and outcome.extra.get("clean")
            if outcome.outcome not in fz.GOOD_OUTCOMES and not clean_memory:
                bad.append(_verdict(mutant, outcome))
    assert not bad, "\n".join(bad)


@pytest.fixture(scope="module")
def real_seeds(real_logs: Path) -> list[Any]:
    seeds = fz.build_real_seeds(real_logs)
    assert [s.name for s in seeds] == list(fz.REAL_SEEDS), "a real log is missing"
    return seeds


def test_real_third_party_logs_survive_mutation(real_seeds: list[Any], bounded_memory: None,
                                                tmp_path: Path) -> None:
    """The logs real recorders wrote (shared/real_logs), damaged: the same contract."""
    bad = []
    for seed in real_seeds:
        mutants = [*fz.boundary_truncations(seed, 6),
                   *(fz.mutate(seed, index, BASE_SEED) for index in range(REAL_PER_SEED))]
        for mutant in mutants:
            outcome = _read(seed, mutant, tmp_path / f"{seed.name}{mutant.index}")
            clean_memory = outcome.outcome == "memory" and outcome.extra.get("clean")
            if outcome.outcome not in fz.GOOD_OUTCOMES and not clean_memory:
                bad.append(_verdict(mutant, outcome))
    assert not bad, "\n".join(bad)


def test_every_seed_reads_back_exactly(seeds: dict[str, Any], tmp_path: Path) -> None:
    """The undamaged seeds read back as written (else the fuzz results mean nothing)."""
    for seed in seeds.values():
        intact = fz.Mutant(seed.name, 0, "intact", seed.data)
        outcome = _read(seed, intact, tmp_path / seed.name)
        assert outcome.outcome == "ok", _verdict(intact, outcome)
        assert outcome.extra["ok_kind"] == "same", _verdict(intact, outcome)


def test_mutations_are_reproducible(seeds: dict[str, Any]) -> None:
    """A reproducer (seed, index, base seed) makes the same bytes again."""
    for seed in seeds.values():
        for index in (0, 7):
            first, again = fz.mutate(seed, index, BASE_SEED), fz.mutate(seed, index, BASE_SEED)
            assert (first.description, first.data) == (again.description, again.data)


# ------------------------------------------------------------------------------------------
# Through the CLI: one error line, no traceback


def _cli_cases() -> list[Any]:
    return [pytest.param(name, id=name) for name in fz.SEED_NAMES]


@pytest.mark.parametrize("seed_name", _cli_cases())
def test_cli_refuses_damaged_log_in_one_line(seeds: dict[str, Any], tmp_path: Path,
                                             run_cli: Any, seed_name: str) -> None:
    """The first refused random mutant of each seed, through ``lcest info`` and ``lcest convert``:
    exit 1, exactly one ``lcest: error: <file>:`` line (with -q), no traceback, no output file."""
    seed = seeds[seed_name]
    for index in range(200):
        mutant = fz.mutate(seed, index, BASE_SEED + 1)
        outcome = _read(seed, mutant, tmp_path / f"probe{index}")
        if outcome.outcome == "lcest_error":
            break
    else:
        pytest.fail(f"{seed_name}: no refused mutant among 200")
    path = fz.materialise(seed, mutant, tmp_path / "cli")
    output = tmp_path / "out.csv"
    for args in (("info", path), ("convert", path, "-o", output)):
        result = run_cli("-q", *args)
        lines = result.stderr.splitlines()
        context = f"{_verdict(mutant, outcome)}; {args[0]}: {result!r}"
        assert result.exit_code == 1, context
        assert len(lines) == 1, context
        assert lines[0].startswith(f"lcest: error: {path}"), context
        assert "Traceback" not in result.stderr and "internal error" not in result.stderr, context
        assert not output.exists(), context
    result = run_cli(*args)  # without -q: warnings may come first, the error line is last
    assert result.exit_code == 1
    assert result.stderr.splitlines()[-1].startswith("lcest: error:"), result
    assert "Traceback" not in result.stderr


def test_cli_reads_a_damaged_but_readable_log(seeds: dict[str, Any], tmp_path: Path,
                                              run_cli: Any) -> None:
    """A truncated mcap that still holds complete messages converts (exit 0) with a warning."""
    seed = seeds["mcap_cdr_plain"]
    for mutant in fz.boundary_truncations(seed):
        if len(mutant.data) > len(seed.data) * 0.6 and _read(
                seed, mutant, tmp_path / str(-mutant.index)).outcome == "ok":
            break
    else:
        pytest.fail("no readable truncation of mcap_cdr_plain")
    path = fz.materialise(seed, mutant, tmp_path / "cli")
    output = tmp_path / "out.csv"
    result = run_cli("convert", path, "-o", output)
    assert result.exit_code == 0, result
    assert "Traceback" not in result.stderr
    rows = output.read_text().splitlines()
    assert rows[0].split(",")[0] == "time"
    assert 1 < len(rows) - 1 < seed.stamps_ns.size  # some, not all, samples


# ------------------------------------------------------------------------------------------
# The harness itself: it must see the failures it is there to find


def test_harness_flags_leaked_exceptions_and_hangs(seeds: dict[str, Any], tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    import time

    import lcest.formats

    seed = seeds["csv_wide"]
    intact = fz.Mutant(seed.name, 0, "intact", seed.data)

    def leaks(path: Any, options: Any = None) -> Any:
        raise KeyError("proto")

    monkeypatch.setattr(lcest.formats, "read_log", leaks)
    outcome = _read(seed, intact, tmp_path / "leak")
    assert outcome.outcome == "other_exception" and "KeyError" in outcome.detail
    with pytest.raises(AssertionError):
        _assert_good(intact, outcome)

    def allocates(path: Any, options: Any = None) -> Any:
        raise MemoryError

    monkeypatch.setattr(lcest.formats, "read_log", allocates)
    assert _read(seed, intact, tmp_path / "mem").outcome == "memory"

    def hangs(path: Any, options: Any = None) -> Any:
        time.sleep(5)

    monkeypatch.setattr(lcest.formats, "read_log", hangs)
    monkeypatch.setattr(sys.modules[__name__], "HANG_ALARM_S", 1)
    assert _read(seed, intact, tmp_path / "hang").outcome == "timeout"
