"""Guards of long recording runs: one recorder per dataset, and a worker that cannot
start fails the run instead of hanging it."""

import multiprocessing as mp

import pytest

from corevla.envs.langswitch.demos import recording_lock
from corevla.runtime import guarded_worker_init, raise_worker_error


def test_a_second_recorder_into_the_same_dataset_is_refused(tmp_path):
    with recording_lock(tmp_path):
        with pytest.raises(RuntimeError, match=r"being recorded by pid \d+.*rerun of the same command resumes"):
            with recording_lock(tmp_path):
                pass
    with recording_lock(tmp_path):  # the run ended: the next one may record
        pass


def test_a_worker_that_cannot_start_fails_the_first_job():
    ctx = mp.get_context("spawn")
    with ctx.Pool(1, initializer=guarded_worker_init, initargs=(open, "/nonexistent/corevla.lock")) as pool:
        with pytest.raises(RuntimeError, match="could not start: FileNotFoundError"):
            pool.apply(raise_worker_error)
    with ctx.Pool(1, initializer=guarded_worker_init, initargs=(abs, -1)) as pool:
        assert pool.apply(raise_worker_error) is None  # a worker that started runs its jobs


def test_takeover_queries_are_drawn_in_the_asked_range():
    import argparse

    from corevla.cli import _query_range
    from corevla.envs.langswitch.demos import takeover_query

    draws = [takeover_query(s, 70, 25) for s in range(300)]
    assert min(draws) >= 25 and max(draws) <= 70 and len(set(draws)) > 30
    # min 1 is the draw of the recorder before the minimum existed: old datasets keep their labels
    assert [takeover_query(s, 60) for s in range(50)] == [takeover_query(s, 60, 1) for s in range(50)]
    with pytest.raises(ValueError, match="1 <= min <= max"):
        takeover_query(0, 10, 11)
    assert _query_range("60") == (1, 60) and _query_range("25-70") == (25, 70)
    for bad in ("0", "9-3", "a-b", "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            _query_range(bad)
